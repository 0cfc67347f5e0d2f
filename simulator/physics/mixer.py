"""Mixer: total thrust and body torques (U1 N; U2, U3, U4 N m, FRD) <-> four rotor speeds (rad/s).

Rotor order and spin follow PX4 (so SERVO_OUTPUT_RAW-style telemetry reads like PX4's):
  X layout: 0 front-right CCW, 1 rear-left CCW, 2 front-left CW, 3 rear-right CW
  + layout: 0 right CCW,       1 left CCW,      2 front CW,      3 back CW
(CCW/CW seen from above.) Rotor i at r_i = (x_i, y_i, 0) in FRD pushes T_i = k_T w_i^2 along -z_body,
so it adds roll torque -y_i T_i and pitch torque x_i T_i; its drag reaction adds yaw torque
s_i k_Q w_i^2 with s_i = +1 for CCW and -1 for CW rotors. Hence [U1..U4] = A @ w^2.

Saturation (w in [omega_min, omega_max]): priorities are roll/pitch torque, then thrust, then yaw.
  1. The roll/pitch part of w^2 (zero-sum over rotors) is scaled down, direction kept, only if its
     spread alone exceeds the rotor range.
  2. The collective (thrust) part is shifted as little as possible to fit the range.
  3. Yaw is added with the largest fraction in [0, 1] that keeps every rotor in range.
Unsaturated commands round-trip exactly through rotor_to_wrench.
"""

from __future__ import annotations

import math

import numpy as np

from simulator.physics._numba import jit
from simulator.physics.airframe import Airframe

# rotor (x, y) direction in body FRD (unit, exact so that symmetric rotors cancel exactly) and spin
# sign +1 CCW / -1 CW seen from above, PX4 motor order
_H = math.sqrt(0.5)
_GEOMETRY = {
    "x": (((_H, _H), 1.0), ((-_H, -_H), 1.0), ((_H, -_H), -1.0), ((-_H, _H), -1.0)),
    "+": (((0.0, 1.0), 1.0), ((0.0, -1.0), 1.0), ((1.0, 0.0), -1.0), ((-1.0, 0.0), -1.0)),
}


def rotor_geometry(airframe: Airframe) -> tuple[np.ndarray, np.ndarray]:
    """(rotor positions (4, 3) m in body FRD, spin signs (4,) +1 CCW / -1 CW seen from above)."""
    pos = np.zeros((4, 3))
    spin = np.zeros(4)
    for i, ((dx, dy), s) in enumerate(_GEOMETRY[airframe.layout]):
        pos[i] = (airframe.arm_length_m * dx, airframe.arm_length_m * dy, 0.0)
        spin[i] = s
    return pos, spin


def allocation_matrix(airframe: Airframe) -> np.ndarray:
    """A (4, 4): [thrust_N, tau_x_Nm, tau_y_Nm, tau_z_Nm] = A @ omega_radps**2."""
    pos, spin = rotor_geometry(airframe)
    kt, kq = airframe.k_thrust_N_per_radps2, airframe.k_torque_Nm_per_radps2
    return np.stack([np.full(4, kt), -pos[:, 1] * kt, pos[:, 0] * kt, spin * kq])


