"""Command protocol: COMMAND_LONG / COMMAND_INT -> autopilot calls -> exactly one COMMAND_ACK.

`execute()` validates parameters (NaN where a number is required, out of range -> DENIED with a
reason), calls the autopilot and returns an `Outcome`; the endpoint sends the ACK, a STATUSTEXT
for every non-accepted result, and then runs `Outcome.then` (e.g. the message a REQUEST_MESSAGE
asked for). Unknown commands -> UNSUPPORTED.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from simulator.autopilot.api import CommandResult, MavResult
from simulator.autopilot.autopilot import Autopilot
from simulator.mavlink.mission_protocol import MissionService
from simulator.mavlink.telemetry import Origin

M = mavlink2


class CommandHost(Protocol):
    """What a command needs from the MAVLink endpoint that received it (MavlinkEndpoints is one;
    this module does not import it, so endpoint -> commands is the only direction)."""

    autopilot: Autopilot
    origin: Origin
    missions: MissionService

    def home_amsl_m(self, i: int) -> float: ...
    def is_stream(self, msg_id: int) -> bool: ...
    def can_build(self, msg_id: int) -> bool: ...
    def set_interval(self, i: int, msg_id: int, interval_us: int, t_s: float) -> None: ...
    def send_message(self, i: int, msg_id: int, t_s: float) -> bool: ...
    def send_message_interval(self, i: int, msg_id: int) -> None: ...


FORCE_MAGIC = 21196  # ARM_DISARM param2 that forces arming/disarming (PX4, ArduPilot)

# commands whose effect is a state change: a retransmission (confirmation > 0) with the same
# parameters within DUPLICATE_WINDOW_S gets the cached ACK and is not executed again
STATEFUL = {
    M.MAV_CMD_COMPONENT_ARM_DISARM, M.MAV_CMD_NAV_TAKEOFF, M.MAV_CMD_NAV_LAND,
    M.MAV_CMD_NAV_RETURN_TO_LAUNCH, M.MAV_CMD_DO_SET_MODE, M.MAV_CMD_SET_MESSAGE_INTERVAL,
    M.MAV_CMD_MISSION_START, M.MAV_CMD_DO_REPOSITION, M.MAV_CMD_DO_CHANGE_SPEED,
}
DUPLICATE_WINDOW_S = 5.0
GLOBAL_AMSL_FRAMES = {M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_INT}


@dataclass(frozen=True)
class CommandRequest:
    """One received command; params are param1..param7 (COMMAND_INT: x, y, z as params 5..7)."""

    command: int
    params: tuple[float, float, float, float, float, float, float]
    src_system: int
    src_component: int
    confirmation: int = 0
    frame: int | None = None  # COMMAND_INT frame; None for COMMAND_LONG


@dataclass
class Outcome:
    result: int
    reason: str = ""
    then: list[Callable[[], object]] = field(default_factory=list)  # run after the ACK; results unused


def _from(r: CommandResult) -> Outcome:
    return Outcome(int(r.result), r.reason)


_CMD_PARAMS = struct.Struct("<7f")  # the params as the frame carried them (float32), for the dedupe key


class AckCache:
    """Command retransmission dedupe for one drone: a STATEFUL command repeated by its sender
    (confirmation > 0) with the same float32 params within DUPLICATE_WINDOW_S (wall) gets the first
    result again and is not executed twice. Holds at most max_entries (sender, command) keys."""

    def __init__(self, max_entries: int = 64) -> None:
        self.max_entries = max_entries
        self._acks: dict[tuple[int, int, int], tuple[bytes, int, float]] = {}

    def duplicate(self, req: CommandRequest, now: float) -> int | None:
        """The cached result if req retransmits a command already executed, else None."""
        if req.confirmation <= 0 or req.command not in STATEFUL:
            return None
        cached = self._acks.get((req.src_system, req.src_component, req.command))
        if cached is not None and cached[0] == _CMD_PARAMS.pack(*req.params) and now - cached[2] < DUPLICATE_WINDOW_S:
            return cached[1]
        return None

    def store(self, req: CommandRequest, result: int, now: float) -> None:
        if req.command not in STATEFUL:
            return
        if len(self._acks) > self.max_entries:
            self._acks.clear()
        self._acks[(req.src_system, req.src_component, req.command)] = (_CMD_PARAMS.pack(*req.params), result, now)


def _deny(reason: str) -> Outcome:
    return Outcome(int(MavResult.DENIED), reason)


def _int_param(v: float, name: str, lo: int, hi: int) -> int | str:
    """Integer value of a param, or an error text."""
    if not math.isfinite(v):
        return f"{name} must be a number, got {v}"
    if v != round(v):
        return f"{name} must be an integer, got {v}"
    iv = int(round(v))
    if not lo <= iv <= hi:
        return f"{name} {iv} outside [{lo}, {hi}]"
    return iv


def execute(ep: CommandHost, i: int, t_s: float, req: CommandRequest) -> Outcome:
    """Run one command for drone i at sim time t_s (seconds)."""
    ap = ep.autopilot
    p = req.params
    c = req.command
    if c == M.MAV_CMD_COMPONENT_ARM_DISARM:
        if p[0] not in (0.0, 1.0):
            return _deny(f"ARM_DISARM param1 must be 0 or 1, got {p[0]}")
        force = p[1] == FORCE_MAGIC
        return _from(ap.arm(i, force=force) if p[0] == 1.0 else ap.disarm(i, force=force))
    if c == M.MAV_CMD_NAV_TAKEOFF:
        alt = p[6]
        if math.isnan(alt):
            return _from(ap.takeoff(i, None))
        if not math.isfinite(alt):
            return _deny(f"takeoff altitude must be finite, got {alt}")
        if req.frame in GLOBAL_AMSL_FRAMES:  # COMMAND_INT in an AMSL frame: make it relative to home
            alt = alt - ep.home_amsl_m(i)
        if alt <= 0.0:
            return _deny(f"takeoff altitude must be above home, got {alt:.2f} m")
        return _from(ap.takeoff(i, float(alt)))
    if c == M.MAV_CMD_NAV_LAND:
        return _from(ap.land(i))
    if c == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
        return _from(ap.rtl(i))
    if c == M.MAV_CMD_DO_SET_MODE:
        base = _int_param(p[0], "base_mode", 0, 255)
        if isinstance(base, str):
            return _deny(base)
        if not base & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return _deny("DO_SET_MODE needs MAV_MODE_FLAG_CUSTOM_MODE_ENABLED (PX4 modes only)")
        main = _int_param(p[1], "custom main mode", 0, 255)
        sub = _int_param(p[2] if not math.isnan(p[2]) else 0.0, "custom sub mode", 0, 255)
        if isinstance(main, str):
            return _deny(main)
        if isinstance(sub, str):
            return _deny(sub)
        return _from(ap.set_mode(i, main, sub))
    if c == M.MAV_CMD_REQUEST_MESSAGE:
        mid = _int_param(p[0], "message id", 0, 0xFFFFFF)
        if isinstance(mid, str):
            return _deny(mid)
        if not ep.can_build(mid):
            return Outcome(int(MavResult.UNSUPPORTED), f"cannot send message {mid}")
        msg_id = mid  # an int, also inside the lambda (mypy keeps no narrowing of mid, assigned again below)
        return Outcome(int(MavResult.ACCEPTED), then=[lambda: ep.send_message(i, msg_id, t_s)])
    if c == M.MAV_CMD_GET_HOME_POSITION:  # deprecated for REQUEST_MESSAGE(242); MAVProxy and older GCSs send it
        return Outcome(int(MavResult.ACCEPTED),
                       then=[lambda: ep.send_message(i, M.MAVLINK_MSG_ID_HOME_POSITION, t_s)])
    if c == M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
        if p[0] != 1.0:
            return _deny("REQUEST_AUTOPILOT_CAPABILITIES param1 must be 1")
        return Outcome(int(MavResult.ACCEPTED),
                       then=[lambda: ep.send_message(i, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, t_s)])
    if c == M.MAV_CMD_SET_MESSAGE_INTERVAL:
        mid = _int_param(p[0], "message id", 0, 0xFFFFFF)
        if isinstance(mid, str):
            return _deny(mid)
        if not ep.is_stream(mid):
            return _deny(f"message {mid} cannot be streamed")
        us = p[1]
        if not math.isfinite(us) or us != round(us) or (us < 0 and us != -1) or us > 2**31 - 1:
            return _deny(f"interval must be -1, 0 or a positive number of us, got {us}")
        ep.set_interval(i, mid, int(us), t_s)
        return Outcome(int(MavResult.ACCEPTED))
    if c == M.MAV_CMD_GET_MESSAGE_INTERVAL:
        mid = _int_param(p[0], "message id", 0, 0xFFFFFF)
        if isinstance(mid, str):
            return _deny(mid)
        return Outcome(int(MavResult.ACCEPTED), then=[lambda: ep.send_message_interval(i, mid)])
    if c in (M.MAV_CMD_MISSION_START, M.MAV_CMD_DO_SET_MISSION_CURRENT):  # mission_protocol.py
        result, reason = ep.missions.command(i, c, p)
        return Outcome(result, reason)
    if c == M.MAV_CMD_DO_REPOSITION:
        return _reposition(ep, i, req)
    if c == M.MAV_CMD_DO_CHANGE_SPEED:
        return _change_speed(ep, i, p)
    return Outcome(int(MavResult.UNSUPPORTED), f"command {c} not supported")


RELATIVE_ALT_FRAMES = {M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT}


def _reposition(ep: CommandHost, i: int, req: CommandRequest) -> Outcome:
    """MAV_CMD_DO_REPOSITION (QGC "go to location", MAVSDK goto_location): param1 ground speed
    (m/s, > 0 sets the cruise speed, -1 keeps it), param2 flags (bit 0 CHANGE_MODE; we always go
    to HOLD, as PX4 does with it), param4 yaw (rad, NaN keeps the heading), params 5-7 lat, lon,
    alt (NaN keeps the current one). Altitude AMSL, or above home for COMMAND_INT in a
    GLOBAL_RELATIVE_ALT frame. COMMAND_INT carries lat/lon in degE7, COMMAND_LONG in degrees."""
    p = req.params
    speed, yaw, lat, lon, alt = p[0], p[3], p[4], p[5], p[6]
    if req.frame is not None:  # COMMAND_INT: x, y are degE7 integers
        lat, lon = lat / 1e7, lon / 1e7
    for name, v, lim in (("latitude", lat, 90.0), ("longitude", lon, 180.0)):
        if math.isinf(v) or (v == v and abs(v) > lim):
            return _deny(f"reposition {name} {v} out of range")
    if (lat != lat) != (lon != lon):
        return _deny("reposition needs both latitude and longitude, or neither")
    if math.isinf(alt) or math.isinf(yaw):
        return _deny("reposition altitude and yaw must be finite or NaN")
    if alt == alt and req.frame in RELATIVE_ALT_FRAMES:
        alt = alt + ep.home_amsl_m(i)
    ned = ep.origin.to_ned(0.0 if lat != lat else lat, 0.0 if lon != lon else lon, 0.0 if alt != alt else alt)[0]
    target = (math.nan if lat != lat else float(ned[0]), math.nan if lon != lon else float(ned[1]),
              math.nan if alt != alt else float(ned[2]))
    if speed == speed and speed > 0:
        r = ep.autopilot.set_cruise_speed(i, float(speed))
        if not r.ok:
            return _from(r)
    return _from(ep.autopilot.reposition(i, target, yaw))


def _change_speed(ep: CommandHost, i: int, p: tuple[float, ...]) -> Outcome:
    """MAV_CMD_DO_CHANGE_SPEED: param1 speed type (0 airspeed, 1 ground speed: both the multicopter's
    horizontal cruise speed, as PX4), param2 m/s (-1 or 0: back to MPC_XY_VEL_MAX, -2: unchanged).
    Climb/descent types (2, 3) are refused (PX4 would set the horizontal speed from them)."""
    kind = _int_param(p[0] if p[0] == p[0] else 1.0, "speed type", 0, 3)
    if isinstance(kind, str):
        return _deny(kind)
    if kind in (2, 3):
        return Outcome(int(MavResult.UNSUPPORTED), "climb/descent speed changes not supported")
    speed = p[1]
    if speed == -2.0:
        return Outcome(int(MavResult.ACCEPTED))
    if speed != speed or speed == -1.0 or speed == 0.0:
        return _from(ep.autopilot.set_cruise_speed(i, -1.0))
    return _from(ep.autopilot.set_cruise_speed(i, float(speed)))
