"""ESO + backstepping attitude controller (paper 002), vectorised over N drones. ATT_CTRL = 2.

Model per axis (the paper's attitude subsystem), with Omega the body rates (FRD, rad/s):
    Theta_dot = Omega,   Omega_dot = F(Omega) + G U + D
    F = [(Jy - Jz)/Jx q r, (Jz - Jx)/Jy p r, (Jx - Jy)/Jz p q],  G = diag(1/Jx, 1/Jy, 1/Jz)
(J from the airframe). Theta error: E_Theta = -rotvec(q_e), q_e = conj(q) q_sp (body axes), which
equals Theta - Theta_d to first order and has no Euler singularity.

ESO (the paper's form: states Omega_hat, D_hat per axis; D in rad/s^2):
    Omega_hat_dot = F + G U + D_hat - g3 (Omega_hat - Omega),   D_hat_dot = -g4 (Omega_hat - Omega)
with g3 = 2 w_o, g4 = w_o^2 (both observer poles at -w_o; the paper gives no values).

Backstepping: Omega_d = Theta_d_dot - c1 E_Theta (Theta_d_dot = 0 for attitude setpoints), E_Omega =
Omega - Omega_d, Omega_d_dot = -c1 Omega, and the paper's law
    U = G^-1 (-c2 E_Omega - E_Theta - F - D_hat + Omega_d_dot)
giving E_Theta_dot = -c1 E_Theta + E_Omega, E_Omega_dot = -E_Theta - c2 E_Omega + (D - D_hat).
rate_only axes: E_Theta = 0 and Omega_d = the rate setpoint (a rate loop U = G^-1(-c2 (Omega -
Omega_sp) - F - D_hat), still with disturbance compensation). The torque is clipped per axis to
ESO_TAU_RP / ESO_TAU_Y and the ESO is fed the clipped torque.

telemetry(): {"eso_disturbance_Nm": J * D_hat (n, 3), N m body} (DEBUG_VECT "ESO_D") comparable with the physics' torque
disturbance (it also absorbs unmodelled effects: rotor lag, drag torques, mixer saturation).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from simulator.autopilot.attitude.base import AttitudeController, column, per_axis, register
from simulator.autopilot.params import ParamDef
from simulator.physics import quaternion as quat
from simulator.physics._numba import jit, np_max, np_min
from simulator.physics.airframe import Airframe


def coupling(omega: np.ndarray, J: np.ndarray) -> np.ndarray:
    """F(Omega) (n, 3) rad/s^2: the gyroscopic term -J^-1 (Omega x J Omega) for diagonal J (3,)."""
    return -np.cross(omega, J * omega) / J


def eso_step(w_hat: np.ndarray, d_hat: np.ndarray, omega: np.ndarray, f: np.ndarray, g_u: np.ndarray,
             w_o: np.ndarray | float, dt_s: float) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """One explicit-Euler step of the ESO; returns (Omega_hat, D_hat) (rad/s, rad/s^2)."""
    e = w_hat - omega
    w_new = w_hat + dt_s * (f + g_u + d_hat - 2.0 * w_o * e)
    d_new = d_hat - dt_s * (np.asarray(w_o) ** 2) * e
    return w_new, d_new


def backstepping_accel(e_theta: np.ndarray, omega: np.ndarray, omega_d: np.ndarray, omega_d_dot: np.ndarray,
                       f: np.ndarray, d_hat: np.ndarray, c2: np.ndarray | float) -> np.ndarray:  # fmt: skip
    """G U (rad/s^2) of the paper's law: -c2 E_Omega - E_Theta - F - D_hat + Omega_d_dot."""
    return -c2 * (omega - omega_d) - e_theta - f - d_hat + omega_d_dot


