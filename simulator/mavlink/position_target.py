"""SET_POSITION_TARGET_LOCAL_NED (84) / SET_POSITION_TARGET_GLOBAL_INT (86) -> world-NED trajectory
setpoints, as PX4's mavlink_receiver interprets them (docs/mavlink.md, "Offboard position/velocity
setpoints"). Pure functions: the endpoint passes the vehicle's position and heading in.

Output frame: world NED (the autopilot's), NaN = not controlled. type_mask bits are
POSITION_TARGET_TYPEMASK; a field that is not ignored but NaN stays NaN (= ignored, as in PX4).
Whether the resulting combination can be flown (every axis controlled, x/y in pairs, ranges) is
the autopilot's check (`Autopilot.set_position_target`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

M = mavlink2
X, Y, Z = 1, 2, 4
VX, VY, VZ = 8, 16, 32
AX, AY, AZ = 64, 128, 256
FORCE = 512
YAW, YAW_RATE = 1024, 2048
POS_BITS, VEL_BITS, ACC_BITS = X | Y | Z, VX | VY | VZ, AX | AY | AZ
IGNORE_ALL = POS_BITS | VEL_BITS | ACC_BITS | YAW | YAW_RATE  # 3583: nothing controlled

LOCAL_FRAMES = {M.MAV_FRAME_LOCAL_NED: "LOCAL_NED", M.MAV_FRAME_LOCAL_OFFSET_NED: "LOCAL_OFFSET_NED",
                M.MAV_FRAME_BODY_NED: "BODY_NED", M.MAV_FRAME_BODY_OFFSET_NED: "BODY_OFFSET_NED"}
GLOBAL_FRAMES = {M.MAV_FRAME_GLOBAL_INT: "GLOBAL_INT", M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT: "GLOBAL_RELATIVE_ALT_INT"}


@dataclass(frozen=True)
class Target:
    """A decoded setpoint: world NED position (m), velocity (m/s), acceleration (m/s^2), yaw (rad),
    yaw rate (rad/s); NaN = not controlled."""

    pos: tuple[float, float, float]
    vel: tuple[float, float, float]
    acc: tuple[float, float, float]
    yaw: float
    yaw_rate: float


def _masked(vals: Sequence[float], mask: int, bits: tuple[int, int, int]) -> list[float]:
    return [math.nan if mask & b else float(v) for v, b in zip(vals, bits, strict=True)]


def _rotate_yaw(v: list[float], yaw_rad: float) -> list[float]:
    """Heading-frame (x forward, y right, z down) -> NED: rotation by yaw about down."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return [c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]]


def _body_vector(vals: Sequence[float], mask: int, bits: tuple[int, int, int], yaw_rad: float) -> list[float]:
    """PX4's BODY_NED rule for velocity/acceleration: any ignore bit of the vector -> the whole
    vector is ignored; else rotated by the heading."""
    if mask & (bits[0] | bits[1] | bits[2]):
        return [math.nan] * 3
    return _rotate_yaw([float(v) for v in vals], yaw_rad)


def _yaw_fields(mask: int, yaw: float, yaw_rate: float) -> tuple[float, float]:
    return (math.nan if mask & YAW else float(yaw)), (math.nan if mask & YAW_RATE else float(yaw_rate))


def _force_check(mask: int, acc: list[float]) -> str:
    if mask & FORCE and any(a == a for a in acc):
        return "force setpoints (type_mask bit 10) not supported"
    return ""


