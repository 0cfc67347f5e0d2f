"""`gcs mission start|stop`: a MissionCommand on Zenoh, acknowledged by every drone's companion."""

from __future__ import annotations

import contextlib
import time
import uuid
from pathlib import Path

from fleet.mission import MissionAck, MissionCommand, MissionError, ack_key, decode_ack, mission_key
from gcs.target import FleetTarget

BUILTIN_MISSIONS = ("flock", "race", "formation", "hover", "consensus")
REPUBLISH_S = 0.5


def build_command(action: str, name: str = "", start_t_s: float | None = None) -> MissionCommand:
    """The command for a built-in mission name (fleet's own controller) or a scenario TOML path;
    start_t_s schedules the start on sim time (None: at once)."""
    mid = uuid.uuid4().hex[:12]
    if action == "stop":
        return MissionCommand(mid, "stop")
    if name in BUILTIN_MISSIONS:
        return MissionCommand(mid, "start", mission=name, start_t_s=start_t_s)
    path = Path(name)
    if not path.is_file():
        raise ValueError(f"mission {name!r} is neither a built-in ({', '.join(BUILTIN_MISSIONS)}) "
                         f"nor a scenario file")
    from fleet.scenario import load_scenario

    sc = load_scenario(path)  # ScenarioError (a ValueError) names the bad key
    return MissionCommand(mid, "start", mission=sc.name or path.stem, controller=sc.controller.name,
                          params=dict(sc.controller.params), start_t_s=start_t_s)


def send_mission(cmd: MissionCommand, target: FleetTarget, n: int, timeout_s: float = 10.0) -> dict[int, MissionAck]:
    """Publish cmd (re-published every 0.5 s) until drones 0..n-1 acked or timeout_s; returns the acks."""
    import zenoh

    fleet = target.fleet
    session = target.open_zenoh_or_raise()
    acks: dict[int, MissionAck] = {}
    try:
        sub = session.declare_subscriber(ack_key(fleet, "*"), zenoh.handlers.RingChannel(max(64, 4 * n)))
        pub = session.declare_publisher(mission_key(fleet))
        deadline = time.monotonic() + timeout_s
        next_pub = 0.0
        payload = cmd.encode()
        while len(acks) < n and time.monotonic() < deadline:
            if time.monotonic() >= next_pub:
                pub.put(payload)
                next_pub = time.monotonic() + REPUBLISH_S
            s = sub.try_recv()
            if s is None:
                time.sleep(0.01)
                continue
            try:
                ack = decode_ack(s.payload.to_bytes())
            except MissionError:
                continue
            if ack.id == cmd.id and 0 <= ack.drone < n and ack.drone not in acks:
                acks[ack.drone] = ack
        with contextlib.suppress(Exception):
            sub.undeclare()
            pub.undeclare()
    finally:
        with contextlib.suppress(Exception):
            session.close()
    return acks
