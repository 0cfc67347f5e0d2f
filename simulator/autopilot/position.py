"""The autopilot's own position controller (TAKEOFF/HOLD/LAND/RTL, offboard trajectory
setpoints), vectorised over N drones.

Cascade as PX4's mc_pos_control: P on position -> velocity setpoint (limited), PI on velocity ->
acceleration setpoint, then the thrust vector m (a_sp - g e_down) gives collective thrust and the
desired body z axis, with yaw from the setpoint. World NED, body FRD, quaternions wxyz.

Trajectory rows (`traj`, offboard SET_POSITION_TARGET_*) follow PX4's PositionControl setpoint
semantics: NaN in a component = not controlled; the velocity feed-forward is added to the position
loop's output where both are finite (else whichever is finite is taken), the horizontal limit
favours the position loop's part over the feed-forward (PX4 ControlMath::constrainXY), the velocity
integrator is frozen on axes without a velocity setpoint, and the acceleration feed-forward is
added to the velocity loop's output the same way. Rows that are not trajectory rows run the
original operations unchanged (bit for bit).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from simulator.autopilot.attitude.base import per_axis
from simulator.autopilot.params import ParamDef
from simulator.physics import quaternion as quat
from simulator.physics._numba import jit, np_max, np_min

PARAM_DEFS = [
    ParamDef("MPC_XY_P", 0.95, 0.0, 10.0, doc="horizontal position P gain (1/s)"),
    ParamDef("MPC_Z_P", 1.0, 0.0, 10.0, doc="vertical position P gain (1/s)"),
    ParamDef("MPC_XY_VEL_P", 1.8, 0.0, 20.0, doc="horizontal velocity P gain (1/s)"),
    ParamDef("MPC_XY_VEL_I", 0.4, 0.0, 20.0, doc="horizontal velocity I gain (1/s^2)"),
    ParamDef("MPC_Z_VEL_P", 4.0, 0.0, 20.0, doc="vertical velocity P gain (1/s)"),
    ParamDef("MPC_Z_VEL_I", 2.0, 0.0, 20.0, doc="vertical velocity I gain (1/s^2)"),
    ParamDef("MPC_XY_VEL_MAX", 8.0, 0.1, 30.0, doc="horizontal speed limit (m/s)"),
    ParamDef("MPC_Z_VEL_MAX_UP", 3.0, 0.1, 10.0, doc="climb rate limit (m/s)"),
    ParamDef("MPC_Z_VEL_MAX_DN", 1.5, 0.1, 10.0, doc="descent rate limit (m/s)"),
    ParamDef("MPC_TILTMAX_DEG", 35.0, 5.0, 80.0, doc="tilt limit in position modes (deg)"),
    ParamDef("MPC_LAND_SPEED", 0.7, 0.1, 3.0, doc="landing descent rate (m/s)"),
    ParamDef("MPC_TKO_SPEED", 1.5, 0.1, 5.0, doc="takeoff climb rate (m/s)"),
]


class PositionController:
    """Position/velocity cascade. Holds velocity integrators; `reset(mask)` clears them."""

    def __init__(self, n: int, mass_kg: float, g_mps2: float, max_thrust_N: float,
                 params: Mapping[str, float | np.ndarray]) -> None:
        self.n = n
        self.mass_kg = mass_kg
        self.g = g_mps2
        self.max_thrust_N = max_thrust_N
        self.params = params
        self.vel_int = np.zeros((n, 3))
        self._gains: tuple | None = None
        self._gains_version: int | None = None
        self._kernel_gains: np.ndarray | None = None
        self._kernel_version: int | None = None
        self._no_traj: tuple[np.ndarray, np.ndarray] | None = None
        self.compiled = True  # False: the numpy reference (tests compare the two)

    def reset(self, mask: np.ndarray) -> None:
        self.vel_int[mask] = 0.0

    def update(
        self,
        dt_s: float,
        pos_ned_m: np.ndarray,
        vel_ned_mps: np.ndarray,
        pos_sp_ned_m: np.ndarray,
        vz_override_mps: np.ndarray,
        climb_limit_mps: np.ndarray,
        yaw_sp_rad: np.ndarray,
        xy_speed_limit_mps: np.ndarray | None = None,
        traj: np.ndarray | None = None,
        vel_ff_ned_mps: np.ndarray | None = None,
        acc_ff_ned_mps2: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Return (q_sp_wxyz (n,4), thrust_N (n,)).

        vz_override_mps: NaN where the vertical velocity comes from the position loop, else the
        commanded down velocity (landing). climb_limit_mps: per-drone climb limit (takeoff speed).
        xy_speed_limit_mps: per-drone horizontal speed limit below MPC_XY_VEL_MAX (NaN or None: none;
        DO_CHANGE_SPEED and mission speed items set it).
        traj (n,) bool: rows flying an offboard trajectory setpoint; on those rows pos_sp_ned_m,
        vel_ff_ned_mps and acc_ff_ned_mps2 (n,3) may hold NaN (= not controlled; see the module
        docstring). None: no trajectory rows (the original cascade for every row).
        """
        p = self.params
        version = getattr(p, "version", None)
        if self._gains is None or version != self._gains_version:
            self._gains = (per_axis(p["MPC_XY_P"], p["MPC_XY_P"], p["MPC_Z_P"]),
                           per_axis(p["MPC_XY_VEL_P"], p["MPC_XY_VEL_P"], p["MPC_Z_VEL_P"]),
                           per_axis(p["MPC_XY_VEL_I"], p["MPC_XY_VEL_I"], p["MPC_Z_VEL_I"]),
                           np.radians(p["MPC_TILTMAX_DEG"]))
            self._gains_version = version
        kp, kv, ki, tilt_max = self._gains
        n = self.n
        if traj is None or not np.any(traj):
            traj = vel_ff_ned_mps = acc_ff_ned_mps2 = None
        if not self.compiled:
            return self._update_reference(dt_s, pos_ned_m, vel_ned_mps, pos_sp_ned_m, vz_override_mps,
                                          climb_limit_mps, yaw_sp_rad, kp, kv, ki, tilt_max, xy_speed_limit_mps,
                                          traj, vel_ff_ned_mps, acc_ff_ned_mps2)
        if traj is None:
            if self._no_traj is None:
                self._no_traj = (np.zeros(n, dtype=np.bool_), np.full((n, 3), np.nan))
            traj, vel_ff_ned_mps = self._no_traj
            acc_ff_ned_mps2 = vel_ff_ned_mps
        if self._kernel_gains is None or self._kernel_version != self._gains_version:
            self._kernel_gains = np.ascontiguousarray(np.concatenate(
                [np.broadcast_to(g, (n, 3)) for g in (kp, kv, ki)], axis=1))
            self._kernel_version = self._gains_version
        per = p.per_drone if hasattr(p, "per_drone") else (lambda k: np.broadcast_to(np.asarray(p[k], float), (n,)))
        up_max = np.minimum(np.asarray(p["MPC_Z_VEL_MAX_UP"]), climb_limit_mps)
        vxy_max = per("MPC_XY_VEL_MAX")
        if xy_speed_limit_mps is not None:
            vxy_max = np.fmin(vxy_max, xy_speed_limit_mps)  # fmin: NaN = no extra limit
        tan_tilt = np.tan(tilt_max)  # numpy's tan, as the reference computes it
        q = np.empty((n, 4))
        thrust = np.empty(n)
        _pos_kernel(float(dt_s), np.ascontiguousarray(pos_ned_m, dtype=np.float64),
                    np.ascontiguousarray(vel_ned_mps, dtype=np.float64),
                    np.ascontiguousarray(pos_sp_ned_m, dtype=np.float64),
                    np.ascontiguousarray(np.broadcast_to(vz_override_mps, (n,)), dtype=np.float64),
                    np.ascontiguousarray(np.broadcast_to(up_max, (n,)), dtype=np.float64),
                    np.ascontiguousarray(per("MPC_Z_VEL_MAX_DN"), dtype=np.float64),
                    np.ascontiguousarray(vxy_max, dtype=np.float64),
                    np.ascontiguousarray(np.broadcast_to(tan_tilt, (n,)), dtype=np.float64),
                    np.ascontiguousarray(np.cos(yaw_sp_rad), dtype=np.float64),
                    np.ascontiguousarray(np.sin(yaw_sp_rad), dtype=np.float64),
                    self._kernel_gains, float(self.mass_kg), float(self.g), float(self.max_thrust_N),
                    self.vel_int, q, thrust, np.ascontiguousarray(traj, dtype=np.bool_),
                    np.ascontiguousarray(vel_ff_ned_mps, dtype=np.float64),
                    np.ascontiguousarray(acc_ff_ned_mps2, dtype=np.float64))
        return q, thrust

    def _update_reference(self, dt_s, pos_ned_m, vel_ned_mps, pos_sp_ned_m, vz_override_mps,
                          climb_limit_mps, yaw_sp_rad, kp, kv, ki, tilt_max,
                          xy_speed_limit_mps=None, traj=None, vel_ff=None,
                          acc_ff=None) -> tuple[np.ndarray, np.ndarray]:
        """The numpy cascade; the compiled `_pos_kernel` is tested bit-identical to it."""
        p = self.params
        vel_int_prev = self.vel_int
        vel_sp = kp * (pos_sp_ned_m - pos_ned_m)
        # horizontal speed limit (keep direction)
        vxy_max = p["MPC_XY_VEL_MAX"]
        if xy_speed_limit_mps is not None:
            vxy_max = np.fmin(vxy_max, xy_speed_limit_mps)
        hs = np.linalg.norm(vel_sp[:, :2], axis=1)
        scale = np.minimum(1.0, vxy_max / np.maximum(hs, 1e-9))
        vel_sp[:, :2] *= scale[:, None]
        up_max = np.minimum(np.asarray(p["MPC_Z_VEL_MAX_UP"]), climb_limit_mps)
        vel_sp[:, 2] = np.clip(vel_sp[:, 2], -up_max, p["MPC_Z_VEL_MAX_DN"])
        vel_sp[:, 2] = np.where(np.isnan(vz_override_mps), vel_sp[:, 2], vz_override_mps)

        vel_err = vel_sp - vel_ned_mps
        self.vel_int = np.clip(self.vel_int + ki * vel_err * dt_s, -3.0, 3.0)
        acc_sp = kv * vel_err + self.vel_int
        if traj is not None:
            n = self.n
            up_b = np.broadcast_to(up_max, (n,))
            dn_b = np.broadcast_to(np.asarray(p["MPC_Z_VEL_MAX_DN"], float), (n,))
            vxy_b = np.broadcast_to(vxy_max, (n,))
            rows = np.flatnonzero(traj)
            a_t, int_t = _traj_accel_reference(
                dt_s, pos_ned_m[rows], vel_ned_mps[rows], pos_sp_ned_m[rows], vel_ff[rows], acc_ff[rows],
                up_b[rows], dn_b[rows], vxy_b[rows], np.broadcast_to(kp, (n, 3))[rows],
                np.broadcast_to(kv, (n, 3))[rows], np.broadcast_to(ki, (n, 3))[rows], vel_int_prev[rows])
            acc_sp[rows] = a_t
            self.vel_int[rows] = int_t
        return thrust_attitude_from_accel(acc_sp, yaw_sp_rad, self.mass_kg, self.g, self.max_thrust_N, tilt_max)


