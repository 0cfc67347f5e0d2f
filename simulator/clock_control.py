"""The simulator's clock-control contract: Zenoh key names and payload codecs (owned here, imported by the GCS).

`sitl run --hold` starts with the clock held at t = 0: no physics steps, but the MAVLink endpoints
keep serving (commands take effect at once, at the held time) and the held tick's telemetry is
repeated every HELD_REPEAT_S of wall time, so companions can attach. A client releases or holds the
clock over Zenoh:

  swarm/<fleet>/sim/clock          command, UTF-8 JSON {"v": 1, "action": "release" | "hold",
                                   "hold_at_t_s": float | null}
      release: the clock runs; with hold_at_t_s it holds again when sim time reaches exactly that
               value (rounded to the TICK_S grid; a value at or before the current time keeps it
               held where it is).
      hold:    the clock holds at the next control tick (now, if sim time is on the tick grid);
               hold_at_t_s is ignored.
  swarm/<fleet>/sim/clock_status   status, UTF-8 JSON {"v": 1, "t_s": float, "held": bool,
                                   "hold_at_t_s": float | null}, published on every change and
                                   every STATUS_PERIOD_S of wall time, and answered as a Zenoh
                                   queryable on the same key.

Malformed payloads are dropped and counted by the simulator (never a crash). This module imports
no Zenoh at module level except inside `ZenohClockLink`, so codec users need nothing else.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

VERSION = 1
TICK_S = 0.02  # the control tick grid (simulator.runner.LOCKSTEP_TICK_S)
STATUS_PERIOD_S = 0.5  # wall seconds between periodic status publications
HELD_REPEAT_S = 0.2  # wall seconds between repeats of the held tick's telemetry
MAX_PAYLOAD_BYTES = 1024
ACTIONS = ("release", "hold")


class ClockPayloadError(ValueError):
    """A clock command or status payload that does not follow the contract."""


def clock_key(fleet: str) -> str:
    """Command key: swarm/<fleet>/sim/clock."""
    return f"swarm/{fleet}/sim/clock"


def status_key(fleet: str) -> str:
    """Status key (publication and queryable): swarm/<fleet>/sim/clock_status."""
    return f"swarm/{fleet}/sim/clock_status"


def on_grid(t_s: float) -> float:
    """t_s rounded to the nearest multiple of TICK_S (6 decimals, as sim times print)."""
    return round(round(float(t_s) / TICK_S) * TICK_S, 6)


def next_tick_at_or_after(t_s: float) -> float:
    """The first tick-grid time >= t_s (t_s itself when it is on the grid)."""
    k = math.ceil(float(t_s) / TICK_S - 1e-6)
    return round(k * TICK_S, 6)


@dataclass(frozen=True)
class ClockCommand:
    action: str  # "release" or "hold"
    hold_at_t_s: float | None = None  # on the grid; None: no scheduled hold


@dataclass(frozen=True)
class ClockStatus:
    t_s: float
    held: bool
    hold_at_t_s: float | None = None


def _time_or_none(v: Any, what: str) -> float | None:
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ClockPayloadError(f"{what} must be a number or null, got {type(v).__name__}")
    f = float(v)
    if not math.isfinite(f) or f < 0.0:
        raise ClockPayloadError(f"{what} must be finite and >= 0, got {v!r}")
    return f


def _load(payload: bytes | bytearray | memoryview | str) -> dict[str, Any]:
    raw = payload.encode() if isinstance(payload, str) else bytes(payload)
    if len(raw) > MAX_PAYLOAD_BYTES:
        raise ClockPayloadError(f"payload of {len(raw)} bytes (max {MAX_PAYLOAD_BYTES})")
    try:
        obj = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ClockPayloadError(f"not UTF-8 JSON: {exc}") from None
    if not isinstance(obj, dict):
        raise ClockPayloadError("payload must be a JSON object")
    if obj.get("v") != VERSION or isinstance(obj.get("v"), bool):
        raise ClockPayloadError(f"unsupported version {obj.get('v')!r} (want {VERSION})")
    return obj


def encode_command(action: str, hold_at_t_s: float | None = None) -> bytes:
    """Command payload; hold_at_t_s is put on the tick grid. Raises ClockPayloadError when invalid."""
    if action not in ACTIONS:
        raise ClockPayloadError(f"action must be one of {ACTIONS}, got {action!r}")
    t = _time_or_none(hold_at_t_s, "hold_at_t_s")
    return json.dumps({"v": VERSION, "action": action,
                       "hold_at_t_s": None if t is None else on_grid(t)}).encode()


def parse_command(payload: bytes | bytearray | memoryview | str) -> ClockCommand:
    """Decode a command; raises ClockPayloadError with the reason when it is malformed."""
    obj = _load(payload)
    action = obj.get("action")
    if action not in ACTIONS:
        raise ClockPayloadError(f"action must be one of {ACTIONS}, got {action!r}")
    t = _time_or_none(obj.get("hold_at_t_s"), "hold_at_t_s")
    if action == "hold":
        t = None
    return ClockCommand(action, None if t is None else on_grid(t))


def decode_command(payload: bytes | bytearray | memoryview | str) -> ClockCommand | None:
    """Decode a command; None when it is malformed."""
    try:
        return parse_command(payload)
    except ClockPayloadError:
        return None


def encode_status(status: ClockStatus) -> bytes:
    return json.dumps({"v": VERSION, "t_s": round(float(status.t_s), 6), "held": bool(status.held),
                       "hold_at_t_s": None if status.hold_at_t_s is None else round(float(status.hold_at_t_s), 6)
                       }).encode()


def parse_status(payload: bytes | bytearray | memoryview | str) -> ClockStatus:
    """Decode a status; raises ClockPayloadError when it is malformed."""
    obj = _load(payload)
    t = _time_or_none(obj.get("t_s"), "t_s")
    if t is None:
        raise ClockPayloadError("t_s missing")
    held = obj.get("held")
    if not isinstance(held, bool):
        raise ClockPayloadError(f"held must be a boolean, got {held!r}")
    return ClockStatus(t, held, _time_or_none(obj.get("hold_at_t_s"), "hold_at_t_s"))


def decode_status(payload: bytes | bytearray | memoryview | str) -> ClockStatus | None:
    """Decode a status; None when it is malformed."""
    try:
        return parse_status(payload)
    except ClockPayloadError:
        return None


class ZenohClockLink:
    """The simulator's side on its one Zenoh session: command subscriber, status publisher and
    queryable. Samples and queries are queued (ring channels) and handled from the runner's loop,
    never on Zenoh's threads. `poll()` returns the raw command payloads received since the last call."""

    def __init__(self, session: Any, fleet: str) -> None:
        import zenoh

        self._zenoh = zenoh
        self.fleet = fleet
        self._sub = session.declare_subscriber(clock_key(fleet), zenoh.handlers.RingChannel(64))
        self._pub = session.declare_publisher(status_key(fleet))
        self._queryable = session.declare_queryable(status_key(fleet), zenoh.handlers.RingChannel(16))

    def poll(self) -> list[bytes]:
        out: list[bytes] = []
        while True:
            s = self._sub.try_recv()
            if s is None:
                return out
            try:
                out.append(s.payload.to_bytes())
            except Exception:  # a payload we cannot even read is garbage too
                out.append(b"")

    def publish(self, status: ClockStatus) -> None:
        self._pub.put(encode_status(status))

    def answer_queries(self, status: ClockStatus) -> None:
        q = self._queryable.try_recv()
        while q is not None:
            try:
                q.reply(status_key(self.fleet), encode_status(status))
            except self._zenoh.ZError:
                pass
            finally:
                q.drop()
            q = self._queryable.try_recv()

    def close(self) -> None:
        for ent in (self._sub, self._pub, self._queryable):
            try:
                ent.undeclare()
            except Exception:  # closing must not fail
                pass
