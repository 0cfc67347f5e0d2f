"""What `gcs plan upload|download|start|resume|pause|clear` and `gcs goto` do for many drones at once.

One plan for a fleet needs per-drone offsets, or every drone flies to the same points. The
offset rules (`offsets_for`; docs/gcs.md):
- `home` (the default when several drones are selected): drone k's plan is moved by its own home
  minus the plan's plannedHomePosition (HOME_POSITION, horizontal only), so every drone flies the
  plan's pattern around its own spawn point; `goto` moves by the drone's home minus the first
  selected drone's home;
- `none` (the default for one drone): the file's coordinates as they are, as QGC uploads them;
- `spacing N,E`: drone with id i is moved by i * (N, E) metres;
- `ID:N,E` (repeatable): explicit metres per drone id, 0 for the others.
A FILE with `{id}` in its name is one file per drone (`plans/drone_{id}.plan`), offsets `none`.
Altitudes are never shifted (relative frames are relative to each drone's home already).
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from gcs.commands import DroneResult, run_command
from gcs.link import DroneLink, LinkSet, M
from gcs.mission_transfer import Clear, Download, TransferResult, Upload, run_transfers
from gcs.plan import FENCE, MISSION, MISSION_TYPE_NAMES, RALLY, Plan, load_plan, ned_offset_m, offset_plan

PX4_MAIN_AUTO, PX4_SUB_MISSION, PX4_SUB_LOITER = 4, 4, 3
MAV_CMD_MISSION_START = 300
MAV_CMD_DO_REPOSITION = 192
MAV_DO_REPOSITION_FLAGS_CHANGE_MODE = 1
HOME_TIMEOUT_S = 3.0


@dataclass(frozen=True)
class OffsetSpec:
    """How to place one plan for several drones (see the module docstring)."""

    mode: str = "auto"  # auto | none | home | spacing | explicit
    spacing_ne_m: tuple[float, float] = (0.0, 0.0)
    explicit_ne_m: Mapping[int, tuple[float, float]] | None = None


def parse_ne(text: str, what: str) -> tuple[float, float]:
    """'N,E' metres -> (north, east); ValueError with the option's name."""
    parts = text.split(",")
    try:
        if len(parts) != 2:
            raise ValueError
        n, e = (float(p) for p in parts)
    except ValueError:
        raise ValueError(f"{what} {text!r}: expected NORTH,EAST in metres, e.g. 0,3") from None
    if not (math.isfinite(n) and math.isfinite(e)):
        raise ValueError(f"{what} {text!r}: offsets must be finite")
    return n, e


def parse_explicit(items: Sequence[str]) -> dict[int, tuple[float, float]]:
    """['1:0,3', '2:0,6'] -> {1: (0, 3), 2: (0, 6)}."""
    out: dict[int, tuple[float, float]] = {}
    for s in items:
        ident, sep, rest = s.partition(":")
        try:
            if not sep:
                raise ValueError
            i = int(ident)
        except ValueError:
            raise ValueError(f"--offset-m {s!r}: expected ID:NORTH,EAST, e.g. 1:0,3") from None
        if i in out:
            raise ValueError(f"--offset-m: drone {i} given twice")
        out[i] = parse_ne(rest, "--offset-m")
    return out


def home_positions(links: LinkSet, timeout_s: float = HOME_TIMEOUT_S) -> dict[int, tuple[float, float, float]]:
    """{drone: (lat deg, lon deg, AMSL m)} from HOME_POSITION, asked for with MAV_CMD_REQUEST_MESSAGE."""
    need = [ln for ln in links if ln.state.home is None]
    deadline = time.monotonic() + timeout_s
    next_ask = 0.0
    while need and time.monotonic() < deadline:
        if time.monotonic() >= next_ask:
            for ln in need:
                try:
                    ln.mav.command_long_send(ln.sysid, M.MAV_COMP_ID_AUTOPILOT1, M.MAV_CMD_REQUEST_MESSAGE, 0,
                                             M.MAVLINK_MSG_ID_HOME_POSITION, 0, 0, 0, 0, 0, 0)
                except OSError:
                    pass
            next_ask = time.monotonic() + 0.5
        links.poll(0.02)
        need = [ln for ln in need if ln.state.home is None]
    return {ln.drone_id: ln.state.home for ln in links if ln.state.home is not None}


