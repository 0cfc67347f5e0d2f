"""Mission commands from the GCS to the fleet over Zenoh, acknowledged per drone.

Keys: the GCS puts a command on `swarm/<fleet>/mission`; every companion answers on
`swarm/<fleet>/drone/<id>/mission_ack`. Payloads are UTF-8 JSON objects with a version field
(small, rare, human-debuggable; the 20 Hz state stream is binary). A command the fleet did not
acknowledge within the GCS's timeout is an error there, not silence.

command: {"v": 1, "id": str, "action": "start"|"stop", "mission": str,
          "controller": str|null, "params": {...}|null, "start_t_s": float|null}
start_t_s schedules the start on sim time (the companions start at their first control tick at or
after it; null: at once). With the simulator's clock held (`sitl run --hold`) this makes a
mission start at the same sim time run after run (docs/gcs.md).
ack:     {"v": 1, "id": str, "drone": int, "ok": bool, "reason": str}

A restarted companion host learns the mission that is already running from its peers: every host
answers queries on `swarm/<fleet>/host/<h>/mission` with its mission state,
{"v": 1, "host": int, "active": bool, "command": <the start command>|null} (active: a hosted
drone flies the mission or has it scheduled), and a host that starts up asks
`swarm/<fleet>/host/*/mission` once before READY (fleet/host.py, `fleet restart`).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from typing import Any

VERSION = 1
ACTIONS = ("start", "stop")


def mission_key(fleet: str) -> str:
    return f"swarm/{fleet}/mission"


def ack_key(fleet: str, drone_id: int | str = "*") -> str:
    return f"swarm/{fleet}/drone/{drone_id}/mission_ack"


def host_mission_key(fleet: str, host_id: int | str = "*") -> str:
    """Where host h answers queries for its mission state (see the module docstring)."""
    return f"swarm/{fleet}/host/{host_id}/mission"


@dataclass
class MissionCommand:
    id: str
    action: str
    mission: str = ""
    controller: str | None = None
    params: dict[str, Any] | None = None
    start_t_s: float | None = None
    v: int = VERSION

    def encode(self) -> bytes:
        return json.dumps(asdict(self), separators=(",", ":")).encode()


@dataclass
class MissionAck:
    id: str
    drone: int
    ok: bool
    reason: str = ""
    v: int = VERSION
    extra: dict[str, Any] = field(default_factory=dict)

    def encode(self) -> bytes:
        return json.dumps(asdict(self), separators=(",", ":")).encode()


class MissionError(ValueError):
    """A payload that is not a valid command or ack; `reason` is a short fixed category (for counting
    and rate-limited logging: fleet/badinput.py), the message says what exactly was wrong."""

    def __init__(self, message: str, reason: str = "invalid") -> None:
        super().__init__(message)
        self.reason = reason


def _load(payload: bytes) -> dict[str, Any]:
    try:
        d = json.loads(payload.decode("utf-8"))
    except (ValueError, RecursionError) as exc:  # bad UTF-8, bad JSON, a 5000-digit int, deep nesting
        raise MissionError(f"not JSON: {exc}", "not_json") from None
    if not isinstance(d, dict):
        raise MissionError("not a JSON object", "not_object")
    if d.get("v") != VERSION:
        raise MissionError(f"unsupported version {d.get('v')!r}", "bad_version")
    return d


def decode_command(payload: bytes) -> MissionCommand:
    d = _load(payload)
    if d.get("action") not in ACTIONS or not isinstance(d.get("id"), str):
        raise MissionError(f"bad mission command: action={d.get('action')!r} id={d.get('id')!r}", "bad_fields")
    params = d.get("params")
    if params is not None and not isinstance(params, dict):
        raise MissionError("params must be an object", "bad_fields")
    ctrl = d.get("controller")
    if ctrl is not None and not isinstance(ctrl, str):
        raise MissionError("controller must be a string", "bad_fields")
    start = d.get("start_t_s")
    if start is not None and (isinstance(start, bool) or not isinstance(start, int | float)
                              or not math.isfinite(start) or start < 0):
        raise MissionError(f"start_t_s must be a finite sim time >= 0 or null, got {start!r}", "bad_fields")
    return MissionCommand(d["id"], d["action"], str(d.get("mission", "")), ctrl, params,
                          None if start is None else float(start))


def decode_ack(payload: bytes) -> MissionAck:
    d = _load(payload)
    try:
        return MissionAck(str(d["id"]), int(d["drone"]), bool(d["ok"]), str(d.get("reason", "")),
                          extra=dict(d.get("extra") or {}))
    except (KeyError, TypeError, ValueError) as exc:
        raise MissionError(f"bad ack: {exc}", "bad_fields") from None


def encode_mission_state(host_id: int, active: bool, command: MissionCommand | None) -> bytes:
    """A host's answer on host_mission_key: whether its drones fly a mission, and the start command."""
    return json.dumps({"v": VERSION, "host": int(host_id), "active": bool(active),
                       "command": None if command is None else asdict(command)}, separators=(",", ":")).encode()


def decode_mission_state(payload: bytes) -> tuple[int, bool, MissionCommand | None]:
    """(host, active, start command or None); MissionError for anything else (a hostile answer is
    counted like a bad command, never applied). An active state must carry a start command."""
    d = _load(payload)
    host, active, cmd = d.get("host"), d.get("active"), d.get("command")
    if isinstance(host, bool) or not isinstance(host, int) or not isinstance(active, bool):
        raise MissionError(f"bad mission state: host={host!r} active={active!r}", "bad_fields")
    if cmd is None:
        if active:
            raise MissionError("an active mission state without its command", "bad_fields")
        return host, False, None
    if not isinstance(cmd, dict):
        raise MissionError("mission state command must be an object", "bad_fields")
    try:
        command = decode_command(json.dumps(cmd).encode())
    except (TypeError, ValueError) as exc:
        if isinstance(exc, MissionError):
            raise
        raise MissionError(f"bad mission state command: {exc}", "bad_fields") from None
    if command.action != "start":
        raise MissionError("mission state command is not a start", "bad_fields")
    return host, active, command
