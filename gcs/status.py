"""Fleet status: per-drone rows from MAVLink telemetry + Zenoh bus stats, as JSON or a rich table.

The JSON row layout is documented in docs/gcs.md; keep the two in step.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from typing import Any

from gcs.link import DroneLink, LinkSet, M
from gcs.target import FleetTarget
from simulator.autopilot import modes

JSON_FIELDS = ("id", "online", "state", "mode", "custom_mode", "armed", "system_status", "pos_ned_m", "alt_m",
               "vel_ned_mps", "speed_mps", "battery_pct", "heartbeat_age_s", "companion", "neighbours",
               "delivery_ratio", "rejected_mavlink", "rejected_bus", "rejected", "mission_seq", "mission_total",
               "setpoint")
LANDED = {0: "?", 1: "ground", 2: "air", 3: "takeoff", 4: "landing"}
# wall seconds without any message after which a drone that was online counts as LOST: the
# endpoint streams at 50 Hz and sends a keep-alive HEARTBEAT after 1 s without one (a held or
# slow lockstep clock), so a healthy link never goes quiet for this long
LINK_LOST_S = 1.5
STATES = ("OFFLINE", "LOST", "CRASHED", "FAILSAFE", "DISARMED", "LANDED", "FLYING", "ARMED")
STATE_STYLE = {"OFFLINE": "red", "LOST": "bold red", "CRASHED": "bold white on red", "FAILSAFE": "yellow",
               "DISARMED": "dim", "LANDED": "cyan"}
_CRASH_STATES = {M.MAV_STATE_EMERGENCY, M.MAV_STATE_FLIGHT_TERMINATION}


def vehicle_state(online: bool, lost: bool, system_status: int | None, armed: bool | None,
                  landed_state: int | None) -> str:
    """One word for a drone (docs/gcs.md), from its HEARTBEAT and EXTENDED_SYS_STATE.

    OFFLINE never heard, LOST heard but silent for LINK_LOST_S, CRASHED system_status EMERGENCY
    (the simulator's crash) or FLIGHT_TERMINATION, FAILSAFE armed with system_status CRITICAL
    (PX4's failsafe), DISARMED, LANDED armed on the ground (before takeoff or before the
    auto-disarm), FLYING armed in the air (also taking off or landing), ARMED armed, landed
    state not known yet.
    """
    if not online:
        return "OFFLINE"
    if lost:
        return "LOST"
    if system_status in _CRASH_STATES:
        return "CRASHED"
    if not armed:
        return "DISARMED"
    if system_status == M.MAV_STATE_CRITICAL:
        return "FAILSAFE"
    if landed_state == M.MAV_LANDED_STATE_ON_GROUND:
        return "LANDED"
    if landed_state in (M.MAV_LANDED_STATE_IN_AIR, M.MAV_LANDED_STATE_TAKEOFF, M.MAV_LANDED_STATE_LANDING):
        return "FLYING"
    return "ARMED"


ECHO_FRESH_S = 1.5  # a setpoint echo older than this (wall s) no longer says what the drone tracks
# POSITION_TARGET_TYPEMASK ignore bits per part
_IGNORE_POS, _IGNORE_VEL, _IGNORE_ACC = 1 | 2 | 4, 8 | 16 | 32, 64 | 128 | 256


def position_target_kind(type_mask: int) -> str:
    """'pos', 'vel', 'pos+vel', 'acc', 'vel+acc', ... from a POSITION_TARGET_LOCAL_NED type_mask: a part is
    used unless all three of its ignore bits are set; '-' when none is."""
    parts = [name for name, bits in (("pos", _IGNORE_POS), ("vel", _IGNORE_VEL), ("acc", _IGNORE_ACC))
             if type_mask & bits != bits]
    return "+".join(parts) or "-"


def setpoint_kind(mode: str | None, pos_target: tuple[float, int] | None, att_target_wall_s: float,
                  now: float) -> str:
    """The offboard setpoint a drone tracks: 'att' (ATTITUDE_TARGET echo), a position_target_kind, or '-'
    (not in OFFBOARD, or no fresh echo). A fresh POSITION_TARGET_LOCAL_NED wins: the attitude echo is
    the cascade's output then."""
    if mode != "OFFBOARD":
        return "-"
    if pos_target is not None and now - pos_target[0] <= ECHO_FRESH_S:
        return position_target_kind(pos_target[1])
    if att_target_wall_s > 0 and now - att_target_wall_s <= ECHO_FRESH_S:
        return "att"
    return "-"


def link_lost(ln: DroneLink, now: float | None = None) -> bool:
    """The drone was heard and has been silent (no message at all) for LINK_LOST_S."""
    now = time.monotonic() if now is None else now
    s = ln.state
    return s.heartbeat_wall_s > 0 and now - max(s.last_rx_wall_s, s.heartbeat_wall_s) > LINK_LOST_S


def mode_name(custom_mode: int) -> str:
    m = modes.decode_custom_mode(custom_mode)
    return modes.name(m) if m is not None else f"UNKNOWN(0x{custom_mode:08x})"


def simulator_size(target: FleetTarget, timeout_s: float = 1.5) -> int | None:
    """The simulator's number of drones, from the first valid sample of its truth stream (10 Hz of sim
    time, every 0.2 s while the clock is held); None when none came (no simulator, or `--no-truth`)."""
    import zenoh

    from swarm_wire.codec import truth_key
    from swarm_wire.truth import truth_size

    session = target.open_zenoh()
    if session is None:
        return None
    try:
        sub = session.declare_subscriber(truth_key(target.fleet), zenoh.handlers.RingChannel(8))
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            s = sub.try_recv()
            if s is None:
                time.sleep(0.02)
                continue
            n = truth_size(s.payload.to_bytes())
            if n is not None:
                return n
        return None
    finally:
        with contextlib.suppress(Exception):
            session.close()


def bus_stats(session: Any, fleet: str, n: int, timeout_s: float = 1.0) -> dict[int, dict]:
    """{drone_id: stats} from the companions (empty when none answered or no session)."""
    if session is None:
        return {}
    from fleet.bus.bus import collect_stats

    try:
        return collect_stats(session, fleet, n, timeout_s)
    except Exception:  # the bus is optional for status
        return {}


def companion_figures(i: int, stats: dict[int, dict]) -> tuple[bool, int | None, float | None]:
    """(connected, neighbour count, delivery ratio) of drone i from the bus stats."""
    d = stats.get(i)
    if d is None:
        return False, None, None
    delivered = d.get("links", {}).get("delivered", [])
    neighbours = sum(1 for j, c in enumerate(delivered) if j != i and c > 0)
    tot = d.get("totals", {})
    sent = tot.get("sent", 0)
    ratio = round(tot.get("delivered", 0) / sent, 4) if sent else None
    return True, neighbours, ratio


def row(ln: DroneLink, stats: dict[int, dict], now: float | None = None, counters: Any = None) -> dict[str, Any]:
    """One drone's status row (see JSON_FIELDS / docs/gcs.md); counters: a gcs.rejects.LinkCounters."""
    from gcs.rejects import rejected_fields

    now = time.monotonic() if now is None else now
    s = ln.state
    online = s.heartbeat_wall_s > 0
    comp, nbrs, ratio = companion_figures(ln.drone_id, stats)
    pos = [round(v, 3) for v in s.pos_ned_m] if s.pos_ned_m else None
    vel = [round(v, 3) for v in s.vel_ned_mps] if s.vel_ned_mps else None
    state = vehicle_state(online, link_lost(ln, now), s.system_status, s.armed, s.landed_state)
    return {
        "id": ln.drone_id,
        "online": online,
        "state": state,
        "mode": mode_name(s.custom_mode) if online else None,
        "custom_mode": s.custom_mode if online else None,
        "armed": s.armed if online else None,
        "system_status": s.system_status if online else None,
        "pos_ned_m": pos,
        "alt_m": round(-pos[2], 3) if pos else None,
        "vel_ned_mps": vel,
        "speed_mps": round(math.hypot(*vel), 3) if vel else None,
        "battery_pct": s.battery_pct,
        "heartbeat_age_s": round(now - s.heartbeat_wall_s, 2) if online else None,
        "companion": comp,
        "neighbours": nbrs,
        "delivery_ratio": ratio,
        **rejected_fields(ln.drone_id, stats, counters),
        "mission_seq": s.mission_seq if online else None,
        "mission_total": s.mission_total if online else None,
        "setpoint": setpoint_kind(mode_name(s.custom_mode) if online else None, s.pos_target, s.att_target_wall_s,
                                  now),
    }


def swarm_figures(rows: list[dict[str, Any]]) -> dict[str, float | None]:
    """Min inter-drone distance (m) and velocity spread (max pairwise |v_i - v_j|, m/s)."""
    pos = [r["pos_ned_m"] for r in rows if r["pos_ned_m"]]
    vel = [r["vel_ned_mps"] for r in rows if r["vel_ned_mps"]]

    def pair_extreme(pts: list[list[float]], fn: Any) -> float | None:
        vals = [math.dist(a, b) for k, a in enumerate(pts) for b in pts[k + 1:]]
        return round(fn(vals), 3) if vals else None

    return {"min_distance_m": pair_extreme(pos, min), "velocity_spread_mps": pair_extreme(vel, max)}


def _fmt(v: Any, spec: str = "") -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, list):
        return " ".join(format(x, "6.1f") for x in v)
    return format(v, spec)


