"""QGroundControl .plan files <-> MAVLink MISSION_ITEM_INT tuples (pure: no sockets, no clock).

A .plan is JSON (QGC's "Plan File Format" page; keys as QGC's MissionController,
SimpleMissionItem/MissionItem, GeoFenceController and RallyPointController read them):
`fileType` "Plan", `version` 1, `mission` (version 2: `items`, `plannedHomePosition`
[lat, lon, AMSL alt], `firmwareType`, optional `cruiseSpeed`, `hoverSpeed`, `vehicleType`,
`globalPlanAltitudeMode`), `geoFence` (version 2: `polygons` [{inclusion, polygon [[lat, lon]...],
version 1}], `circles` [{inclusion, circle {center [lat, lon], radius}, version 1}], optional
`breachReturn`) and `rallyPoints` (version 2: `points` [[lat, lon, alt above home]...]; version 3:
[{coordinate [lat, lon, alt], frame}]).

MAVLink encoding (the mission microservice, as PX4 reads it):
- MISSION: one item per SimpleItem, frame/command/autoContinue/params as written; global frames
  carry x/y as degE7 ints. DO_JUMP's param1 names the target's `doJumpId` (QGC numbers its items
  from 1, home being 0); on the wire it is the target's 0-based seq (QGC does the same -1/+1 for
  PX4, which gets no home item). ComplexItems (survey, corridor and structure scans) are rejected:
  expanding them needs QGC's camera and transect logic.
- FENCE: a polygon is `count` items MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION/EXCLUSION, each with
  param1 = count; a circle one MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION/EXCLUSION with param1 = radius (m).
  Frame MAV_FRAME_GLOBAL (the altitude is not used).
- RALLY: MAV_CMD_NAV_RALLY_POINT per point, in the point's altitude frame.

Bad input (not JSON, NaN or Infinity literals, a missing or mistyped key QGC requires, an unknown
key close to a known one, latitude/longitude out of range, a non-finite position) raises
`PlanError` naming the file and the item. Other unknown keys become `Plan.warnings` (QGC ignores
them). Offsets (`offset_plan`) move every horizontal position by metres north/east with the
simulator's flat-earth model (simulator/mavlink/telemetry.py Origin); altitudes stay.
"""

from __future__ import annotations

import difflib
import json
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal, NamedTuple, TypeGuard, overload

from simulator.mavlink.telemetry import EARTH_RADIUS_M

MISSION, FENCE, RALLY = 0, 1, 2  # MAV_MISSION_TYPE
MISSION_TYPE_NAMES = {MISSION: "mission", FENCE: "fence", RALLY: "rally"}
FRAME_GLOBAL, FRAME_MISSION, FRAME_GLOBAL_RELATIVE_ALT = 0, 2, 3
FRAME_GLOBAL_INT, FRAME_GLOBAL_RELATIVE_ALT_INT, FRAME_GLOBAL_TERRAIN_ALT, FRAME_GLOBAL_TERRAIN_ALT_INT = 5, 6, 10, 11
GLOBAL_FRAMES = frozenset((FRAME_GLOBAL, FRAME_GLOBAL_RELATIVE_ALT, FRAME_GLOBAL_INT, FRAME_GLOBAL_RELATIVE_ALT_INT,
                           FRAME_GLOBAL_TERRAIN_ALT, FRAME_GLOBAL_TERRAIN_ALT_INT))
MISSION_FRAMES = GLOBAL_FRAMES | {FRAME_MISSION}
CMD_DO_JUMP = 177
CMD_FENCE_POLY_IN, CMD_FENCE_POLY_OUT, CMD_FENCE_CIRCLE_IN, CMD_FENCE_CIRCLE_OUT = 5001, 5002, 5003, 5004
CMD_RALLY_POINT = 5100
# commands whose x/y/z are a position (MAV_CMD docs): these need a finite, in-range coordinate
POSITION_COMMANDS = frozenset((16, 17, 18, 19, 21, 22, 31, 82, 84, 85, 195, 201, 5100))
_QGC_FIRMWARE_PX4 = 12  # MAV_AUTOPILOT_PX4
_QGC_VEHICLE_QUAD = 2  # MAV_TYPE_QUADROTOR


class PlanError(ValueError):
    """A .plan that QGC would refuse or that cannot fly: the message names the file and the item."""


