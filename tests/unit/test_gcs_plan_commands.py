"""Pure parts of `gcs plan` / `gcs goto` / `gcs status`: offset rules, option parsing, setpoint kinds."""

from __future__ import annotations

from pathlib import Path

import pytest

from gcs.cli import build_parser, main
from gcs.plan import ned_offset_m
from gcs.plan_commands import OffsetSpec, offsets_for, parse_explicit, parse_ne
from gcs.status import position_target_kind, setpoint_kind

PLAN = str(Path(__file__).resolve().parents[2] / "scenarios" / "plans" / "triangle.plan")
HOME0 = (47.397742, 8.545594, 488.0)


def _home(n_m: float, e_m: float) -> tuple[float, float, float]:
    import math

    return (HOME0[0] + math.degrees(n_m / 6378137.0),
            HOME0[1] + math.degrees(e_m / (6378137.0 * math.cos(math.radians(HOME0[0])))), 488.0)


def test_offset_rules() -> None:
    homes = {0: _home(0, 0), 1: _home(0, 3), 2: _home(3, 0)}
    assert offsets_for([1], OffsetSpec(), None, {}) == {1: (0.0, 0.0)}  # one drone: as QGC uploads it
    got = offsets_for([0, 1, 2], OffsetSpec(), HOME0[:2], homes)  # several: around each home
    assert got[0] == (0.0, 0.0)
    assert got[1] == pytest.approx((0.0, 3.0), abs=1e-6) and got[2] == pytest.approx((3.0, 0.0), abs=1e-6)
    got = offsets_for([1, 2], OffsetSpec("home"), None, homes)  # goto: relative to the first selected
    assert got[1] == (0.0, 0.0) and got[2] == pytest.approx((3.0, -3.0), abs=1e-6)
    assert offsets_for([0, 2], OffsetSpec("spacing", spacing_ne_m=(0.0, 4.0)), None, {}) == {0: (0.0, 0.0),
                                                                                              2: (0.0, 8.0)}
    assert offsets_for([0, 1], OffsetSpec("explicit", explicit_ne_m={1: (2.0, -1.0)}), None, {}) == {
        0: (0.0, 0.0), 1: (2.0, -1.0)}
    with pytest.raises(ValueError, match=r"drone\(s\) \[5\]"):
        offsets_for([0, 1], OffsetSpec("explicit", explicit_ne_m={5: (1.0, 1.0)}), None, {})
    with pytest.raises(RuntimeError, match="no HOME_POSITION from drone"):
        offsets_for([0, 1], OffsetSpec("home"), None, {0: HOME0})
    n, e = ned_offset_m(*HOME0[:2], *homes[1][:2])
    assert (n, e) == pytest.approx((0.0, 3.0), abs=1e-6)


def test_option_parsing() -> None:
    assert parse_ne("0,3", "--x") == (0.0, 3.0) and parse_ne("-1.5,2", "--x") == (-1.5, 2.0)
    for bad in ("3", "a,b", "1,2,3", "nan,1"):
        with pytest.raises(ValueError, match="--x"):
            parse_ne(bad, "--x")
    assert parse_explicit(["1:0,3", "2:-3,0"]) == {1: (0.0, 3.0), 2: (-3.0, 0.0)}
    for bad in (["x:0,3"], ["13"], ["1:0,3", "1:1,1"]):
        with pytest.raises(ValueError, match="--offset-m"):
            parse_explicit(bad)


def test_cli_bad_arguments_exit_2(capsys: pytest.CaptureFixture) -> None:
    assert main(["plan", "upload", "does/not/exist.plan"]) == 2
    assert "cannot read" in capsys.readouterr().err
    assert main(["plan", "upload", PLAN, "--spacing-m", "3"]) == 2
    assert main(["plan", "start", "--from", "-1"]) == 2
    assert main(["plan", "upload", PLAN, "--drone", "4"]) == 2
    for argv in (["goto", "91", "8", "5"], ["goto", "47", "8"], ["plan", "upload", "x.plan", "--offset", "far"],
                 ["plan", "upload", "x.plan", "--offset", "home", "--spacing-m", "0,3"], ["plan", "frobnicate"]):
        with pytest.raises(SystemExit) as ei:
            build_parser().parse_args(argv)
        assert ei.value.code == 2


def test_setpoint_kinds() -> None:
    assert position_target_kind(0b110111111000) == "pos"  # PX4/MAVSDK position only
    assert position_target_kind(0b110111000111) == "vel"
    assert position_target_kind(0b110111000000) == "pos+vel"
    assert position_target_kind(0b110000111111) == "acc"
    assert position_target_kind(0b111111111111) == "-"
    assert position_target_kind(0b110111111011) == "pos"  # z alone is still a position setpoint
    now = 100.0
    assert setpoint_kind("OFFBOARD", (99.5, 0b110111000111), 99.9, now) == "vel"  # position echo wins
    assert setpoint_kind("OFFBOARD", (90.0, 0b110111000111), 99.9, now) == "att"  # stale position echo
    assert setpoint_kind("OFFBOARD", None, 0.0, now) == "-"
    assert setpoint_kind("HOLD", (99.9, 0b110111111000), 99.9, now) == "-"  # not offboard
