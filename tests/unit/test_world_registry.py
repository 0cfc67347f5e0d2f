"""World registry: what `sitl run --world` accepts, validated on load (files, scenarios, stdin)."""

import io
import json
from pathlib import Path

import pytest

from fleet.scenario import load_scenario
from simulator.worlds.registry import WorldError, load_world

ROOT = Path(__file__).resolve().parents[2]


def test_a_scenario_file_with_a_misspelt_section_is_an_error(tmp_path: Path) -> None:
    """[wrold] used to fly an empty world without a word."""
    text = (ROOT / "scenarios" / "flock8.toml").read_text().replace("[world]", "[wrold]")
    (tmp_path / "typo.toml").write_text(text)
    with pytest.raises(WorldError, match=r"wrold: unknown section"):
        load_world(str(tmp_path / "typo.toml"))


def test_world_keys_are_checked_as_the_scenario_loader_checks_them(tmp_path: Path) -> None:
    text = (ROOT / "scenarios" / "flock8.toml").read_text().replace("R_max_m", "R_maks_m", 1)
    (tmp_path / "typo.toml").write_text(text)
    with pytest.raises(WorldError, match=r"world\.R_maks_m"):
        load_world(str(tmp_path / "typo.toml"))
    (tmp_path / "empty.toml").write_text('kind = "empty"\nradius = 3\n')
    with pytest.raises(WorldError, match=r"world\.radius"):
        load_world(str(tmp_path / "empty.toml"))
    (tmp_path / "windy.toml").write_text('kind = "empty"\n[wind]\nmean_ned_mps = [1.0, 0.0]\n')
    with pytest.raises(WorldError, match=r"world\.wind"):
        load_world(str(tmp_path / "windy.toml"))


@pytest.mark.parametrize("name", ["flock8", "race_single", "formation_short"])
def test_the_resolved_document_on_stdin_gives_the_file_s_world(name: str) -> None:
    """`gcs demo` sends sc.document() to `sitl run --world -`: the same world and autopilot table as the file."""
    path = ROOT / "scenarios" / f"{name}.toml"
    from_file = load_world(str(path))
    doc = json.dumps(load_scenario(path).document())
    from_stdin = load_world("-", stdin=io.StringIO(doc))
    assert from_stdin.config == from_file.config
    assert from_stdin.autopilot == from_file.autopilot


def test_garbage_on_stdin_is_a_clear_error() -> None:
    with pytest.raises(WorldError, match="not a JSON document"):
        load_world("-", stdin=io.StringIO("kind = 'empty'"))
    with pytest.raises(WorldError, match="expected a JSON object"):
        load_world("-", stdin=io.StringIO("[]"))
    with pytest.raises(WorldError, match="autopilot: expected a table"):
        load_world("-", stdin=io.StringIO('{"autopilot": 3}'))


def test_sitl_run_refuses_a_misspelt_scenario_before_opening_anything(tmp_path: Path,
                                                                        capsys: pytest.CaptureFixture) -> None:
    from simulator.cli import main

    text = (ROOT / "scenarios" / "flock8.toml").read_text().replace("[world]", "[wrold]")
    (tmp_path / "typo.toml").write_text(text)
    assert main(["run", "--world", str(tmp_path / "typo.toml"), "--drones", "2", "--no-truth"]) == 2
    assert "wrold: unknown section" in capsys.readouterr().err
