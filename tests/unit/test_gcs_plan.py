"""QGC .plan parsing, MISSION_ITEM_INT conversion, round trips, offsets and error messages (gcs/plan.py)."""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path

import pytest

from gcs.plan import (
    CMD_DO_JUMP,
    CMD_FENCE_CIRCLE_OUT,
    CMD_FENCE_POLY_IN,
    CMD_RALLY_POINT,
    FENCE,
    MISSION,
    RALLY,
    PlanError,
    load_plan,
    ned_offset_m,
    offset_plan,
    parse_plan,
    plan_from_items,
    plan_to_json,
    save_plan,
)

PLANS = Path(__file__).resolve().parents[2] / "scenarios" / "plans"


def _key(items: list) -> list[tuple]:
    """Items comparable with == (NaN params as None)."""
    return [tuple(None if isinstance(v, float) and math.isnan(v) else v for v in it) for it in items]


def _doc() -> dict:
    return json.loads((PLANS / "triangle.plan").read_text())


def _err(doc: dict, *needles: str) -> str:
    with pytest.raises(PlanError) as ei:
        parse_plan(doc, "x.plan")
    msg = str(ei.value)
    assert msg.startswith("x.plan: ")
    for n in needles:
        assert n in msg, msg
    return msg


@pytest.mark.parametrize("name", ["triangle.plan", "square_speed.plan"])
def test_example_plans_load_and_round_trip(name: str, tmp_path: Path) -> None:
    p = load_plan(PLANS / name)
    assert p.warnings == []
    wps = [it for it in p.mission if it.command == 16]
    assert len(wps) == 3 and p.mission[0].command == 22
    assert [it.seq for it in p.mission] == list(range(len(p.mission)))
    assert all(it.mission_type == MISSION for it in p.mission)
    assert p.fence and all(it.mission_type == FENCE for it in p.fence)
    assert sum(it.command == CMD_FENCE_POLY_IN for it in p.fence) == 4
    assert all(it.param1 == 4.0 for it in p.fence if it.command == CMD_FENCE_POLY_IN)
    assert p.planned_home == (47.397742, 8.545594, 488.0)
    # near PX4's SITL home, within 50 m
    for it in wps:
        n, e = ned_offset_m(47.397742, 8.545594, it.x / 1e7, it.y / 1e7)
        assert math.hypot(n, e) < 50
    out = tmp_path / "again.plan"
    save_plan(p, out)
    q = load_plan(out)
    assert _key(q.mission) == _key(p.mission)
    assert q.fence == p.fence and q.rally == p.rally and q.planned_home == p.planned_home


def test_simple_item_fields() -> None:
    p = load_plan(PLANS / "triangle.plan")
    wp = p.mission[1]
    assert (wp.frame, wp.command, wp.current, wp.autocontinue) == (3, 16, 0, 1)
    assert (wp.x, wp.y, wp.z) == (473978139, 85455940, 5.0)
    assert math.isnan(wp.param4)  # null yaw -> NaN (QGC's possibleNaNJsonValue)


def test_square_plan_speed_circle_and_rally() -> None:
    p = load_plan(PLANS / "square_speed.plan")
    speed = p.mission[1]
    assert (speed.command, speed.frame, speed.param2, speed.x, speed.y) == (178, 2, 3.0, 0, 0)
    circle = [it for it in p.fence if it.command == CMD_FENCE_CIRCLE_OUT]
    assert len(circle) == 1 and circle[0].param1 == 4.0
    assert [it.command for it in p.rally] == [CMD_RALLY_POINT] and p.rally[0].mission_type == RALLY
    assert p.rally[0].frame == 3 and p.rally[0].z == 5.0


def test_complex_item_rejected_by_name() -> None:
    doc = _doc()
    doc["mission"]["items"].insert(1, {"type": "ComplexItem", "complexItemType": "survey", "version": 5})
    _err(doc, "mission item 2", "ComplexItem 'survey' is not supported")


def test_typo_key_named() -> None:
    doc = _doc()
    it = doc["mission"]["items"][2]
    it["comand"] = it.pop("command")
    _err(doc, "mission item 3", "unknown key 'comand'", "did you mean 'command'")


def test_missing_key_and_wrong_type() -> None:
    doc = _doc()
    del doc["mission"]["items"][0]["autoContinue"]
    _err(doc, "mission item 1", "missing required key 'autoContinue'")
    doc = _doc()
    doc["mission"]["items"][0]["frame"] = "3"
    _err(doc, "mission item 1", "'frame' must be")
    doc = _doc()
    del doc["mission"]["plannedHomePosition"]
    _err(doc, "mission", "plannedHomePosition")


def test_unrelated_unknown_key_is_a_warning() -> None:
    doc = _doc()
    doc["mission"]["items"][1]["myToolsNote"] = "hello"
    p = parse_plan(doc, "x.plan")
    assert len(p.warnings) == 1 and "myToolsNote" in p.warnings[0] and "mission item 2" in p.warnings[0]