def decode_local(frame: int, type_mask: int, xyz: Sequence[float], vxyz: Sequence[float], axyz: Sequence[float],
                 yaw: float, yaw_rate: float, pos_now_ned_m: Sequence[float], yaw_now_rad: float) -> Target | str:
    """SET_POSITION_TARGET_LOCAL_NED fields -> Target, or the reason it is refused.

    LOCAL_NED: as given. BODY_NED (PX4): velocity and acceleration rotated by the current heading,
    any ignore bit of a vector drops the whole vector, position ignored. LOCAL_OFFSET_NED /
    BODY_OFFSET_NED (MAVLink spec; PX4 refuses them): position relative to the current position
    (BODY_OFFSET: rotated by the heading), velocity and acceleration as in LOCAL_NED / BODY_NED.
    """
    m = int(type_mask)
    if frame in (M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_LOCAL_OFFSET_NED):
        pos = _masked(xyz, m, (X, Y, Z))
        vel = _masked(vxyz, m, (VX, VY, VZ))
        acc = _masked(axyz, m, (AX, AY, AZ))
        if frame == M.MAV_FRAME_LOCAL_OFFSET_NED:
            pos = [p + float(c) for p, c in zip(pos, pos_now_ned_m, strict=True)]
    elif frame in (M.MAV_FRAME_BODY_NED, M.MAV_FRAME_BODY_OFFSET_NED):
        vel = _body_vector(vxyz, m, (VX, VY, VZ), yaw_now_rad)
        acc = _body_vector(axyz, m, (AX, AY, AZ), yaw_now_rad)
        if frame == M.MAV_FRAME_BODY_OFFSET_NED:
            off = _rotate_yaw(_masked(xyz, m, (X, Y, Z)), yaw_now_rad)  # a NaN offset stays NaN
            pos = [p + float(c) for p, c in zip(off, pos_now_ned_m, strict=True)]
        else:
            pos = [math.nan] * 3
    else:
        return f"SET_POSITION_TARGET_LOCAL_NED: coordinate frame {frame} unsupported"
    why = _force_check(m, acc)
    if why:
        return why
    return Target(tuple(pos), tuple(vel), tuple(acc), *_yaw_fields(m, yaw, yaw_rate))  # type: ignore[arg-type]


def decode_global(frame: int, type_mask: int, lat_int: int, lon_int: int, alt_m: float, vxyz: Sequence[float],
                  axyz: Sequence[float], yaw: float, yaw_rate: float, origin: object,
                  home_amsl_m: float) -> Target | str:
    """SET_POSITION_TARGET_GLOBAL_INT fields -> Target (world NED via `origin.to_ned`), or a reason.

    As PX4: the position is used only when none of its three ignore bits is set (then the frame
    must be GLOBAL_INT, altitude AMSL, or GLOBAL_RELATIVE_ALT_INT, altitude above home);
    velocity and acceleration are NED per component.
    """
    m = int(type_mask)
    if m & POS_BITS:
        pos = [math.nan] * 3
    else:
        if frame == M.MAV_FRAME_GLOBAL_INT:
            amsl = float(alt_m)
        elif frame == M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT:
            amsl = float(home_amsl_m) + float(alt_m)
        else:
            return f"SET_POSITION_TARGET_GLOBAL_INT: coordinate frame {frame} unsupported"
        if not (-90e7 <= lat_int <= 90e7 and -180e7 <= lon_int <= 180e7):
            return f"SET_POSITION_TARGET_GLOBAL_INT: lat/lon {lat_int}, {lon_int} out of range"
        pos = [float(v) for v in origin.to_ned(lat_int / 1e7, lon_int / 1e7, amsl)[0]]  # type: ignore[attr-defined]
    vel = _masked(vxyz, m, (VX, VY, VZ))
    acc = _masked(axyz, m, (AX, AY, AZ))
    why = _force_check(m, acc)
    if why:
        return why
    return Target(tuple(pos), tuple(vel), tuple(acc), *_yaw_fields(m, yaw, yaw_rate))  # type: ignore[arg-type]


def echo_type_mask(pos: np.ndarray, vel: np.ndarray, acc: np.ndarray, yaw: np.ndarray,
                   yaw_rate: np.ndarray) -> np.ndarray:
    """(k,) POSITION_TARGET type_mask of echoed setpoints: an ignore bit for every NaN field."""
    bits = np.array([X, Y, Z, VX, VY, VZ, AX, AY, AZ, YAW, YAW_RATE], dtype=np.int64)
    nan = np.isnan(np.concatenate([pos, vel, acc, yaw[:, None], yaw_rate[:, None]], axis=1))
    return (nan * bits).sum(axis=1)


class RejectNotices:
    """At most one STATUSTEXT per drone per `period_s` of sim time about refused setpoints (a bad
    stream at 50 Hz must not flood the link); the count of refusals since the last one goes along."""

    def __init__(self, n: int, period_s: float = 1.0) -> None:
        self.period_s = period_s
        self.next_t = np.full(n, -math.inf)
        self.pending = np.zeros(n, dtype=np.int64)

    def text(self, i: int, t_s: float, reason: str) -> str | None:
        """Count one refusal of drone i; the STATUSTEXT to send now, or None."""
        self.pending[i] += 1
        if t_s < self.next_t[i]:
            return None
        self.next_t[i] = t_s + self.period_s
        k, self.pending[i] = int(self.pending[i]), 0
        more = f" (x{k})" if k > 1 else ""
        return f"setpoint rejected: {reason}"[:50 - len(more)] + more