@register
class EsoAttitude(AttitudeController):
    name = "eso"
    param_id = 2
    DEBUG_VECT = {"eso_disturbance_Nm": "ESO_D"}
    TRUTH_KEYS = ("eso_disturbance_Nm",)  # the observer figures compare it with torque_disturbance_body_Nm
    PARAM_DEFS = [
        ParamDef("ESO_WO", 40.0, 1.0, 300.0, doc="observer bandwidth w_o (rad/s): g3 = 2 w_o, g4 = w_o^2"),
        ParamDef("ESO_C1_RP", 10.0, 0.0, 100.0, doc="roll/pitch backstepping attitude gain c1 (1/s)"),
        ParamDef("ESO_C2_RP", 25.0, 0.0, 300.0, doc="roll/pitch backstepping rate gain c2 = kappa_Omega (1/s)"),
        ParamDef("ESO_C1_Y", 4.0, 0.0, 100.0, doc="yaw backstepping attitude gain c1 (1/s)"),
        ParamDef("ESO_C2_Y", 10.0, 0.0, 300.0, doc="yaw backstepping rate gain c2 (1/s)"),
        ParamDef("ESO_TAU_RP", 2.0, 0.01, 20.0, doc="roll/pitch torque limit (N m)"),
        ParamDef("ESO_TAU_Y", 0.3, 0.01, 20.0, doc="yaw torque limit (N m)"),
        ParamDef("ESO_RATE_MAX", 6.0, 0.1, 30.0, doc="limit on Omega_d (rad/s)"),
    ]

    def __init__(self, n: int, airframe: Airframe, params: Mapping[str, float | np.ndarray]) -> None:
        super().__init__(n, airframe, params)
        self.J = np.asarray(airframe.inertia_diag_kgm2, dtype=float)
        self.w_hat = np.zeros((n, 3))
        self.d_hat = np.zeros((n, 3))
        self.u_prev = np.zeros((n, 3))  # last torque (N m)
        self.started = np.zeros(n, dtype=bool)
        self.compiled = True  # False: the numpy reference (tests compare the two)
        self._qe = np.empty((n, 4))
        self._s = np.empty(n)
        self._gain_cache: np.ndarray | None = None
        self._gain_version: int | None = None

    def _gains(self) -> np.ndarray:
        """(n, 16): w_o, c1 (3), c2 (3), rate_max, lim (3), spare; rebuilt when a parameter changes."""
        p = self.params
        version = getattr(p, "version", None)
        if self._gain_cache is None or version is None or version != self._gain_version:
            n = self.n
            cols = [np.broadcast_to(column(p["ESO_WO"]), (n, 1)),
                    np.broadcast_to(per_axis(p["ESO_C1_RP"], p["ESO_C1_RP"], p["ESO_C1_Y"]), (n, 3)),
                    np.broadcast_to(per_axis(p["ESO_C2_RP"], p["ESO_C2_RP"], p["ESO_C2_Y"]), (n, 3)),
                    np.broadcast_to(column(p["ESO_RATE_MAX"]), (n, 1)),
                    np.broadcast_to(per_axis(p["ESO_TAU_RP"], p["ESO_TAU_RP"], p["ESO_TAU_Y"]), (n, 3))]
            self._gain_cache = np.ascontiguousarray(np.concatenate(cols, axis=1), dtype=np.float64)
            self._gain_version = version
        return self._gain_cache

    def reset(self, mask: np.ndarray) -> None:
        self.w_hat[mask] = 0.0
        self.d_hat[mask] = 0.0
        self.u_prev[mask] = 0.0
        self.started[mask] = False

    def update(
        self,
        dt_s: float,
        q_sp_wxyz: np.ndarray,
        rate_sp_body_radps: np.ndarray,
        rate_only: np.ndarray,
        q_wxyz: np.ndarray,
        omega_body_radps: np.ndarray,
    ) -> np.ndarray:
        if not self.compiled:
            return self._update_reference(dt_s, q_sp_wxyz, rate_sp_body_radps, rate_only, q_wxyz, omega_body_radps)
        n = self.n
        om = np.ascontiguousarray(omega_body_radps, dtype=np.float64).reshape(n, 3)
        qe, sn = self._qe, self._s
        _error_kernel(np.ascontiguousarray(q_wxyz, dtype=np.float64), np.ascontiguousarray(q_sp_wxyz, dtype=np.float64),
                      qe, sn)
        angle = 2.0 * np.arctan2(sn, qe[..., 0])  # numpy's arctan2 on the same views as quat.to_rotvec
        tau = np.empty((n, 3))
        rate_sp = np.ascontiguousarray(np.broadcast_to(rate_sp_body_radps, (n, 3)), dtype=np.float64)
        _eso_kernel(float(dt_s), om, rate_sp,
                    np.ascontiguousarray(np.broadcast_to(rate_only, (n, 3)), dtype=np.bool_), qe, sn, angle,
                    self._gains(), self.J, self.w_hat, self.d_hat, self.u_prev, self.started, tau)
        self.u_prev = tau
        return tau

    def _update_reference(self, dt_s: float, q_sp_wxyz: np.ndarray, rate_sp_body_radps: np.ndarray,
                          rate_only: np.ndarray, q_wxyz: np.ndarray, omega_body_radps: np.ndarray) -> np.ndarray:
        """The numpy law; the compiled path is tested bit-identical to it."""
        p = self.params
        J = self.J
        om = np.asarray(omega_body_radps, dtype=float)
        # the observer starts at the measured rate
        fresh = ~self.started
        self.w_hat[fresh] = om[fresh]
        self.started[:] = True
        f = coupling(om, J)
        self.w_hat, self.d_hat = eso_step(self.w_hat, self.d_hat, om, f, self.u_prev / J, column(p["ESO_WO"]), dt_s)
        c1 = per_axis(p["ESO_C1_RP"], p["ESO_C1_RP"], p["ESO_C1_Y"])
        c2 = per_axis(p["ESO_C2_RP"], p["ESO_C2_RP"], p["ESO_C2_Y"])
        e_theta = -quat.to_rotvec(quat.error(q_wxyz, q_sp_wxyz))  # ~ Theta - Theta_d (rad)
        e_theta = np.where(rate_only, 0.0, e_theta)
        rmax = column(p["ESO_RATE_MAX"])
        omega_d = np.where(rate_only, rate_sp_body_radps, np.clip(-c1 * e_theta, -rmax, rmax))
        omega_d_dot = np.where(rate_only, 0.0, -c1 * om)
        acc = backstepping_accel(e_theta, om, omega_d, omega_d_dot, f, self.d_hat, c2)
        lim = per_axis(p["ESO_TAU_RP"], p["ESO_TAU_RP"], p["ESO_TAU_Y"])
        tau = np.clip(J * acc, -lim, lim)
        self.u_prev = tau
        return tau

    def telemetry(self) -> dict[str, np.ndarray]:
        return {"eso_disturbance_Nm": self.d_hat * self.J}


