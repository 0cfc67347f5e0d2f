"""Virtual acceleration -> collective thrust and attitude (the shared outer/inner-loop interface).

Every position-level controller (KCF flocking, LQR racing, formation) produces a virtual
acceleration ``u`` (world NED, m/s^2): the acceleration the drone should have, gravity included
in the plant. This module turns it into a thrust U1 (N) and an attitude quaternion (wxyz,
body FRD -> world NED) so that the rigid-body translational equation

    v_dot = R(q) @ [0, 0, -U1/m] + [0, 0, g]          (NED, thrust along -z_body)

reproduces ``u`` exactly whenever no limit is active.

Paper 000 (z up) writes U1 = m sqrt(ux^2 + uy^2 + (uz + g)^2),
phi_d = asin(m/U1 (ux sin psi - uy cos psi)), theta_d = acos((uz + g) m / (U1 cos phi_d)).
In NED (uz positive down) the same conversion is, with a = g - u_z (the vertical specific-force
demand, > 0 in hover) and U1 = m sqrt(ux^2 + uy^2 + a^2):

    phi_d   = asin( m/U1 (u_y cos psi - u_x sin psi) )
    theta_d = atan2( -(u_x cos psi + u_y sin psi), a )

(derived from R e3 = -(u - g e3) m/U1 with R = Rz(psi) Ry(theta) Rx(phi), ZYX). The paper's acos
returns theta >= 0 only and so loses the sign of the pitch; the atan2 form above keeps it and is
equal in magnitude (cos theta = a m / (U1 cos phi)). North acceleration gives theta < 0: nose
down in FRD; east acceleration gives phi > 0: right wing down.

Limits, applied in this priority (documented contract for every controller):
  1. vertical first: a = g - u_z is clipped into [min_thrust_N/m, max_thrust_N/m] (so a
     commanded free fall or inverted thrust becomes min thrust, level);
  2. then the horizontal part is scaled down (direction kept) so that the tilt stays within
     max_tilt_rad and the total thrust within max_thrust_N.
The returned ``accel_limited_ned_mps2`` is the acceleration the attitude/thrust really produce.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from simulator.physics import quaternion as quat

G_MPS2 = 9.81


@dataclass
class AttitudeCommand:
    """Output of :func:`accel_to_attitude`; leading shape (N,) or () follows the input (numpy scalars
    for one (3,) demand)."""

    quat_wxyz: np.ndarray  # (..., 4) body FRD -> world NED
    thrust_N: np.ndarray | np.float64  # (...,) total thrust U1
    thrust_01: np.ndarray | np.float64  # (...,) U1 / max_thrust_N, in [0, 1]
    roll_rad: np.ndarray | np.float64  # (...,) phi_d
    pitch_rad: np.ndarray | np.float64  # (...,) theta_d
    yaw_rad: np.ndarray  # (...,) psi_d
    accel_limited_ned_mps2: np.ndarray  # (..., 3) acceleration actually commanded
    saturated: np.ndarray | np.bool_  # (...,) bool, any limit active


# quaternion helpers under the names this module's callers use (one implementation: physics.quaternion)
euler_zyx_to_quat_wxyz = quat.from_euler
quat_wxyz_to_rotmat = quat.to_rotation_matrix
quat_wxyz_to_euler_zyx = quat.to_euler


def accel_to_attitude(
    u_ned_mps2: np.ndarray,
    yaw_rad: float | np.ndarray,
    mass_kg: float,
    max_thrust_N: float,
    *,
    g_mps2: float = G_MPS2,
    max_tilt_rad: float = math.radians(45.0),
    min_thrust_N: float = 0.0,
) -> AttitudeCommand:
    """Convert virtual acceleration u (NED, m/s^2, shape (3,) or (N, 3)) and desired yaw (rad)
    into thrust (N), thrust_01 and attitude quaternion wxyz, with tilt and thrust limits.

    Priority: vertical acceleration is kept first (clipped only by the thrust limits), then the
    horizontal acceleration is scaled (direction kept) to respect tilt and max thrust.
    """
    if not (mass_kg > 0 and max_thrust_N > 0 and g_mps2 > 0):
        raise ValueError("mass_kg, max_thrust_N and g_mps2 must be > 0")
    if not 0.0 <= min_thrust_N <= max_thrust_N:
        raise ValueError("need 0 <= min_thrust_N <= max_thrust_N")
    if not 0.0 <= max_tilt_rad < math.pi / 2:
        raise ValueError("max_tilt_rad must be in [0, pi/2)")
    u = np.asarray(u_ned_mps2, dtype=float)
    if u.shape == (3,) and np.ndim(yaw_rad) == 0:
        return _accel_to_attitude_one(u, float(yaw_rad), mass_kg, max_thrust_N, g_mps2, max_tilt_rad, min_thrust_N)
    if u.shape[-1] != 3 or u.ndim > 2:
        raise ValueError(f"u_ned_mps2 must have shape (3,) or (N, 3), got {u.shape}")
    u = np.where(np.isfinite(u), u, 0.0)  # a non-finite demand becomes hover on that axis
    yaw = np.broadcast_to(np.asarray(yaw_rad, dtype=float), u.shape[:-1])

    a_min = min_thrust_N / mass_kg
    a_max = max_thrust_N / mass_kg
    a_v_raw = g_mps2 - u[..., 2]  # vertical specific force demand, up positive
    a_v = np.clip(a_v_raw, a_min, a_max)
    h_vec = u[..., :2]
    h = np.linalg.norm(h_vec, axis=-1)
    h_max = np.minimum(a_v * math.tan(max_tilt_rad), np.sqrt(np.maximum(a_max**2 - a_v**2, 0.0)))
    scale = np.where(h > h_max, h_max / np.where(h > 0, h, 1.0), 1.0)
    h_vec = h_vec * scale[..., None]
    saturated = (a_v != a_v_raw) | (scale < 1.0)

    ux, uy = h_vec[..., 0], h_vec[..., 1]
    spec = np.sqrt(ux**2 + uy**2 + a_v**2)  # U1 / m
    thrust = mass_kg * spec
    cy, sy = np.cos(yaw), np.sin(yaw)
    safe = np.where(spec > 0, spec, 1.0)
    roll = np.where(spec > 0, np.arcsin(np.clip((uy * cy - ux * sy) / safe, -1.0, 1.0)), 0.0)
    pitch = np.where(spec > 0, np.arctan2(-(ux * cy + uy * sy), a_v), 0.0)
    q_wxyz = euler_zyx_to_quat_wxyz(roll, pitch, yaw)
    u_lim = np.stack([ux, uy, g_mps2 - a_v], axis=-1)
    return AttitudeCommand(
        quat_wxyz=q_wxyz,
        thrust_N=thrust,
        thrust_01=np.clip(thrust / max_thrust_N, 0.0, 1.0),
        roll_rad=roll,
        pitch_rad=pitch,
        yaw_rad=np.array(yaw, dtype=float),
        accel_limited_ned_mps2=u_lim,
        saturated=saturated,
    )


def _one(u: np.ndarray, yaw: float, mass_kg: float, max_thrust_N: float, g_mps2: float, max_tilt_rad: float,
         min_thrust_N: float) -> tuple[np.ndarray, float, float, float, np.ndarray, bool]:
    """The conversion for one drone in plain float math: (quat_wxyz, thrust_N, roll, pitch, u_lim, saturated)."""
    ux, uy, uz = (float(x) if math.isfinite(x) else 0.0 for x in u)
    a_min, a_max = min_thrust_N / mass_kg, max_thrust_N / mass_kg
    a_v_raw = g_mps2 - uz
    a_v = min(max(a_v_raw, a_min), a_max)
    h = math.hypot(ux, uy)
    h_max = min(a_v * math.tan(max_tilt_rad), math.sqrt(max(a_max * a_max - a_v * a_v, 0.0)))
    scale = h_max / h if h > h_max and h > 0 else 1.0
    ux, uy = ux * scale, uy * scale
    spec = math.sqrt(ux * ux + uy * uy + a_v * a_v)
    cy, sy = math.cos(yaw), math.sin(yaw)
    if spec > 0:
        roll = math.asin(min(max((uy * cy - ux * sy) / spec, -1.0), 1.0))
        pitch = math.atan2(-(ux * cy + uy * sy), a_v)
    else:
        roll = pitch = 0.0
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cyh, syh = math.cos(yaw / 2), math.sin(yaw / 2)
    q_wxyz = np.array([cr * cp * cyh + sr * sp * syh, sr * cp * cyh - cr * sp * syh,
                       cr * sp * cyh + sr * cp * syh, cr * cp * syh - sr * sp * cyh])
    return q_wxyz, mass_kg * spec, roll, pitch, np.array([ux, uy, g_mps2 - a_v]), a_v != a_v_raw or scale < 1.0


def _accel_to_attitude_one(u: np.ndarray, yaw: float, mass_kg: float, max_thrust_N: float, g_mps2: float,
                           max_tilt_rad: float, min_thrust_N: float) -> AttitudeCommand:
    """accel_to_attitude for one (3,) demand, as an AttitudeCommand of numpy scalars."""
    q_wxyz, thrust, roll, pitch, u_lim, saturated = _one(u, yaw, mass_kg, max_thrust_N, g_mps2, max_tilt_rad,
                                                         min_thrust_N)
    return AttitudeCommand(
        quat_wxyz=q_wxyz, thrust_N=np.float64(thrust), thrust_01=np.float64(min(max(thrust / max_thrust_N, 0.0), 1.0)),
        roll_rad=np.float64(roll), pitch_rad=np.float64(pitch), yaw_rad=np.array(yaw, dtype=float),
        accel_limited_ned_mps2=u_lim, saturated=np.bool_(saturated))


def attitude_fast(u: np.ndarray, yaw: float, mass_kg: float, max_thrust_N: float, g_mps2: float,
                  max_tilt_rad: float, min_thrust_N: float) -> tuple[np.ndarray, float, np.ndarray]:
    """One drone's (quat_wxyz, thrust_01, accel_limited_ned_mps2) without building an AttitudeCommand.

    A companion's per-tick path (~10x faster than the array form; same limits and formulas, tested equal).
    """
    q_wxyz, thrust, _, _, u_lim, _ = _one(u, yaw, mass_kg, max_thrust_N, g_mps2, max_tilt_rad, min_thrust_N)
    return q_wxyz, min(max(thrust / max_thrust_N, 0.0), 1.0), u_lim


def thrust_attitude_to_accel(
    quat_wxyz: np.ndarray, thrust_N: np.ndarray, mass_kg: float, g_mps2: float = G_MPS2
) -> np.ndarray:
    """Rigid-body translational acceleration (NED, m/s^2) from attitude and thrust (no drag)."""
    r = quat_wxyz_to_rotmat(quat_wxyz)
    f_body = np.zeros(np.shape(thrust_N) + (3,))
    f_body[..., 2] = -np.asarray(thrust_N) / mass_kg
    return np.einsum("...ij,...j->...i", r, f_body) + np.array([0.0, 0.0, g_mps2])


def _attitude_rows_py(u: np.ndarray, yaw: np.ndarray, mass: np.ndarray, tmax: np.ndarray, g: np.ndarray,
                      tilt: np.ndarray, tmin: np.ndarray, q: np.ndarray, thr01: np.ndarray, ulim: np.ndarray,
                      redo: np.ndarray) -> None:
    """Kernel of :func:`attitude_fast_batch` (compiled with numba below): `_one`'s float math per row.

    Every operation is the one `_one` does in Python (IEEE double, libm sin/cos/tan/asin/atan2),
    except hypot: numba's and CPython's math.hypot may differ in the last bit, so a row whose
    horizontal demand is within 1e-9 (relative) of its limit, or above it (where h itself scales
    the demand), is flagged in `redo` and left to the Python path.
    """
    for i in range(u.shape[0]):
        ux = u[i, 0] if math.isfinite(u[i, 0]) else 0.0
        uy = u[i, 1] if math.isfinite(u[i, 1]) else 0.0
        uz = u[i, 2] if math.isfinite(u[i, 2]) else 0.0
        a_min, a_max = tmin[i] / mass[i], tmax[i] / mass[i]
        a_v = min(max(g[i] - uz, a_min), a_max)
        h = math.hypot(ux, uy)
        h_max = min(a_v * math.tan(tilt[i]), math.sqrt(max(a_max * a_max - a_v * a_v, 0.0)))
        if h > h_max * (1.0 - 1e-9) or not math.isfinite(h):
            redo[i] = True
            continue
        redo[i] = False
        spec = math.sqrt(ux * ux + uy * uy + a_v * a_v)
        psi = yaw[i]
        cy, sy = math.cos(psi), math.sin(psi)
        if spec > 0:
            roll = math.asin(min(max((uy * cy - ux * sy) / spec, -1.0), 1.0))
            pitch = math.atan2(-(ux * cy + uy * sy), a_v)
        else:
            roll = pitch = 0.0
        cr, sr = math.cos(roll / 2), math.sin(roll / 2)
        cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
        cyh, syh = math.cos(psi / 2), math.sin(psi / 2)
        q[i, 0] = cr * cp * cyh + sr * sp * syh
        q[i, 1] = sr * cp * cyh - cr * sp * syh
        q[i, 2] = cr * sp * cyh + sr * cp * syh
        q[i, 3] = cr * cp * syh - sr * sp * cyh
        thr01[i] = min(max(mass[i] * spec / tmax[i], 0.0), 1.0)
        ulim[i, 0], ulim[i, 1], ulim[i, 2] = ux, uy, g[i] - a_v


_attitude_rows: Callable[..., None]
try:
    import numba as _numba

    _attitude_rows = _numba.njit(cache=True, nogil=True)(_attitude_rows_py)
except Exception:  # pragma: no cover - numba is a dependency; keep working without it
    _attitude_rows = _attitude_rows_py


def attitude_fast_batch(u: np.ndarray, yaw: np.ndarray | float, mass_kg: np.ndarray | float,
                        max_thrust_N: np.ndarray | float, g_mps2: np.ndarray | float, max_tilt_rad: np.ndarray | float,
                        min_thrust_N: np.ndarray | float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`attitude_fast` for B drones at once: (quat (B, 4), thrust_01 (B,), u_lim (B, 3)); the
    per-drone arguments are (B,) arrays or one value for all.

    Row b equals ``attitude_fast(u[b], yaw[b], mass_kg[b], ...)`` bit for bit (compiled kernel with
    the same float operations; rows at or over the horizontal limit go through `attitude_fast`).
    """
    u = np.ascontiguousarray(u, dtype=float).reshape(-1, 3)
    nb = u.shape[0]

    def col(x: np.ndarray | float) -> np.ndarray:
        return np.ascontiguousarray(np.broadcast_to(np.asarray(x, dtype=float), (nb,)))

    yaw, mass, tmax, g, tilt, tmin = (col(x) for x in (yaw, mass_kg, max_thrust_N, g_mps2, max_tilt_rad,
                                                      min_thrust_N))
    q = np.empty((nb, 4))
    thr = np.empty(nb)
    ulim = np.empty((nb, 3))
    redo = np.empty(nb, dtype=np.bool_)
    _attitude_rows(u, yaw, mass, tmax, g, tilt, tmin, q, thr, ulim, redo)
    for b in np.flatnonzero(redo).tolist():
        q[b], thr[b], ulim[b] = attitude_fast(u[b], yaw[b], mass[b], tmax[b], g[b], tilt[b], tmin[b])
    return q, thr, ulim
