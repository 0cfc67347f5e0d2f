"""Scenario loader: flock50.toml loads with the paper's table; bad keys are named."""

from pathlib import Path

import pytest

from fleet.scenario import ScenarioError, load_scenario, parse_scenario

ROOT = Path(__file__).resolve().parents[2]


def test_flock50_loads_with_paper_table():
    s = load_scenario(ROOT / "scenarios" / "flock50.toml")
    assert s.fleet.n_drones == 50 and s.fleet.duration_s == 120.0
    assert s.world.kind == "leader" and s.world.params["path"] == "paper_helix"
    c = s.controller
    assert c.name == "kcf"
    assert [c.params[k] for k in ("k1", "k2", "k3", "k4")] == [7.5, 5.0, 0.75, 0.75]
    assert [c.params[k] for k in ("sigma1", "sigma2", "R0_m", "d_max_m")] == [1.5, 0.8, 15.0, 60.0]
    assert (c.params["mu"], c.params["R_max_m"], c.params["q_psd"], c.params["r_q"]) == (1.0, 60.0, 1.0, 0.5)
    ap = s.autopilot
    assert ap["ATT_CTRL"] == 1
    assert [ap[k] for k in ("BEL_KS1", "BEL_KS2", "BEL_KR1", "BEL_KR2", "BEL_KR3")] == [156.25, 15.75, 17.5, 0.75, 0.25]
    assert (ap["BEL_ALPHA_V"], ap["BEL_ALPHA_W"]) == (0.0025, 0.015)


SCENARIO_FILES = [p for p in sorted((ROOT / "scenarios").glob("*.toml")) if "[scenario]" in p.read_text()]  # not maps


@pytest.mark.parametrize("path", SCENARIO_FILES, ids=lambda p: p.name)
def test_every_shipped_scenario_loads(path: Path) -> None:
    s = load_scenario(path)
    assert s.name == path.stem and s.fleet.n_drones >= 1


def test_nominal_leader_scenario_differs_from_flock50_only_in_the_leader_noise() -> None:
    a, b = load_scenario(ROOT / "scenarios" / "flock50.toml"), load_scenario(ROOT / "scenarios" /
                                                                             "flock50_nominal_leader.toml")
    assert b.world.params["noise_mode"] == "none" and a.world.params["noise_mode"] == "tracked"
    assert {k: v for k, v in a.world.params.items() if k != "noise_mode"} == \
        {k: v for k, v in b.world.params.items() if k != "noise_mode"}
    assert (a.fleet, a.controller, a.autopilot) == (b.fleet, b.controller, b.autopilot)


BASE = {"controller": {"name": "kcf"}}


@pytest.mark.parametrize(
    "doc, key",
    [
        ({"controller": {"name": "kcf", "params": {"k5": 1.0}}}, "controller.params.k5"),
        ({"controller": {"name": "kcf", "params": {"k1": "big"}}}, "controller.params.k1"),
        ({"controller": {"name": "kcf", "params": {"mu": -1.0}}}, "controller.params.mu"),
        ({"controller": {"name": "kcf", "params": {"potential": "far"}}}, "controller.params.potential"),
        ({"controller": {"name": "nope"}}, "controller.name"),
        ({"controller": {"name": "kcf", "gains": {}}}, "controller.gains"),
        ({**BASE, "fleet": {"n_drones": 2.5}}, "fleet.n_drones"),
        ({**BASE, "fleet": {"dropout": 1.5}}, "fleet.dropout"),
        ({**BASE, "fleet": {"rangem": 3}}, "fleet.rangem"),
        ({**BASE, "world": {"kind": "leader", "R_max_m": "x"}}, "world.R_max_m"),
        ({**BASE, "world": {"kind": "moon"}}, "world.kind"),
        ({**BASE, "autopilot": {"ATT_CTRL": 7}}, "autopilot.ATT_CTRL"),
        ({**BASE, "autopilot": {"BEL_KS1": "x"}}, "autopilot.BEL_KS1"),
        ({**BASE, "autopilot": {"a_very_long_param_name": 1}}, "autopilot.a_very_long_param_name"),
        ({**BASE, "extra": {}}, "extra"),
        ({"fleet": {}}, "controller"),
    ],
)
def test_errors_name_the_bad_key(doc, key):
    with pytest.raises(ScenarioError) as ei:
        parse_scenario(doc)
    assert key in str(ei.value)