def _traj_accel_reference(dt, pos, vel, pos_sp, vel_ff, acc_ff, up_max, dn_max, vxy_max, kp, kv, ki,
                          vel_int):
    """Trajectory rows, numpy: (acceleration setpoint (k,3), new velocity integrator (k,3)).
    `_traj_accel` (compiled) does the same operations per row."""
    with np.errstate(invalid="ignore", divide="ignore"):
        vp = kp * (pos_sp - pos)  # NaN where the position is not controlled
        vs = np.where(np.isnan(vel_ff), vp, np.where(np.isnan(vp), vel_ff, vel_ff + vp))
        p0 = np.where(np.isnan(vp[:, :2]), 0.0, vp[:, :2])
        v1 = vs[:, :2] - p0
        cx, cy = _constrain_xy_reference(p0[:, 0], p0[:, 1], v1[:, 0], v1[:, 1], vxy_max)
        xy_ok = ~np.isnan(vs[:, 0]) & ~np.isnan(vs[:, 1])
        vs[:, 0] = np.where(xy_ok, cx, vs[:, 0])
        vs[:, 1] = np.where(xy_ok, cy, vs[:, 1])
        vs[:, 2] = np.where(np.isnan(vs[:, 2]), vs[:, 2], np.minimum(np.maximum(vs[:, 2], -up_max), dn_max))
        e = vs - vel
        has_e = ~np.isnan(e)
        new_int = np.where(has_e, np.minimum(np.maximum(vel_int + ki * e * dt, -3.0), 3.0), vel_int)
        a = kv * e + new_int
        a = np.where(np.isnan(acc_ff), a, np.where(np.isnan(a), acc_ff, acc_ff + a))
        a = np.where(np.isnan(a), 0.0, a)
    return a, new_int