class MissionItemInt(NamedTuple):
    """One MISSION_ITEM_INT's fields (x, y: degE7 in global frames, z: metres in the item's frame)."""

    seq: int
    frame: int
    command: int
    current: int
    autocontinue: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: int
    y: int
    z: float
    mission_type: int


@dataclass
class Plan:
    """A plan as the vehicle stores it: the three item lists plus what only the file carries."""

    mission: list[MissionItemInt] = field(default_factory=list)
    fence: list[MissionItemInt] = field(default_factory=list)
    rally: list[MissionItemInt] = field(default_factory=list)
    planned_home: tuple[float, float, float] | None = None  # lat deg, lon deg, AMSL m
    cruise_speed_mps: float | None = None
    hover_speed_mps: float | None = None
    source: str = "<plan>"
    warnings: list[str] = field(default_factory=list)

    def items(self, mission_type: int) -> list[MissionItemInt]:
        return {MISSION: self.mission, FENCE: self.fence, RALLY: self.rally}[mission_type]


# ---- JSON validation ------------------------------------------------------------------------------
_NUM = (int, float)


def _reject_constant(name: str) -> float:
    raise ValueError(f"{name} is not JSON (QGC writes an unset value as null)")


def _is_num(v: Any) -> TypeGuard[int | float]:
    return isinstance(v, _NUM) and not isinstance(v, bool)


def _type_ok(v: Any, kind: str) -> bool:
    return {"num": _is_num(v), "int": _is_num(v) and float(v).is_integer(), "bool": isinstance(v, bool),
            "str": isinstance(v, str), "list": isinstance(v, list), "dict": isinstance(v, dict),
            "num|null": v is None or _is_num(v)}[kind]


class _Checker:
    """Key checks with QGC's rules (required keys present and typed), plus a typo guard."""

    def __init__(self, source: str, warnings: list[str]) -> None:
        self.source = source
        self.warnings = warnings

    def fail(self, where: str, msg: str) -> PlanError:
        return PlanError(f"{self.source}: {where}: {msg}")

    def keys(self, obj: Any, where: str, required: Mapping[str, str], optional: Mapping[str, str]) -> dict:
        if not isinstance(obj, dict):
            raise self.fail(where, f"expected a JSON object, got {type(obj).__name__}")
        known = {**required, **optional}
        missing = [k for k in required if k not in obj]
        for k in obj:
            if k in known:
                continue
            near = difflib.get_close_matches(k, list(known), n=1, cutoff=0.8)
            if near and near[0] not in obj:
                raise self.fail(where, f"unknown key {k!r} (did you mean {near[0]!r}?)")
            self.warnings.append(f"{self.source}: {where}: unknown key {k!r} ignored (QGC ignores it too)")
        if missing:
            raise self.fail(where, f"missing required key {missing[0]!r}")
        for k, kind in known.items():
            if k in obj and not _type_ok(obj[k], kind):
                raise self.fail(where, f"key {k!r} must be {kind.replace('num', 'a number')}, got {obj[k]!r}")
        return obj

    def version(self, obj: dict, where: str, allowed: Iterable[int]) -> int:
        v = obj.get("version")
        allowed = tuple(allowed)
        if not (_is_num(v) and int(v) in allowed and float(v).is_integer()):
            raise self.fail(where, f"version {v!r} not supported (expected {' or '.join(map(str, allowed))})")
        return int(v)

    def latlon(self, lat: Any, lon: Any, where: str) -> tuple[float, float]:
        if not (_is_num(lat) and _is_num(lon) and math.isfinite(lat) and math.isfinite(lon)):
            raise self.fail(where, f"latitude/longitude must be finite numbers, got {lat!r}, {lon!r}")
        if not -90.0 <= lat <= 90.0:
            raise self.fail(where, f"latitude {lat} out of range [-90, 90]")
        if not -180.0 <= lon <= 180.0:
            raise self.fail(where, f"longitude {lon} out of range [-180, 180]")
        return float(lat), float(lon)

    @overload
    def coord(self, v: Any, where: str, with_alt: Literal[True]) -> tuple[float, float, float]: ...
    @overload
    def coord(self, v: Any, where: str, with_alt: Literal[False]) -> tuple[float, float]: ...

    def coord(self, v: Any, where: str, with_alt: bool) -> tuple[float, float] | tuple[float, float, float]:
        if not (isinstance(v, list) and len(v) in ((3,) if with_alt else (2, 3))):
            raise self.fail(where, f"expected [latitude, longitude{', altitude' if with_alt else ''}], got {v!r}")
        lat, lon = self.latlon(v[0], v[1], where)
        if not with_alt:
            return lat, lon
        alt = v[2]
        if not (_is_num(alt) and math.isfinite(alt)):
            raise self.fail(where, f"altitude must be a finite number, got {alt!r}")
        return lat, lon, float(alt)