def table(rows: list[dict[str, Any]], title: str = "") -> Any:
    """A rich Table of status rows."""
    from rich.table import Table
    from rich.text import Text

    t = Table(title=title or None)
    for col in ("id", "state", "mode", "armed", "pos NED (m)", "m/s", "batt%", "hb s", "comp", "nbrs", "dlv",
                "rej mav/bus", "wp", "sp"):
        t.add_column(col, justify="left" if col in ("state", "mode", "pos NED (m)") else "right", no_wrap=True)
    for r in rows:
        style = None if r["online"] else "red"
        t.add_row(str(r["id"]), Text(r["state"], style=STATE_STYLE.get(r["state"], "")),
                  _fmt(r["mode"]) if r["online"] else "-", _fmt(r["armed"]),
                  _fmt(r["pos_ned_m"]), _fmt(r["speed_mps"], ".2f"), _fmt(r["battery_pct"], ".0f"),
                  _fmt(r["heartbeat_age_s"], ".1f"), _fmt(r["companion"]), _fmt(r["neighbours"]),
                  _fmt(r["delivery_ratio"], ".1%"),
                  f"{_fmt(r.get('rejected_mavlink'))}/{_fmt(r.get('rejected_bus'))}", _mission_cell(r),
                  r.get("setpoint") or "-", style=style)
    return t