def _constrain_xy_reference(v0x, v0y, v1x, v1y, mx):
    """numpy ControlMath::constrainXY: v0 + v1 limited to norm mx, v0 (the position loop's part)
    kept first; `_constrain_xy` is the per-row compiled twin."""
    sx = v0x + v1x
    sy = v0y + v1y
    ns = np.sqrt(sx * sx + sy * sy)
    n0 = np.sqrt(v0x * v0x + v0y * v0y)
    dx = v1x - v0x
    dy = v1y - v0y
    nd = np.sqrt(dx * dx + dy * dy)
    n1 = np.sqrt(v1x * v1x + v1y * v1y)
    ux = v1x / n1
    uy = v1y / n1
    m = ux * v0x + uy * v0y
    c = (v0x * v0x + v0y * v0y) - mx * mx
    s = -m + np.sqrt(m * m - c)
    outx = v0x + ux * s
    outy = v0y + uy * s
    use_v1 = n0 < 0.001
    outx = np.where(use_v1, ux * mx, outx)
    outy = np.where(use_v1, uy * mx, outy)
    use_v0 = (n0 >= mx) | (nd < 0.001)
    outx = np.where(use_v0, v0x / n0 * mx, outx)
    outy = np.where(use_v0, v0y / n0 * mx, outy)
    inside = ns <= mx
    return np.where(inside, sx, outx), np.where(inside, sy, outy)