class Mixer:
    """Maps (U1, U2..U4) to saturated rotor speed commands and rotor speeds back to (U1, U2..U4)."""

    def __init__(self, airframe: Airframe) -> None:
        self.airframe = airframe
        self.rotor_pos_body_m, self.spin_dir = rotor_geometry(airframe)
        self.allocation = allocation_matrix(airframe)
        self.allocation_inv = np.linalg.inv(self.allocation)
        self.omega_min_radps = airframe.omega_min_radps
        self.omega_max_radps = airframe.omega_max_radps
        # symmetric layouts: torque columns of A^-1 are zero-sum, the thrust column is uniform
        assert np.allclose(
            self.allocation_inv[:, 1:].sum(axis=0), 0.0, atol=1e-9 * np.abs(self.allocation_inv).max()
        )
        self.last_saturated: np.ndarray = np.zeros(0, dtype=bool)

    def wrench_to_omega_sq(self, thrust_N: np.ndarray, torque_body_Nm: np.ndarray) -> np.ndarray:
        """Unsaturated w^2 (..., 4) in (rad/s)^2 = A^-1 [U1, U2, U3, U4] (may be out of range/negative)."""
        u = np.concatenate(
            [np.asarray(thrust_N, dtype=float)[..., None], np.asarray(torque_body_Nm, dtype=float)], axis=-1
        )
        return u @ self.allocation_inv.T

    def wrench_to_rotor_cmd(self, thrust_N: np.ndarray, torque_body_Nm: np.ndarray) -> np.ndarray:
        """Rotor speed commands (..., 4) rad/s in [omega_min, omega_max].

        thrust_N (...,) in N, torque_body_Nm (..., 3) in N m (FRD). Sets `last_saturated` (...,)
        True where the wrench could not be met exactly.
        """
        thrust = np.asarray(thrust_N, dtype=float)
        torque = np.asarray(torque_body_Nm, dtype=float)
        ainv = self.allocation_inv
        lo, hi = self.omega_min_radps**2, self.omega_max_radps**2
        base = thrust * ainv[0, 0]  # uniform collective w^2 per rotor
        d_rp = torque[..., 0:1] * ainv[:, 1] + torque[..., 1:2] * ainv[:, 2]  # (..., 4), zero-sum
        d_yaw = torque[..., 2:3] * ainv[:, 3]
        # 1. roll/pitch spread larger than the rotor range: scale it down, keep the direction
        spread = d_rp.max(axis=-1) - d_rp.min(axis=-1)
        scale = np.where(spread > hi - lo, (hi - lo) / np.maximum(spread, 1e-300), 1.0)
        d_rp = d_rp * scale[..., None]
        # 2. shift the collective as little as possible to fit
        base_fit = np.clip(base, lo - d_rp.min(axis=-1), hi - d_rp.max(axis=-1))
        s0 = base_fit[..., None] + d_rp
        # 3. largest yaw fraction alpha in [0, 1] keeping every rotor in [lo, hi]
        with np.errstate(divide="ignore", invalid="ignore"):
            lim = np.where(d_yaw > 0, (hi - s0) / d_yaw, np.where(d_yaw < 0, (lo - s0) / d_yaw, np.inf))
        alpha = np.clip(lim.min(axis=-1), 0.0, 1.0)
        s = np.clip(s0 + alpha[..., None] * d_yaw, lo, hi)
        rel = 1e-9 * hi
        self.last_saturated = (scale < 1.0) | (np.abs(base_fit - base) > rel) | (alpha < 1.0)
        return np.sqrt(s)

    def wrench_to_rotor_cmd_fast(self, thrust_N: np.ndarray, torque_body_Nm: np.ndarray) -> np.ndarray:
        """Same result as wrench_to_rotor_cmd for (n,) / (n, 3) inputs, compiled (the autopilot's hot path)."""
        out = np.empty((thrust_N.shape[0], 4))
        _mix_kernel(np.ascontiguousarray(thrust_N, dtype=np.float64), np.ascontiguousarray(torque_body_Nm,
                    dtype=np.float64), self.allocation_inv, self.omega_min_radps**2, self.omega_max_radps**2, out)
        return out

    def rotor_to_wrench(self, omega_radps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(thrust_N (...,), torque_body_Nm (..., 3)) produced by rotor speeds (..., 4) rad/s."""
        w = np.asarray(omega_radps, dtype=float)
        u = (w * w) @ self.allocation.T
        return u[..., 0], u[..., 1:]

    def thrust_01_to_N(self, thrust_01: np.ndarray) -> np.ndarray:
        """Normalised thrust (0..1, linear in force) to newtons."""
        return np.asarray(thrust_01, dtype=float) * self.airframe.max_thrust_N


@jit
def _nanmax4(a, b, c, d):
    """max of four floats like ndarray.max (a NaN is returned as soon as it is met)."""
    m = a
    if m != m:
        return m
    for v in (b, c, d):
        if v != v:
            return v
        if v > m:
            m = v
    return m


@jit
def _nanmin4(a, b, c, d):
    """min of four floats like ndarray.min (a NaN is returned as soon as it is met)."""
    m = a
    if m != m:
        return m
    for v in (b, c, d):
        if v != v:
            return v
        if v < m:
            m = v
    return m


@jit
def _mix_kernel(thrust, torque, ainv, lo, hi, out):
    """Per drone, the three saturation steps of Mixer.wrench_to_rotor_cmd (scalar locals, no
    per-drone temporaries; the same operations as _mix_kernel_reference, tested equal)."""
    for i in range(thrust.shape[0]):
        base = thrust[i] * ainv[0, 0]
        t0, t1, t2 = torque[i, 0], torque[i, 1], torque[i, 2]
        r0 = t0 * ainv[0, 1] + t1 * ainv[0, 2]
        r1 = t0 * ainv[1, 1] + t1 * ainv[1, 2]
        r2 = t0 * ainv[2, 1] + t1 * ainv[2, 2]
        r3 = t0 * ainv[3, 1] + t1 * ainv[3, 2]
        y0 = t2 * ainv[0, 3]
        y1 = t2 * ainv[1, 3]
        y2 = t2 * ainv[2, 3]
        y3 = t2 * ainv[3, 3]
        spread = _nanmax4(r0, r1, r2, r3) - _nanmin4(r0, r1, r2, r3)
        if spread > hi - lo:
            f = (hi - lo) / spread
            r0 *= f
            r1 *= f
            r2 *= f
            r3 *= f
        b = min(max(base, lo - _nanmin4(r0, r1, r2, r3)), hi - _nanmax4(r0, r1, r2, r3))
        alpha = 1.0
        for rk, yk in ((r0, y0), (r1, y1), (r2, y2), (r3, y3)):
            s0 = b + rk
            if yk > 0:
                alpha = min(alpha, (hi - s0) / yk)
            elif yk < 0:
                alpha = min(alpha, (lo - s0) / yk)
        alpha = max(alpha, 0.0)
        out[i, 0] = np.sqrt(min(max(b + r0 + alpha * y0, lo), hi))
        out[i, 1] = np.sqrt(min(max(b + r1 + alpha * y1, lo), hi))
        out[i, 2] = np.sqrt(min(max(b + r2 + alpha * y2, lo), hi))
        out[i, 3] = np.sqrt(min(max(b + r3 + alpha * y3, lo), hi))


@jit
def _mix_kernel_reference(thrust, torque, ainv, lo, hi, out):
    """The first compiled mixer (per-drone temporaries); kept as the reference of _mix_kernel."""
    for i in range(thrust.shape[0]):
        base = thrust[i] * ainv[0, 0]
        d_rp = np.empty(4)
        d_yaw = np.empty(4)
        for k in range(4):
            d_rp[k] = torque[i, 0] * ainv[k, 1] + torque[i, 1] * ainv[k, 2]
            d_yaw[k] = torque[i, 2] * ainv[k, 3]
        spread = d_rp.max() - d_rp.min()
        if spread > hi - lo:
            d_rp *= (hi - lo) / spread
        b = min(max(base, lo - d_rp.min()), hi - d_rp.max())
        alpha = 1.0
        for k in range(4):
            s0 = b + d_rp[k]
            if d_yaw[k] > 0:
                alpha = min(alpha, (hi - s0) / d_yaw[k])
            elif d_yaw[k] < 0:
                alpha = min(alpha, (lo - s0) / d_yaw[k])
        alpha = max(alpha, 0.0)
        for k in range(4):
            out[i, k] = np.sqrt(min(max(b + d_rp[k] + alpha * d_yaw[k], lo), hi))