def _e7(deg: float) -> int:
    return int(round(deg * 1e7))


def _f(v: Any) -> float:
    return math.nan if v is None else float(v)


# ---- .plan -> items -----------------------------------------------------------------------------
def parse_plan(doc: Any, source: str = "<plan>") -> Plan:
    """A parsed .plan JSON document -> Plan (raises PlanError naming `source` and the item)."""
    plan = Plan(source=source)
    ck = _Checker(source, plan.warnings)
    ck.keys(doc, "top level", {"fileType": "str", "version": "num", "mission": "dict"},
            {"groundStation": "str", "geoFence": "dict", "rallyPoints": "dict"})
    if doc["fileType"] != "Plan":
        raise ck.fail("top level", f"fileType {doc['fileType']!r} is not 'Plan'")
    ck.version(doc, "top level", (1,))
    _parse_mission(ck, doc["mission"], plan)
    if "geoFence" in doc:
        plan.fence = _parse_fence(ck, doc["geoFence"])
    if "rallyPoints" in doc:
        plan.rally = _parse_rally(ck, doc["rallyPoints"])
    return plan


def load_plan(path: str | Path) -> Plan:
    """Read a .plan file (PlanError for unreadable files, bad JSON and bad content)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise PlanError(f"{p}: cannot read: {exc}") from None
    try:
        doc = json.loads(text, parse_constant=_reject_constant)
    except ValueError as exc:  # json.JSONDecodeError is a ValueError, so is the NaN refusal
        raise PlanError(f"{p}: not a valid JSON plan: {exc}") from None
    return parse_plan(doc, str(p))


def _parse_mission(ck: _Checker, m: dict, plan: Plan) -> None:
    ck.keys(m, "mission", {"version": "num", "items": "list", "plannedHomePosition": "list", "firmwareType": "num"},
            {"vehicleType": "num", "cruiseSpeed": "num", "hoverSpeed": "num", "globalPlanAltitudeMode": "num"})
    ck.version(m, "mission", (2,))
    plan.planned_home = ck.coord(m["plannedHomePosition"], "mission.plannedHomePosition", with_alt=True)
    for key, attr in (("cruiseSpeed", "cruise_speed_mps"), ("hoverSpeed", "hover_speed_mps")):
        if key in m:
            v = float(m[key])
            if not (math.isfinite(v) and v > 0):
                raise ck.fail(f"mission.{key}", f"must be a positive speed in m/s, got {m[key]!r}")
            setattr(plan, attr, v)
    raw: list[tuple[str, dict]] = []
    for k, it in enumerate(m["items"]):
        where = f"mission item {k + 1}"
        if not isinstance(it, dict):
            raise ck.fail(where, f"expected a JSON object, got {type(it).__name__}")
        kind = it.get("type")
        if kind == "ComplexItem":
            name = it.get("complexItemType", "?")
            raise ck.fail(where, f"ComplexItem {name!r} is not supported (survey/corridor/structure scans need "
                                 "QGC to expand them: in QGC, upload the plan to a vehicle and download it again, "
                                 "or export it as waypoints)")
        if kind != "SimpleItem":
            raise ck.fail(where, f"type {kind!r} must be 'SimpleItem'")
        raw.append((where, ck.keys(it, where, {"type": "str", "frame": "int", "command": "int", "params": "list",
                                               "autoContinue": "bool"},
                                   {"doJumpId": "int", "AMSLAltAboveTerrain": "num|null", "Altitude": "num|null",
                                    "AltitudeMode": "num|null"})))
    jump_ids = {int(it["doJumpId"]): seq for seq, (_, it) in enumerate(raw) if "doJumpId" in it}
    plan.mission = [_simple_item(ck, where, seq, it, jump_ids, len(raw)) for seq, (where, it) in enumerate(raw)]


def _simple_item(ck: _Checker, where: str, seq: int, it: dict, jump_ids: dict[int, int], count: int) -> MissionItemInt:
    cmd, frame = int(it["command"]), int(it["frame"])
    if not 0 <= cmd <= 65535:
        raise ck.fail(where, f"command {cmd} is not a MAV_CMD (0..65535)")
    params = it["params"]
    if len(params) != 7:
        raise ck.fail(where, f"'params' must hold 7 values (param1..4, latitude, longitude, altitude), "
                             f"got {len(params)}")
    for j, v in enumerate(params):
        if not (v is None or (_is_num(v) and math.isfinite(v))):
            raise ck.fail(where, f"param{j + 1} must be a finite number or null, got {v!r}")
    if frame not in MISSION_FRAMES:
        raise ck.fail(where, f"frame {frame} is not a global frame or MAV_FRAME_MISSION (PX4 flies missions in "
                             "global frames)")
    p1, p2, p3, p4 = (_f(v) for v in params[:4])
    if cmd in POSITION_COMMANDS:
        if frame not in GLOBAL_FRAMES:
            raise ck.fail(where, f"command {cmd} has a position and needs a global frame, got frame {frame}")
        lat, lon = ck.latlon(params[4], params[5], where)
        if params[6] is None:
            raise ck.fail(where, "altitude (params[6]) must be a number, got null")
        x, y, z = _e7(lat), _e7(lon), float(params[6])
    elif frame in GLOBAL_FRAMES:  # no position, but a global frame: x/y still travel as degE7
        lat, lon = ck.latlon(params[4] or 0.0, params[5] or 0.0, where)
        x, y, z = _e7(lat), _e7(lon), float(params[6] or 0.0)
    else:  # MAV_FRAME_MISSION: x/y are plain integers
        for j in (4, 5):
            if params[j] is not None and not float(params[j]).is_integer():
                raise ck.fail(where, f"param{j + 1} = {params[j]} must be a whole number (frame MAV_FRAME_MISSION)")
        x, y, z = int(params[4] or 0), int(params[5] or 0), float(params[6] or 0.0)
    if cmd == CMD_DO_JUMP:
        target = int(p1) if math.isfinite(p1) else -1
        tseq = jump_ids.get(target, target - 1) if jump_ids else target - 1
        if not 0 <= tseq < count:
            raise ck.fail(where, f"DO_JUMP target {params[0]!r} is no item's doJumpId")
        p1 = float(tseq)
    return MissionItemInt(seq, frame, cmd, 0, int(bool(it["autoContinue"])), p1, p2, p3, p4, x, y, z, MISSION)


def _parse_fence(ck: _Checker, g: dict) -> list[MissionItemInt]:
    if "version" in g and g["version"] == 1 and "polygons" not in g:
        ck.warnings.append(f"{ck.source}: geoFence version 1 ignored (QGC ignores it too)")
        return []
    ck.keys(g, "geoFence", {"version": "num", "polygons": "list", "circles": "list"}, {"breachReturn": "list"})
    ck.version(g, "geoFence", (2,))
    out: list[MissionItemInt] = []
    for k, poly in enumerate(g["polygons"]):
        where = f"geoFence polygon {k + 1}"
        ck.keys(poly, where, {"inclusion": "bool", "polygon": "list", "version": "num"}, {})
        ck.version(poly, where, (1,))
        pts = [ck.coord(v, f"{where} vertex {j + 1}", with_alt=False) for j, v in enumerate(poly["polygon"])]
        if len(pts) < 3:
            raise ck.fail(where, f"a polygon needs at least 3 vertices, got {len(pts)}")
        cmd = CMD_FENCE_POLY_IN if poly["inclusion"] else CMD_FENCE_POLY_OUT
        for lat, lon in pts:
            out.append(MissionItemInt(len(out), FRAME_GLOBAL, cmd, 0, 1, float(len(pts)), 0.0, 0.0, 0.0,
                                      _e7(lat), _e7(lon), 0.0, FENCE))
    for k, c in enumerate(g["circles"]):
        where = f"geoFence circle {k + 1}"
        ck.keys(c, where, {"inclusion": "bool", "circle": "dict", "version": "num"}, {"homeCentered": "bool"})
        ck.version(c, where, (1,))
        ck.keys(c["circle"], f"{where}.circle", {"center": "list", "radius": "num"}, {})
        lat, lon = ck.coord(c["circle"]["center"], f"{where} center", with_alt=False)
        r = float(c["circle"]["radius"])
        if not (math.isfinite(r) and r > 0):
            raise ck.fail(where, f"radius must be a positive number of metres, got {c['circle']['radius']!r}")
        cmd = CMD_FENCE_CIRCLE_IN if c["inclusion"] else CMD_FENCE_CIRCLE_OUT
        out.append(MissionItemInt(len(out), FRAME_GLOBAL, cmd, 0, 1, r, 0.0, 0.0, 0.0, _e7(lat), _e7(lon), 0.0, FENCE))
    return out


def _parse_rally(ck: _Checker, r: dict) -> list[MissionItemInt]:
    ck.keys(r, "rallyPoints", {"version": "num", "points": "list"}, {})
    version = ck.version(r, "rallyPoints", (2, 3))
    out: list[MissionItemInt] = []
    for k, p in enumerate(r["points"]):
        where = f"rally point {k + 1}"
        if version == 2:
            frame, coord = FRAME_GLOBAL_RELATIVE_ALT, p
        else:
            ck.keys(p, where, {"coordinate": "list", "frame": "int"}, {})
            frame, coord = int(p["frame"]), p["coordinate"]
            if frame not in GLOBAL_FRAMES:
                raise ck.fail(where, f"frame {frame} is not a global frame")
        lat, lon, alt = ck.coord(coord, where, with_alt=True)
        out.append(MissionItemInt(k, frame, CMD_RALLY_POINT, 0, 1, 0.0, 0.0, 0.0, 0.0, _e7(lat), _e7(lon), alt, RALLY))
    return out


# ---- items -> .plan -----------------------------------------------------------------------------
def _json_num(v: float) -> float | None:
    return None if not math.isfinite(v) else (int(v) if float(v).is_integer() and abs(v) < 2**53 else float(v))


def plan_to_json(plan: Plan) -> dict[str, Any]:
    """The plan as QGC writes it (downloaded items -> .plan; DO_JUMP targets as doJumpIds)."""
    items = []
    for it in plan.mission:
        p1 = it.param1 + 1 if it.command == CMD_DO_JUMP else it.param1
        if it.frame in GLOBAL_FRAMES:
            xyz = [it.x / 1e7, it.y / 1e7, it.z]
        else:
            xyz = [it.x, it.y, it.z]
        params = [_json_num(v) for v in (p1, it.param2, it.param3, it.param4, *xyz)]
        alt_mode = {FRAME_GLOBAL_RELATIVE_ALT: 0, FRAME_GLOBAL: 1, FRAME_GLOBAL_TERRAIN_ALT: 3}.get(it.frame)
        item: dict[str, Any] = {"autoContinue": bool(it.autocontinue), "command": it.command,
                                "doJumpId": it.seq + 1, "frame": it.frame, "params": params, "type": "SimpleItem"}
        if it.command in POSITION_COMMANDS and alt_mode is not None:
            item.update({"AMSLAltAboveTerrain": None, "Altitude": _json_num(it.z), "AltitudeMode": alt_mode})
        items.append(item)
    polygons, circles = [], []
    k = 0
    fence = plan.fence
    while k < len(fence):
        it = fence[k]
        if it.command in (CMD_FENCE_POLY_IN, CMD_FENCE_POLY_OUT):
            n = int(it.param1)
            verts = fence[k:k + n]
            if n < 3 or len(verts) < n or any(v.command != it.command for v in verts):
                raise PlanError(f"{plan.source}: fence item {k}: polygon of {n} vertices is incomplete")
            polygons.append({"inclusion": it.command == CMD_FENCE_POLY_IN,
                             "polygon": [[v.x / 1e7, v.y / 1e7] for v in verts], "version": 1})
            k += n
        elif it.command in (CMD_FENCE_CIRCLE_IN, CMD_FENCE_CIRCLE_OUT):
            circles.append({"circle": {"center": [it.x / 1e7, it.y / 1e7], "radius": _json_num(it.param1)},
                            "inclusion": it.command == CMD_FENCE_CIRCLE_IN, "version": 1})
            k += 1
        else:
            raise PlanError(f"{plan.source}: fence item {k}: command {it.command} is not a fence item")
    points = [{"coordinate": [it.x / 1e7, it.y / 1e7, _json_num(it.z)], "frame": it.frame} for it in plan.rally]
    home = plan.planned_home
    if home is None:
        first = next((it for it in plan.mission if it.frame in GLOBAL_FRAMES and it.command in POSITION_COMMANDS),
                     None)
        home = (first.x / 1e7, first.y / 1e7, 0.0) if first is not None else (0.0, 0.0, 0.0)
    mission: dict[str, Any] = {"firmwareType": _QGC_FIRMWARE_PX4, "globalPlanAltitudeMode": 0, "items": items,
                               "plannedHomePosition": [home[0], home[1], _json_num(home[2])],
                               "vehicleType": _QGC_VEHICLE_QUAD, "version": 2}
    if plan.cruise_speed_mps is not None:
        mission["cruiseSpeed"] = plan.cruise_speed_mps
    if plan.hover_speed_mps is not None:
        mission["hoverSpeed"] = plan.hover_speed_mps
    return {"fileType": "Plan", "geoFence": {"circles": circles, "polygons": polygons, "version": 2},
            "groundStation": "swarm-sitl gcs", "mission": mission,
            "rallyPoints": {"points": points, "version": 3}, "version": 1}


def save_plan(plan: Plan, path: str | Path) -> None:
    Path(path).write_text(json.dumps(plan_to_json(plan), indent=4, allow_nan=False) + "\n", encoding="utf-8")


def plan_from_items(mission: Sequence[MissionItemInt] = (), fence: Sequence[MissionItemInt] = (),
                    rally: Sequence[MissionItemInt] = (), planned_home: tuple[float, float, float] | None = None,
                    source: str = "<download>") -> Plan:
    """A Plan from downloaded item lists (seq order as given)."""
    return Plan(list(mission), list(fence), list(rally), planned_home, source=source)


# ---- offsets -------------------------------------------------------------------------------------
def _shift(it: MissionItemInt, north_m: float, east_m: float) -> MissionItemInt:
    lat = it.x / 1e7
    dlat = math.degrees(north_m / EARTH_RADIUS_M)
    dlon = math.degrees(east_m / (EARTH_RADIUS_M * math.cos(math.radians(lat))))
    return it._replace(x=_e7(lat + dlat), y=_e7(it.y / 1e7 + dlon))


def _has_position(it: MissionItemInt) -> bool:
    return it.frame in GLOBAL_FRAMES and (it.command in POSITION_COMMANDS or it.mission_type != MISSION
                                          or it.x != 0 or it.y != 0)


def offset_plan(plan: Plan, north_m: float, east_m: float) -> Plan:
    """The plan moved north_m / east_m (flat earth at each point's latitude); altitudes unchanged."""
    if not (math.isfinite(north_m) and math.isfinite(east_m)):
        raise ValueError(f"offset must be finite, got {north_m}, {east_m}")
    if north_m == 0.0 and east_m == 0.0:
        return plan

    def move(items: list[MissionItemInt]) -> list[MissionItemInt]:
        return [_shift(it, north_m, east_m) if _has_position(it) else it for it in items]

    home = plan.planned_home
    if home is not None:
        home = (home[0] + math.degrees(north_m / EARTH_RADIUS_M),
                home[1] + math.degrees(east_m / (EARTH_RADIUS_M * math.cos(math.radians(home[0])))), home[2])
    return replace(plan, mission=move(plan.mission), fence=move(plan.fence), rally=move(plan.rally),
                   planned_home=home, warnings=list(plan.warnings))


def ned_offset_m(lat0_deg: float, lon0_deg: float, lat_deg: float, lon_deg: float) -> tuple[float, float]:
    """(north, east) metres from (lat0, lon0) to (lat, lon) in the same flat-earth model."""
    north = math.radians(lat_deg - lat0_deg) * EARTH_RADIUS_M
    east = math.radians(lon_deg - lon0_deg) * EARTH_RADIUS_M * math.cos(math.radians(lat0_deg))
    return north, east


def item_summary(it: MissionItemInt) -> str:
    """One line for logs: 'seq 2: NAV_WAYPOINT frame 3 (47.3979000, 8.5456000, 10.0)'."""
    from gcs.link import M

    name = M.enums["MAV_CMD"][it.command].name.removeprefix("MAV_CMD_") if it.command in M.enums["MAV_CMD"] \
        else str(it.command)
    where = f" ({it.x / 1e7:.7f}, {it.y / 1e7:.7f}, {it.z:g})" if it.frame in GLOBAL_FRAMES else ""
    return f"seq {it.seq}: {name} frame {it.frame}{where}"