@jit
def _constrain_xy(v0x, v0y, v1x, v1y, mx):
    """ControlMath::constrainXY for one row (the operations of `_constrain_xy_reference`)."""
    sx = v0x + v1x
    sy = v0y + v1y
    if np.sqrt(sx * sx + sy * sy) <= mx:
        return sx, sy
    n0 = np.sqrt(v0x * v0x + v0y * v0y)
    dx = v1x - v0x
    dy = v1y - v0y
    if n0 >= mx or np.sqrt(dx * dx + dy * dy) < 0.001:
        return v0x / n0 * mx, v0y / n0 * mx
    n1 = np.sqrt(v1x * v1x + v1y * v1y)
    ux = v1x / n1
    uy = v1y / n1
    if n0 < 0.001:
        return ux * mx, uy * mx
    m = ux * v0x + uy * v0y
    c = (v0x * v0x + v0y * v0y) - mx * mx
    s = -m + np.sqrt(m * m - c)
    return v0x + ux * s, v0y + uy * s


@jit
def _add_if_not_nan(sp, add):
    """PX4's addIfNotNan: sp + add where both are numbers, else whichever is a number (NaN if neither)."""
    if sp != sp:
        return add
    if add != add:
        return sp
    return sp + add


@jit
def _traj_accel(i, dt, pos, vel, pos_sp, vel_ff, acc_ff, up_max, dn_max, vxy_max, gains, vel_int):
    """One trajectory row of the cascade: the acceleration setpoint (a0, a1, a2); updates vel_int[i]."""
    vp0 = gains[i, 0] * (pos_sp[i, 0] - pos[i, 0])
    vp1 = gains[i, 1] * (pos_sp[i, 1] - pos[i, 1])
    vp2 = gains[i, 2] * (pos_sp[i, 2] - pos[i, 2])
    vs0 = _add_if_not_nan(vel_ff[i, 0], vp0)
    vs1 = _add_if_not_nan(vel_ff[i, 1], vp1)
    vs2 = _add_if_not_nan(vel_ff[i, 2], vp2)
    p0 = 0.0 if vp0 != vp0 else vp0
    p1 = 0.0 if vp1 != vp1 else vp1
    if vs0 == vs0 and vs1 == vs1:
        vs0, vs1 = _constrain_xy(p0, p1, vs0 - p0, vs1 - p1, vxy_max[i])
    if vs2 == vs2:
        vs2 = np_min(np_max(vs2, -up_max[i]), dn_max[i])
    a0 = _vel_axis(i, 0, vs0, dt, vel, acc_ff, gains, vel_int)
    a1 = _vel_axis(i, 1, vs1, dt, vel, acc_ff, gains, vel_int)
    a2 = _vel_axis(i, 2, vs2, dt, vel, acc_ff, gains, vel_int)
    return a0, a1, a2