def _mission_cell(r: dict[str, Any]) -> str:
    """'seq/total' of MISSION_CURRENT ('-' before one arrived or without a mission)."""
    seq, total = r.get("mission_seq"), r.get("mission_total")
    if seq is None or not total:
        return "-"
    return f"{seq}/{total}"


class StatsPoller:
    """Background thread refreshing the bus stats every period_s (for `gcs watch`)."""

    def __init__(self, target: FleetTarget, n: int, period_s: float = 2.0) -> None:
        self.target, self.n, self.period_s = target, n, period_s
        self.stats: dict[int, dict] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        session = self.target.open_zenoh()
        try:
            while not self._stop.is_set():
                self.stats = bus_stats(session, self.target.fleet, self.n, timeout_s=1.0)
                self._stop.wait(self.period_s)
        finally:
            if session is not None:
                with contextlib.suppress(Exception):
                    session.close()

    def close(self) -> None:
        self._stop.set()


def gather(links: LinkSet, target: FleetTarget, n: int, settle_s: float = 1.2,
           stats_timeout_s: float = 1.0) -> list[dict[str, Any]]:
    """Rows for the drones in `links`: telemetry for settle_s after the heartbeats, bus stats in parallel."""
    result: dict[int, dict] = {}

    def get_stats() -> None:
        session = target.open_zenoh()
        try:
            time.sleep(0.3)  # let gossip connect us to the companions before querying
            result.update(bus_stats(session, target.fleet, n, stats_timeout_s))
        finally:
            if session is not None:
                with contextlib.suppress(Exception):
                    session.close()

    th = threading.Thread(target=get_stats, daemon=True)
    th.start()
    from gcs.rejects import LinkCounters

    counters = LinkCounters(links)
    counters.request()
    # wait for position, battery (SYS_STATUS is 1 Hz) and the reject counters from every online drone,
    # at most settle_s
    links.wait_until(lambda: all(ln.state.pos_ned_m and ln.state.battery_pct is not None
                                 and ln.state.landed_state is not None and counters.complete(ln.drone_id)
                                 for ln in links if ln.state.heartbeat_wall_s > 0), settle_s)
    th.join(stats_timeout_s + 2.5)
    return [row(ln, result, counters=counters) for ln in links]