def test_bad_values() -> None:
    doc = _doc()
    doc["mission"]["items"][1]["params"][4] = 91.0
    _err(doc, "mission item 2", "latitude 91.0 out of range")
    doc = _doc()
    doc["mission"]["items"][1]["params"][5] = None
    _err(doc, "mission item 2", "latitude/longitude must be finite")
    doc = _doc()
    doc["mission"]["items"][1]["params"] = [0, 0, 0]
    _err(doc, "mission item 2", "7 values")
    doc = _doc()
    doc["geoFence"]["polygons"][0]["polygon"][2] = [47.39, 181.0]
    _err(doc, "geoFence polygon 1 vertex 3", "longitude 181.0 out of range")
    doc = _doc()
    doc["geoFence"]["polygons"][0]["polygon"] = doc["geoFence"]["polygons"][0]["polygon"][:2]
    _err(doc, "geoFence polygon 1", "at least 3 vertices")
    doc = _doc()
    doc["mission"]["items"][1]["frame"] = 1
    _err(doc, "mission item 2", "frame 1")
    doc = _doc()
    doc["fileType"] = "Mission"
    _err(doc, "fileType")
    doc = _doc()
    doc["mission"]["version"] = 3
    _err(doc, "mission", "version 3 not supported")


def test_nan_literal_and_bad_json_name_the_file(tmp_path: Path) -> None:
    f = tmp_path / "nan.plan"
    f.write_text((PLANS / "triangle.plan").read_text().replace("null", "NaN", 1))
    with pytest.raises(PlanError, match=r"nan\.plan: not a valid JSON plan: NaN is not JSON"):
        load_plan(f)
    f.write_text("{ not json")
    with pytest.raises(PlanError, match=r"nan\.plan: not a valid JSON plan"):
        load_plan(f)
    with pytest.raises(PlanError, match="cannot read"):
        load_plan(tmp_path / "missing.plan")


def test_do_jump_uses_doJumpId_and_round_trips() -> None:
    doc = _doc()
    items = doc["mission"]["items"]
    items.append({"autoContinue": True, "command": CMD_DO_JUMP, "doJumpId": 5, "frame": 2,
                  "params": [2, 3, 0, 0, 0, 0, 0], "type": "SimpleItem"})
    p = parse_plan(doc, "x.plan")
    jump = p.mission[-1]
    assert jump.param1 == 1.0 and jump.param2 == 3.0  # doJumpId 2 is the item at seq 1
    back = plan_to_json(p)["mission"]["items"][-1]
    assert back["params"][0] == 2
    items[-1]["params"][0] = 9
    _err(doc, "mission item 5", "DO_JUMP target 9")


def test_fence_v1_ignored_and_rally_v3() -> None:
    doc = _doc()
    doc["geoFence"] = {"version": 1, "polygon": []}
    p = parse_plan(doc, "x.plan")
    assert p.fence == [] and any("version 1 ignored" in w for w in p.warnings)
    doc = _doc()
    doc["rallyPoints"] = {"version": 3, "points": [{"coordinate": [47.3977, 8.5456, 510.0], "frame": 0}]}
    p = parse_plan(doc, "x.plan")
    assert (p.rally[0].frame, p.rally[0].z, p.rally[0].x) == (0, 510.0, 473977000)
    doc["rallyPoints"]["points"][0]["frame"] = 2
    _err(doc, "rally point 1", "frame 2")


def test_offset_moves_positions_not_altitudes_or_non_positions() -> None:
    p = load_plan(PLANS / "square_speed.plan")
    q = offset_plan(p, 3.0, -6.0)
    for a, b in zip(p.mission + p.fence + p.rally, q.mission + q.fence + q.rally, strict=True):
        if a.command == 178:
            assert a == b
            continue
        n, e = ned_offset_m(a.x / 1e7, a.y / 1e7, b.x / 1e7, b.y / 1e7)
        assert n == pytest.approx(3.0, abs=0.02) and e == pytest.approx(-6.0, abs=0.02)
        assert a.z == b.z and a.command == b.command and a.seq == b.seq
    n, e = ned_offset_m(*p.planned_home[:2], *q.planned_home[:2])
    assert (round(n, 2), round(e, 2)) == (3.0, -6.0)
    assert offset_plan(p, 0.0, 0.0) is p
    with pytest.raises(ValueError):
        offset_plan(p, math.nan, 0.0)


def test_downloaded_items_to_plan() -> None:
    p = load_plan(PLANS / "triangle.plan")
    d = plan_from_items(p.mission, p.fence, [], planned_home=None)
    doc = plan_to_json(d)
    assert doc["mission"]["plannedHomePosition"][:2] == [p.mission[0].x / 1e7, p.mission[0].y / 1e7]
    again = parse_plan(copy.deepcopy(doc), "d.plan")
    assert _key(again.mission) == _key(p.mission)
    assert again.fence == p.fence
    bad = plan_from_items(fence=p.fence[:2])
    with pytest.raises(PlanError, match="polygon of 4 vertices is incomplete"):
        plan_to_json(bad)