@jit
def _vel_axis(i, k, vs, dt, vel, acc_ff, gains, vel_int):
    """PI velocity loop on one axis of a trajectory row (integrator frozen without a velocity
    setpoint), plus the acceleration feed-forward; NaN (nothing controlled) -> 0."""
    e = vs - vel[i, k]
    if e == e:
        vel_int[i, k] = np_min(np_max(vel_int[i, k] + gains[i, 6 + k] * e * dt, -3.0), 3.0)
    ak = _add_if_not_nan(acc_ff[i, k], gains[i, 3 + k] * e + vel_int[i, k])
    return 0.0 if ak != ak else ak


@jit
def _pos_kernel(dt, pos, vel, pos_sp, vz_ovr, up_max, dn_max, vxy_max, tan_tilt, cy, sy, gains,
                mass, g, max_thrust, vel_int, q_out, thrust_out, traj, vel_ff, acc_ff):
    """Per drone, PositionController._update_reference + thrust_attitude_from_accel with the same
    floating-point operations in the same order (cos/sin/tan come from numpy)."""
    for i in range(pos.shape[0]):
        if traj[i]:
            a0, a1, a2 = _traj_accel(i, dt, pos, vel, pos_sp, vel_ff, acc_ff, up_max, dn_max, vxy_max, gains,
                                     vel_int)
        else:
            a0, a1, a2 = _pos_accel(i, dt, pos, vel, pos_sp, vz_ovr, up_max, dn_max, vxy_max, gains, vel_int)
        _thrust_attitude_row(i, a0, a1, a2, tan_tilt, cy, sy, mass, g, max_thrust, q_out, thrust_out)


@jit
def _pos_accel(i, dt, pos, vel, pos_sp, vz_ovr, up_max, dn_max, vxy_max, gains, vel_int):
    """One row of the original cascade (position modes): the acceleration setpoint; updates vel_int[i]."""
    v0 = gains[i, 0] * (pos_sp[i, 0] - pos[i, 0])
    v1 = gains[i, 1] * (pos_sp[i, 1] - pos[i, 1])
    v2 = gains[i, 2] * (pos_sp[i, 2] - pos[i, 2])
    hs = np.sqrt(v0 * v0 + v1 * v1)
    sc = np_min(1.0, vxy_max[i] / np_max(hs, 1e-9))
    v0 *= sc
    v1 *= sc
    v2 = np_min(np_max(v2, -up_max[i]), dn_max[i])
    if not np.isnan(vz_ovr[i]):
        v2 = vz_ovr[i]
    e0 = v0 - vel[i, 0]
    e1 = v1 - vel[i, 1]
    e2 = v2 - vel[i, 2]
    vel_int[i, 0] = np_min(np_max(vel_int[i, 0] + gains[i, 6] * e0 * dt, -3.0), 3.0)
    vel_int[i, 1] = np_min(np_max(vel_int[i, 1] + gains[i, 7] * e1 * dt, -3.0), 3.0)
    vel_int[i, 2] = np_min(np_max(vel_int[i, 2] + gains[i, 8] * e2 * dt, -3.0), 3.0)
    a0 = gains[i, 3] * e0 + vel_int[i, 0]
    a1 = gains[i, 4] * e1 + vel_int[i, 1]
    a2 = gains[i, 5] * e2 + vel_int[i, 2]
    return a0, a1, a2