def offsets_for(ids: Sequence[int], spec: OffsetSpec, ref: tuple[float, float] | None,
                homes: Mapping[int, tuple[float, float, float]]) -> dict[int, tuple[float, float]]:
    """(north, east) metres per drone id; ref: the (lat, lon) a `home` offset is measured from."""
    mode = spec.mode
    if mode == "auto":
        mode = "home" if len(ids) > 1 else "none"
    if mode == "none":
        return {i: (0.0, 0.0) for i in ids}
    if mode == "spacing":
        n, e = spec.spacing_ne_m
        return {i: (i * n, i * e) for i in ids}
    if mode == "explicit":
        ex = spec.explicit_ne_m or {}
        unknown = sorted(set(ex) - set(ids))
        if unknown:
            raise ValueError(f"--offset-m names drone(s) {unknown} that are not selected (--drone)")
        return {i: ex.get(i, (0.0, 0.0)) for i in ids}
    if mode == "home":
        missing = [i for i in ids if i not in homes]
        if missing:
            raise RuntimeError(f"no HOME_POSITION from drone(s) {missing} within {HOME_TIMEOUT_S:g} s: cannot place "
                               "the plan at each drone's home (give --offset none, --spacing-m or --offset-m)")
        if ref is None:
            ref = homes[ids[0]][:2]
        return {i: ned_offset_m(ref[0], ref[1], homes[i][0], homes[i][1]) for i in ids}
    raise ValueError(f"unknown offset mode {spec.mode!r}")


def plans_for(path_spec: str, ids: Sequence[int], spec: OffsetSpec, links: LinkSet) -> dict[int, Plan]:
    """The plan each drone gets: one file per drone for a `{id}` template, else one file with offsets."""
    if "{id}" in path_spec:
        if spec.mode not in ("auto", "none"):
            raise ValueError("a per-drone plan file ({id} in FILE) takes no offset options")
        return {i: load_plan(path_spec.replace("{id}", str(i))) for i in ids}
    plan = load_plan(path_spec)
    homes = home_positions(links) if spec.mode == "home" or (spec.mode == "auto" and len(ids) > 1) else {}
    ref = plan.planned_home[:2] if plan.planned_home is not None else None
    offs = offsets_for(ids, spec, ref, homes)
    return {i: offset_plan(plan, *offs[i]) for i in ids}


def _result(i: int, what: str, r: TransferResult) -> DroneResult:
    return DroneResult(i, r.ok, r.status, "" if r.ok else r.reason or what)


def upload(links: LinkSet, plans: Mapping[int, Plan], timeout_s: float) -> list[DroneResult]:
    """MISSION and FENCE (an empty fence clears the drone's, as QGC's upload does), then RALLY when the
    plan has points; each drone's result is its first failure or ACCEPTED with the item counts."""
    results: dict[int, DroneResult] = {}
    for mtype in (MISSION, FENCE, RALLY):
        todo = [i for i in links.links if i not in results and (mtype != RALLY or plans[i].rally)]
        if not todo:
            continue
        sub = links.subset(todo)

        def upload_one(ln: DroneLink, t: int = mtype) -> Upload:  # (a def: mypy infers no lambda with a default)
            return Upload(ln.sysid, plans[ln.drone_id].items(t), t, timeout_s=timeout_s)

        got = run_transfers(sub, upload_one, overall_timeout_s=timeout_s * 8 + 2 * len(plans[todo[0]].items(mtype)))
        for i, r in got.items():
            if not r.ok:
                results[i] = _result(i, MISSION_TYPE_NAMES[mtype], r)
    out = []
    for i in links.links:
        if i in results:
            out.append(results[i])
            continue
        p = plans[i]
        counts = f"{len(p.mission)} mission, {len(p.fence)} fence, {len(p.rally)} rally item(s)"
        out.append(DroneResult(i, True, "ACCEPTED", counts))
    return out


def download(links: LinkSet, timeout_s: float) -> tuple[dict[int, Plan], list[DroneResult]]:
    """The three lists from each drone -> a Plan per drone (plannedHomePosition = HOME_POSITION). A
    refused RALLY download (a vehicle without rally points) leaves the list empty, with a warning."""
    homes = home_positions(links)
    lists: dict[int, dict[int, TransferResult]] = {i: {} for i in links.links}
    for mtype in (MISSION, FENCE, RALLY):
        def download_one(ln: DroneLink, t: int = mtype) -> Download:
            return Download(ln.sysid, t, timeout_s=timeout_s)

        got = run_transfers(links, download_one, overall_timeout_s=timeout_s * 8 + 10)
        for i, r in got.items():
            lists[i][mtype] = r
    plans, out = {}, []
    for i, by_type in lists.items():
        bad = [(t, r) for t, r in by_type.items() if not r.ok and t != RALLY]
        if bad:
            t, r = bad[0]
            out.append(_result(i, MISSION_TYPE_NAMES[t], r))
            continue
        p = Plan(by_type[MISSION].items, by_type[FENCE].items,
                 by_type[RALLY].items if by_type[RALLY].ok else [], homes.get(i), source=f"drone {i}")
        if not by_type[RALLY].ok:
            p.warnings.append(f"drone {i}: rally points not downloaded: {by_type[RALLY].reason}")
        plans[i] = p
        out.append(DroneResult(i, True, "ACCEPTED", f"{len(p.mission)} mission, {len(p.fence)} fence, "
                                                    f"{len(p.rally)} rally item(s)"))
    return plans, out