@jit
def _error_kernel(q, q_sp, qe, sn):
    """quat.error(q, q_sp) (canonical conj(q) * q_sp) and the norm of its vector part, per drone."""
    for i in range(q.shape[0]):
        w1, x1, y1, z1 = q[i, 0] * 1.0, q[i, 1] * -1.0, q[i, 2] * -1.0, q[i, 3] * -1.0
        w2, x2, y2, z2 = q_sp[i, 0], q_sp[i, 1], q_sp[i, 2], q_sp[i, 3]
        w = w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2
        x = w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2
        y = w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2
        z = w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2
        if w < 0.0:
            w, x, y, z = -w, -x, -y, -z
        qe[i, 0] = w
        qe[i, 1] = x
        qe[i, 2] = y
        qe[i, 3] = z
        sn[i] = np.sqrt((x * x + y * y) + z * z)




@jit
def _eso_kernel(dt, om, rate_sp, rate_only, qe, sn, angle, g, J, w_hat, d_hat, u_prev, started, tau):
    """EsoAttitude._update_reference per drone (same operations, same order; tested equal)."""
    for i in range(om.shape[0]):
        if not started[i]:  # the observer starts at the measured rate
            for k in range(3):
                w_hat[i, k] = om[i, k]
            started[i] = True
        p, q, r = om[i, 0], om[i, 1], om[i, 2]
        b0, b1, b2 = J[0] * p, J[1] * q, J[2] * r
        f0 = -(q * b2 - r * b1) / J[0]
        f1 = -(r * b0 - p * b2) / J[1]
        f2 = -(p * b1 - q * b0) / J[2]
        wo = g[i, 0]
        s = sn[i]
        w = qe[i, 0]
        if s > 1e-9:
            scale = angle[i] / s
        else:
            scale = 2.0 / np_max(w, 1e-12)
        rmax = g[i, 7]
        for k in range(3):
            f = f0 if k == 0 else (f1 if k == 1 else f2)
            e = w_hat[i, k] - om[i, k]
            gu = u_prev[i, k] / J[k]
            w_hat[i, k] = w_hat[i, k] + dt * (f + gu + d_hat[i, k] - 2.0 * wo * e)
            d_hat[i, k] = d_hat[i, k] - dt * (wo * wo) * e
            c1 = g[i, 1 + k]
            c2 = g[i, 4 + k]
            lim = g[i, 8 + k]
            if rate_only[i, k]:
                e_theta = 0.0
                omega_d = rate_sp[i, k]
                omega_d_dot = 0.0
            else:
                e_theta = -(qe[i, 1 + k] * scale)
                omega_d = np_min(np_max(-c1 * e_theta, -rmax), rmax)
                omega_d_dot = -c1 * om[i, k]
            acc = -c2 * (om[i, k] - omega_d) - e_theta - f - d_hat[i, k] + omega_d_dot
            tau[i, k] = np_min(np_max(J[k] * acc, -lim), lim)