def test_defaults_and_file_errors(tmp_path):
    s = parse_scenario(BASE)
    assert s.world.kind == "empty" and s.controller.params["alpha"] == 0.5
    bad = tmp_path / "bad.toml"
    bad.write_text("[fleet\n")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(bad)
    with pytest.raises(ScenarioError, match="cannot read"):
        load_scenario(tmp_path / "missing.toml")


def test_generic_schema_registration():
    from fleet.scenario import CONTROLLER_SCHEMAS, register_controller_schema
    from swarm_wire.schema import Field

    register_controller_schema("demo_ctl", {"gain": Field("float", 1.0, 0.0, 2.0)})
    try:
        s = parse_scenario({"controller": {"name": "demo_ctl", "params": {"gain": 1.5}}})
        assert s.controller.params == {"gain": 1.5}
        with pytest.raises(ScenarioError, match="controller.params.gain"):
            parse_scenario({"controller": {"name": "demo_ctl", "params": {"gain": 3.0}}})
    finally:
        CONTROLLER_SCHEMAS.pop("demo_ctl")


@pytest.mark.parametrize("name", ["hover", "consensus", "kcf", "waypoints", "formation", "lqr_race"])
def test_every_controller_constructor_rejects_a_typo_like_the_file(name: str) -> None:
    """A mission command or `--set` reaches the constructor without the file's check: it checks too."""
    from fleet.controllers import make_controller
    from fleet.controllers.base import VehicleInfo

    with pytest.raises(ValueError, match="kpp"):
        make_controller(name, 0, 2, {"kpp": 1.0, "waypoints_ned_m": [[0.0, 0.0, -5.0]]}, VehicleInfo(1.0, 20.0))


def test_overrides_are_validated_like_the_file() -> None:
    from fleet.scenario import with_overrides

    sc = load_scenario(Path(__file__).resolve().parents[2] / "scenarios" / "flock8.toml")
    out = with_overrides(sc, {"fleet.dropout": 0.25, "controller.params.k3": 2.0, "autopilot.COM_OF_LOSS_T": 1.0})
    assert (out.fleet.dropout, out.controller.params["k3"], out.autopilot["COM_OF_LOSS_T"]) == (0.25, 2.0, 1.0)
    assert sc.fleet.dropout != 0.25 and with_overrides(sc, None) is sc  # the original is untouched
    for bad, key in [({"controller.params.k33": 1.0}, "controller.params.k33"),
                     ({"fleet.dropout": 2.0}, "fleet.dropout"), ({"fleet.n_drones": "x"}, "fleet.n_drones"),
                     ({"world.typo_m": 1.0}, "typo_m"), ({"nonsense": 1}, "nonsense")]:
        with pytest.raises(ScenarioError, match=key):
            with_overrides(sc, bad)


@pytest.mark.parametrize("path", SCENARIO_FILES, ids=lambda p: p.name)
def test_resolved_document_round_trips_through_json(path: Path) -> None:
    """What gcs demo hands its children (and keeps in RUN_DIR/scenario.json) is the same scenario."""
    import json

    s = load_scenario(path)
    doc = json.loads(json.dumps(s.document()))
    again = parse_scenario(doc, s.source)
    assert again == s
    assert again.document() == doc


def test_scenario_record_keeps_overrides_and_reports_a_torn_file(tmp_path: Path) -> None:
    from fleet.scenario import read_scenario_record, with_overrides, write_scenario_record

    s = with_overrides(load_scenario(ROOT / "scenarios" / "flock8.toml"), {"fleet.dropout": 0.25, "fleet.seed": 7})
    assert read_scenario_record(tmp_path) is None
    write_scenario_record(tmp_path, s)
    back = read_scenario_record(tmp_path)
    assert back == s and back.fleet.dropout == 0.25 and back.source == s.source
    (tmp_path / "scenario.json").write_text('{"source": "x", "docu', encoding="utf-8")
    with pytest.raises(ScenarioError, match="not a scenario record"):
        read_scenario_record(tmp_path)


def test_scenario_on_stdin(monkeypatch: pytest.MonkeyPatch) -> None:
    import dataclasses
    import io
    import json

    s = load_scenario(ROOT / "scenarios" / "race_single.toml")
    monkeypatch.setattr("sys.stdin", io.StringIO(json.dumps(s.document())))
    got = load_scenario("-")
    assert got.source == "race_single (on stdin)" and dataclasses.replace(got, source=s.source) == s
    monkeypatch.setattr("sys.stdin", io.StringIO("[1, 2]"))
    with pytest.raises(ScenarioError, match="expected a JSON object"):
        load_scenario("-")