def clear(links: LinkSet, types: Sequence[int], timeout_s: float) -> list[DroneResult]:
    results: dict[int, DroneResult] = {}
    for mtype in types:
        todo = [i for i in links.links if i not in results]
        def clear_one(ln: DroneLink, t: int = mtype) -> Clear:
            return Clear(ln.sysid, t, timeout_s=timeout_s)

        got = run_transfers(links.subset(todo), clear_one, overall_timeout_s=timeout_s * 8)
        for i, r in got.items():
            if not r.ok:
                results[i] = _result(i, MISSION_TYPE_NAMES[mtype], r)
    return [results.get(i, DroneResult(i, True, "ACCEPTED")) for i in links.links]


def start(links: LinkSet, first_seq: int, timeout_s: float) -> list[DroneResult]:
    """MAV_CMD_MISSION_START (param1 = first item): PX4 switches to AUTO.MISSION and arms (QGC's
    and MAVProxy's way); a refusal carries the drone's reason (no mission, not ready)."""
    return run_command(links, MAV_CMD_MISSION_START, (float(first_seq), 0.0), timeout_s=timeout_s)


def set_auto_mode(links: LinkSet, sub_mode: int, timeout_s: float) -> list[DroneResult]:
    """DO_SET_MODE AUTO.<sub>: MISSION to resume at the current item (MAVSDK's start/resume), LOITER
    (HOLD) to pause (QGC's and MAVSDK's pause)."""
    return run_command(links, M.MAV_CMD_DO_SET_MODE,
                       (float(M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(PX4_MAIN_AUTO), float(sub_mode)),
                       timeout_s=timeout_s)


def goto(links: LinkSet, lat_deg: float, lon_deg: float, alt_m: float, amsl: bool, spec: OffsetSpec,
         timeout_s: float) -> list[DroneResult]:
    """MAV_CMD_DO_REPOSITION as COMMAND_INT in MAV_FRAME_GLOBAL (QGC's "go to location"): ground speed
    -1 (default), CHANGE_MODE flag, yaw NaN (keep), x/y degE7, z AMSL. A relative ALT is above each
    drone's own home (HOME_POSITION altitude added here)."""
    ids = list(links.links)
    need_home = not amsl or spec.mode == "home" or (spec.mode == "auto" and len(ids) > 1)
    homes = home_positions(links) if need_home else {}
    missing = [i for i in ids if i not in homes] if not amsl else []
    if missing:
        raise RuntimeError(f"no HOME_POSITION from drone(s) {missing}: cannot make ALT relative to home "
                           "(give --amsl)")
    offs = offsets_for(ids, spec, None, homes)
    targets: dict[int, tuple[int, int, float]] = {}
    for i in ids:
        n, e = offs[i]
        lat = lat_deg + math.degrees(n / 6378137.0)
        lon = lon_deg + math.degrees(e / (6378137.0 * math.cos(math.radians(lat_deg))))
        z = alt_m if amsl else alt_m + homes[i][2]
        targets[i] = (int(round(lat * 1e7)), int(round(lon * 1e7)), float(z))

    def send(ln: DroneLink, _confirmation: int) -> None:
        x, y, z = targets[ln.drone_id]
        try:
            ln.mav.command_int_send(ln.sysid, M.MAV_COMP_ID_AUTOPILOT1, M.MAV_FRAME_GLOBAL, MAV_CMD_DO_REPOSITION,
                                    0, 0, -1.0, float(MAV_DO_REPOSITION_FLAGS_CHANGE_MODE), 0.0, math.nan, x, y, z)
        except OSError:
            pass

    return run_command(links, MAV_CMD_DO_REPOSITION, timeout_s=timeout_s, sender=send)


def write_download(plans: Mapping[int, Plan], out: str, ids: Sequence[int]) -> list[Path]:
    """Save each drone's plan: OUT as given for one drone, OUT with `{id}` (or _<id> before the suffix)
    for several."""
    from gcs.plan import save_plan

    paths = []
    for i in ids:
        if i not in plans:
            continue
        if "{id}" in out:
            p = Path(out.replace("{id}", str(i)))
        elif len(ids) > 1:
            q = Path(out)
            p = q.with_name(f"{q.stem}_{i}{q.suffix or '.plan'}")
        else:
            p = Path(out)
        save_plan(plans[i], p)
        paths.append(p)
    return paths