@jit
def _thrust_attitude_row(i, a0, a1, a2, tan_tilt, cy, sy, mass, g, max_thrust, q_out, thrust_out):
    """thrust_attitude_from_accel for one row, into q_out[i] and thrust_out[i]."""
    f0 = mass * (a0 - 0.0)
    f1 = mass * (a1 - 0.0)
    f2 = mass * (a2 - g)
    f2 = np_min(f2, -0.1 * mass * g)
    up = -f2
    hor = np.sqrt(f0 * f0 + f1 * f1)
    max_hor = up * tan_tilt[i]
    s = np_min(1.0, max_hor / np_max(hor, 1e-9))
    f0 *= s
    f1 *= s
    nf = np.sqrt((f0 * f0 + f1 * f1) + f2 * f2)
    thrust_out[i] = np_min(nf, max_thrust)
    z0 = -f0 / nf
    z1 = -f1 / nf
    z2 = -f2 / nf
    c0, c1, c2 = cy[i], sy[i], 0.0
    y0 = z1 * c2 - z2 * c1
    y1 = z2 * c0 - z0 * c2
    y2 = z0 * c1 - z1 * c0
    ny = np_max(np.sqrt((y0 * y0 + y1 * y1) + y2 * y2), 1e-9)
    y0 /= ny
    y1 /= ny
    y2 /= ny
    x0 = y1 * z2 - y2 * z1
    x1 = y2 * z0 - y0 * z2
    x2 = y0 * z1 - y1 * z0
    # from_rotation_matrix: columns x_b, y_b, z_b -> r[row, col]
    m00, m01, m02 = x0, y0, z0
    m10, m11, m12 = x1, y1, z1
    m20, m21, m22 = x2, y2, z2
    tr = m00 + m11 + m22
    # argmax over (tr, m00, m11, m22), first maximum wins, a NaN wins at once (numpy argmax)
    k = 0
    best = tr
    if best == best:
        for kk, val in ((1, m00), (2, m11), (3, m22)):
            if val != val:
                k = kk
                break
            if val > best:
                best = val
                k = kk
    if k == 0:
        qw, qx, qy, qz = 1 + tr, m21 - m12, m02 - m20, m10 - m01
    elif k == 1:
        qw, qx, qy, qz = m21 - m12, 1 + m00 - m11 - m22, m01 + m10, m02 + m20
    elif k == 2:
        qw, qx, qy, qz = m02 - m20, m01 + m10, 1 - m00 + m11 - m22, m12 + m21
    else:
        qw, qx, qy, qz = m10 - m01, m02 + m20, m12 + m21, 1 - m00 - m11 + m22
    nq = np.sqrt(((qw * qw + qx * qx) + qy * qy) + qz * qz)
    if nq > 1e-12:
        qw, qx, qy, qz = qw / nq, qx / nq, qy / nq, qz / nq
    else:
        qw, qx, qy, qz = 1.0, 0.0, 0.0, 0.0
    if qw < 0.0:
        qw, qx, qy, qz = -qw, -qx, -qy, -qz
    q_out[i, 0] = qw
    q_out[i, 1] = qx
    q_out[i, 2] = qy
    q_out[i, 3] = qz


def thrust_attitude_from_accel(
    acc_sp_ned_mps2: np.ndarray, yaw_rad: np.ndarray, mass_kg: float, g_mps2: float,
    max_thrust_N: float, tilt_max_rad: float | np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Acceleration setpoint (NED) -> (attitude quaternion, collective thrust N), tilt-limited.

    The thrust vector f = m (a - g e_down) points along -z_body; yaw fixes the heading. The
    vertical component is kept when the tilt limit bites (altitude first, as PX4 does).
    """
    f = mass_kg * (acc_sp_ned_mps2 - np.array([0.0, 0.0, g_mps2]))
    f[:, 2] = np.minimum(f[:, 2], -0.1 * mass_kg * g_mps2)  # always some upward thrust
    up = -f[:, 2]
    hor = np.linalg.norm(f[:, :2], axis=1)
    max_hor = up * np.tan(tilt_max_rad)
    s = np.minimum(1.0, max_hor / np.maximum(hor, 1e-9))
    f[:, :2] *= s[:, None]
    thrust = np.minimum(np.linalg.norm(f, axis=1), max_thrust_N)
    z_b = -f / np.linalg.norm(f, axis=1, keepdims=True)
    x_c = np.stack([np.cos(yaw_rad), np.sin(yaw_rad), np.zeros_like(yaw_rad)], axis=1)
    y_b = np.cross(z_b, x_c)
    y_b /= np.maximum(np.linalg.norm(y_b, axis=1, keepdims=True), 1e-9)
    x_b = np.cross(y_b, z_b)
    rot = np.stack([x_b, y_b, z_b], axis=2)  # columns are body axes in world
    return quat.from_rotation_matrix(rot), thrust

