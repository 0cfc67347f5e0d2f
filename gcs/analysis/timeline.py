"""A run's timeline for report.md: when companions were away, when the Zenoh router was gone, and
what every drone's modes did after the mission started (the failsafes among them).

Inputs: sim_metrics.json's `companion_absences` (the lockstep barrier's: drone, from_t_s, to_t_s)
and `router_outages` (t_s, wall_s), and truth.npz's per-drone `mode` and `armed` at the
recorder's rate. Drones with the same event at the same time are reported on one line. Sim
seconds throughout; pure (no files).
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from simulator.autopilot.modes import FlightMode
from swarm_wire.ids import id_ranges

MAX_LINES = 40


def _mode_name(mode: int, armed: bool) -> str:
    if not armed:
        return "DISARMED"
    try:
        return FlightMode(int(mode)).name
    except ValueError:
        return f"mode {mode}"


def timeline_events(t_s: np.ndarray, mode: np.ndarray, armed: np.ndarray, absences: Sequence[Mapping[str, Any]],
                    outages: Sequence[Mapping[str, Any]], t0_s: float) -> list[dict[str, Any]]:
    """Events sorted by sim time: {"t_s", "event", "drones", ...}. Mode changes only from the mission
    start t0_s on (take-off and the OFFBOARD entry before it are not events)."""
    events: list[dict[str, Any]] = []
    groups: dict[tuple[float, float | None], list[int]] = defaultdict(list)
    for a in absences:
        groups[(float(a["from_t_s"]), None if a.get("to_t_s") is None else float(a["to_t_s"]))].append(int(a["drone"]))
    for (f, to), drones in groups.items():
        events.append({"t_s": f, "event": "away", "drones": sorted(drones), "to_t_s": to})
    for o in outages:
        events.append({"t_s": float(o["t_s"]), "event": "router_outage", "wall_s": o.get("wall_s"), "drones": []})
    changes: dict[tuple[float, str, str], list[int]] = defaultdict(list)
    if len(t_s):
        names = np.vectorize(_mode_name, otypes=[object])(mode, armed)
        start = int(np.searchsorted(t_s, t0_s))
        for k in range(max(start, 1), len(t_s)):
            for i in np.flatnonzero(names[k] != names[k - 1]).tolist():
                changes[(round(float(t_s[k]), 2), names[k - 1, i], names[k, i])].append(i)
    for (t, was, now), drones in changes.items():
        events.append({"t_s": t, "event": "mode", "from": was, "to": now, "drones": sorted(drones)})
    order = {"router_outage": 0, "away": 1, "mode": 2}
    return sorted(events, key=lambda e: (e["t_s"], order[e["event"]]))


def timeline_lines(events: Sequence[Mapping[str, Any]], end_t_s: float) -> list[str]:
    """report.md's lines for timeline_events (at most MAX_LINES, then a count of the rest)."""
    out = []
    for e in events[:MAX_LINES]:
        t = f"t = {e['t_s']:.2f} s"
        if e["event"] == "away":
            to = e["to_t_s"]
            span = (f"to t = {to:.2f} s ({to - e['t_s']:.2f} s)" if to is not None
                    else f"to the end of the run ({end_t_s - e['t_s']:.2f} s)")
            out.append(f"- {t}: {id_ranges(e['drones'])} away (no setpoint within the lockstep timeout; "
                       f"the clock did not wait for them) {span}")
        elif e["event"] == "router_outage":
            wall = e["wall_s"]
            out.append(f"- {t}: the Zenoh router was gone" + (f" for {wall:.1f} s of wall time" if wall else
                                                                " to the end of the run")
                       + "; a lockstep clock held meanwhile")
        else:
            out.append(f"- {t}: {id_ranges(e['drones'])} {e['from']} -> {e['to']}")
    if len(events) > MAX_LINES:
        out.append(f"- ... {len(events) - MAX_LINES} more events in metrics.json (`timeline`)")
    return out
