"""PID attitude controller (the baseline): P on the quaternion attitude error -> body-rate setpoint,
PID on body rate -> angular acceleration, times J plus the gyroscopic term -> body torque (FRD, N m).

This is the cascade PX4's mc_att_control / mc_rate_control use, vectorised over N drones.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from numba import njit

from simulator.autopilot.attitude.base import AttitudeController, column, per_axis, register
from simulator.autopilot.params import ParamDef
from simulator.physics.airframe import Airframe


@register
class PidAttitude(AttitudeController):
    name = "pid"
    param_id = 0
    PARAM_DEFS = [
        ParamDef("ATT_P_RP", 7.0, 0.0, 50.0, doc="roll/pitch attitude P gain (1/s)"),
        ParamDef("ATT_P_Y", 3.0, 0.0, 50.0, doc="yaw attitude P gain (1/s)"),
        ParamDef("RATE_P_RP", 20.0, 0.0, 200.0, doc="roll/pitch rate P gain (rad/s^2 per rad/s)"),
        ParamDef("RATE_I_RP", 5.0, 0.0, 200.0, doc="roll/pitch rate I gain (rad/s^2 per rad)"),
        ParamDef("RATE_D_RP", 0.0, 0.0, 5.0, doc="roll/pitch rate D gain (rad/s^2 per rad/s^2)"),
        ParamDef("RATE_P_Y", 8.0, 0.0, 200.0, doc="yaw rate P gain"),
        ParamDef("RATE_I_Y", 1.0, 0.0, 200.0, doc="yaw rate I gain"),
        ParamDef("RATE_MAX_RP", 4.0, 0.1, 20.0, doc="roll/pitch rate limit (rad/s)"),
        ParamDef("RATE_MAX_Y", 2.0, 0.1, 20.0, doc="yaw rate limit (rad/s)"),
        ParamDef("RATE_I_LIM", 2.0, 0.0, 50.0, doc="rate integrator limit (rad/s^2 equivalent)"),
    ]

    def __init__(self, n: int, airframe: Airframe, params: Mapping[str, float | np.ndarray]) -> None:
        super().__init__(n, airframe, params)
        self.J = np.asarray(airframe.inertia_diag_kgm2, dtype=float)
        self.rate_int = np.zeros((n, 3))
        self.prev_rate_err = np.zeros((n, 3))
        self._gain_cache: np.ndarray | None = None
        self._gain_version: int | None = None

    def reset(self, mask: np.ndarray) -> None:
        self.rate_int[mask] = 0.0
        self.prev_rate_err[mask] = 0.0

    def _gains(self) -> tuple[np.ndarray, ...]:
        p = self.params
        att_p = per_axis(p["ATT_P_RP"], p["ATT_P_RP"], p["ATT_P_Y"])
        rate_p = per_axis(p["RATE_P_RP"], p["RATE_P_RP"], p["RATE_P_Y"])
        rate_i = per_axis(p["RATE_I_RP"], p["RATE_I_RP"], p["RATE_I_Y"])
        rate_d = per_axis(p["RATE_D_RP"], p["RATE_D_RP"], 0.0)
        rate_max = per_axis(p["RATE_MAX_RP"], p["RATE_MAX_RP"], p["RATE_MAX_Y"])
        return att_p, rate_p, rate_i, rate_d, rate_max

    def update(
        self,
        dt_s: float,
        q_sp_wxyz: np.ndarray,
        rate_sp_body_radps: np.ndarray,
        rate_only: np.ndarray,
        q_wxyz: np.ndarray,
        omega_body_radps: np.ndarray,
    ) -> np.ndarray:
        version = getattr(self.params, "version", None)
        if self._gain_cache is None or version != self._gain_version:
            att_p, rate_p, rate_i, rate_d, rate_max = self._gains()
            lim = np.broadcast_to(column(self.params["RATE_I_LIM"]), (self.n, 1))[:, 0]
            self._gain_cache = np.ascontiguousarray(np.concatenate(
                [np.broadcast_to(g, (self.n, 3)) for g in (att_p, rate_p, rate_i, rate_d, rate_max)]
                + [lim[:, None]], axis=1))
            self._gain_version = version
        torque = np.empty((self.n, 3))
        _pid_kernel(float(dt_s), q_sp_wxyz, rate_sp_body_radps, rate_only, q_wxyz, omega_body_radps,
                    self._gain_cache, self.J, self.rate_int, self.prev_rate_err, torque)
        return torque


@njit(cache=True)
def _pid_kernel(dt, q_sp, rate_sp, rate_only, q, w, gains, J, rate_int, prev_err, out):
    """Per drone: body-frame error rotation vector -> rate command -> PID -> torque (in place)."""
    for i in range(q.shape[0]):
        # q_e = conj(q) * q_sp, shortest way
        w1, x1, y1, z1 = q[i, 0], -q[i, 1], -q[i, 2], -q[i, 3]
        w2, x2, y2, z2 = q_sp[i, 0], q_sp[i, 1], q_sp[i, 2], q_sp[i, 3]
        ew = w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2
        ex = w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2
        ey = w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2
        ez = w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2
        if ew < 0.0:
            ew, ex, ey, ez = -ew, -ex, -ey, -ez
        sn = np.sqrt(ex * ex + ey * ey + ez * ez)
        k = 2.0 * np.arctan2(sn, ew) / sn if sn > 1e-12 else 2.0
        err = (ex * k, ey * k, ez * k)
        ang = np.empty(3)
        for a in range(3):
            att_p, rp, ri, rd, rmax = gains[i, a], gains[i, 3 + a], gains[i, 6 + a], gains[i, 9 + a], gains[i, 12 + a]
            lim = gains[i, 15]
            if rate_only[i, a]:
                cmd = rate_sp[i, a]
            else:
                cmd = att_p * err[a] + rate_sp[i, a]
            cmd = min(max(cmd, -rmax), rmax)
            e = cmd - w[i, a]
            rate_int[i, a] = min(max(rate_int[i, a] + ri * e * dt, -lim), lim)
            de = (e - prev_err[i, a]) / dt
            prev_err[i, a] = e
            ang[a] = rp * e + rate_int[i, a] + rd * de
        hx, hy, hz = J[0] * w[i, 0], J[1] * w[i, 1], J[2] * w[i, 2]
        out[i, 0] = J[0] * ang[0] + (w[i, 1] * hz - w[i, 2] * hy)
        out[i, 1] = J[1] * ang[1] + (w[i, 2] * hx - w[i, 0] * hz)
        out[i, 2] = J[2] * ang[2] + (w[i, 0] * hy - w[i, 1] * hx)
