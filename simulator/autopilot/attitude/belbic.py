"""BELBIC attitude controller (paper 000, section 4), ATT_CTRL = 1, vectorised over N drones.

One BELBIC per axis (roll, pitch, yaw), each with two sensory inputs and its own weights:
    e      = Theta_d - Theta (ZYX Euler error, each wrapped to (-pi, pi]; rad)
    SI     = [ks1 e, ks2 int e]
    REW    = kr1 e + kr2 int e + kr3 u_prev       (u_prev: the previous output E_b)
    A = V . SI,  O = W . SI,  E_b = A - O
    dV     = a_v SI max(0, REW - A)
    dW     = a_w SI (A - O - REW)                  (BEL_W_RULE = 0, default)
           = a_w SI (REW - A + O)                  (BEL_W_RULE = 1, the paper's text)
Choices (docs/flocking.md):
  * OFC rule: the paper prints dW = a_w SI (REW - A + O). With O = W.SI that gives
    O_{k+1} - (A - REW) = (1 + a_w ||SI||^2) (O_k - (A - REW)): the OFC output runs away from
    its fixed point for every positive rate, contradicting the paper's own stability theorem,
    whose bound a < 2/||SI||^2 is exactly the condition for the error-correcting form
    dW = a_w SI (E_b - REW) of the standard BELBIC (Lucas et al. 2004). Default is that form;
    the literal one is selectable (BEL_W_RULE = 1) and diverges (tests/unit/test_belbic.py).
  * Learning-rate bound: each step the effective rates are min(a, BEL_LR_FRAC * 2/||SI||^2)
    per axis (BEL_LR_FRAC = 0.5 -> a ||SI||^2 <= 1, strictly inside the theorem's (0, 2)).
    At |e| = 0.2 rad the paper's a_v = 0.0025 alone gives a_v ||SI||^2 = 2.4 > 2, so the clip
    matters. Weights are learned per control step (the paper gives no sample rate).
  * Output mapping: E_b is an angular-acceleration command (rad/s^2). The paper's plant has no
    damping and the reward makes E_b ~ (kr1 e + kr2 int e)/(1 - kr3), a PI law, which on
    J theta'' = tau is an undamped oscillator; so the torque is
        tau = J (BEL_OUT_K E_b + BEL_KD (rate_sp - omega))
    with the rate-damping term BEL_KD an addition of ours (set it to 0 for the paper's form).
  * int e is clamped to +-BEL_I_MAX (anti-windup); the paper's gains are quoted "for |e| < 0.2",
    the other gain set is not given, so one set is used everywhere.
  * rate_only axes: tau_k = J_k BEL_RATE_P (rate_sp_k - omega_k), a plain rate P loop; that
    axis's integrator is held at zero and its BELBIC does not learn.
The Euler error is applied per body axis (small-angle approximation of Euler rates = body rates).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np

from simulator.autopilot.attitude.base import AttitudeController, register
from simulator.autopilot.params import ParamDef
from simulator.physics import quaternion as quat
from simulator.physics._numba import jit, np_max, np_min

PARAM_DEFS: list[ParamDef] = [
    ParamDef("BEL_KS1", 156.25, 0.0, 1e4, doc="SI gain on the attitude error"),
    ParamDef("BEL_KS2", 15.75, 0.0, 1e4, doc="SI gain on the integral of the error"),
    ParamDef("BEL_KR1", 17.5, -1e4, 1e4, doc="reward gain on the error"),
    ParamDef("BEL_KR2", 0.75, -1e4, 1e4, doc="reward gain on the integral of the error"),
    ParamDef("BEL_KR3", 0.25, -0.99, 0.99, doc="reward gain on the previous output"),
    ParamDef("BEL_ALPHA_V", 0.0025, 0.0, 10.0, doc="amygdala learning rate"),
    ParamDef("BEL_ALPHA_W", 0.015, 0.0, 10.0, doc="OFC learning rate"),
    ParamDef("BEL_LR_FRAC", 0.5, 0.0, 0.999, doc="rate clip as a fraction of 2/||SI||^2"),
    ParamDef("BEL_W_RULE", 0, 0, 1, is_int=True, doc="OFC rule: 0 standard, 1 paper text"),
    ParamDef("BEL_OUT_K", 1.0, 0.0, 1e3, doc="E_b -> angular accel scale (rad/s^2)"),
    ParamDef("BEL_KD", 6.0, 0.0, 1e3, doc="rate damping (1/s), ours; 0 = paper"),
    ParamDef("BEL_I_MAX", 0.5, 0.0, 100.0, doc="integral clamp (rad s)"),
    ParamDef("BEL_RATE_P", 20.0, 0.0, 1e3, doc="rate-only axes: rate P gain (1/s)"),
]
_DEFAULTS = {d.name: float(d.default) for d in PARAM_DEFS}


def inertia_diag(airframe: Any) -> np.ndarray:
    """(3,) principal inertia (kg m^2) from an Airframe, tolerant of the field naming."""
    for name in ("inertia_diag_kgm2", "inertia_kgm2", "J_kgm2", "inertia", "J"):
        val = getattr(airframe, name, None)
        if val is not None:
            arr = np.asarray(val, dtype=float)
            return np.diag(arr).copy() if arr.shape == (3, 3) else np.broadcast_to(arr, (3,)).copy()
    for names in (("Jx", "Jy", "Jz"), ("Ixx", "Iyy", "Izz"), ("Jx_kgm2", "Jy_kgm2", "Jz_kgm2"),
                  ("Ix", "Iy", "Iz"), ("I_x", "I_y", "I_z"), ("J_x", "J_y", "J_z")):
        if all(hasattr(airframe, k) for k in names):
            return np.array([float(getattr(airframe, k)) for k in names])
    raise AttributeError("airframe has no recognisable inertia field (e.g. inertia_kgm2 (3,) or Jx/Jy/Jz)")


class BelbicCore:
    """BELBIC learning and output for arrays of independent axes, shape (n, k)."""

    def __init__(self, shape: tuple[int, ...], params: Mapping[str, float | np.ndarray] | None = None) -> None:
        self.shape = tuple(shape)
        self.params = params if params is not None else {}
        self.V = np.zeros(self.shape + (2,))
        self.W = np.zeros(self.shape + (2,))
        self.integ = np.zeros(self.shape)
        self.u_prev = np.zeros(self.shape)

    def p(self, name: str) -> float:
        return float(self.params.get(name, _DEFAULTS[name]))

    def reset(self, mask: np.ndarray) -> None:
        m = np.asarray(mask, dtype=bool)
        while m.ndim < len(self.shape):
            m = m[..., None]
        m = np.broadcast_to(m, self.shape)
        self.V[m] = 0.0
        self.W[m] = 0.0
        self.integ[m] = 0.0
        self.u_prev[m] = 0.0

    def step(self, e: np.ndarray, dt_s: float, active: np.ndarray | None = None) -> np.ndarray:
        """Learn from the error e (rad) and return E_b (rad/s^2); inactive axes return 0."""
        e = np.where(np.isfinite(e), e, 0.0)
        act = np.ones(self.shape, dtype=bool) if active is None else np.asarray(active, dtype=bool)
        imax = self.p("BEL_I_MAX")
        self.integ = np.where(act, np.clip(self.integ + e * dt_s, -imax, imax), 0.0)
        si = np.stack([self.p("BEL_KS1") * e, self.p("BEL_KS2") * self.integ], axis=-1)
        a = np.sum(self.V * si, axis=-1)
        o = np.sum(self.W * si, axis=-1)
        rew = self.p("BEL_KR1") * e + self.p("BEL_KR2") * self.integ + self.p("BEL_KR3") * self.u_prev
        s2 = np.sum(si * si, axis=-1)
        bound = np.where(s2 > 0, self.p("BEL_LR_FRAC") * 2.0 / np.where(s2 > 0, s2, 1.0), np.inf)
        av = np.minimum(self.p("BEL_ALPHA_V"), bound)
        aw = np.minimum(self.p("BEL_ALPHA_W"), bound)
        dv = (av * np.maximum(0.0, rew - a))[..., None] * si
        err_w = (rew - a + o) if int(self.p("BEL_W_RULE")) == 1 else (a - o - rew)
        dw = (aw * err_w)[..., None] * si
        self.V = np.where(act[..., None], self.V + dv, self.V)
        self.W = np.where(act[..., None], self.W + dw, self.W)
        out = np.sum((self.V - self.W) * si, axis=-1)
        out = np.where(act & np.isfinite(out), out, 0.0)
        self.u_prev = out
        return out


@register
class BelbicAttitude(AttitudeController):
    """Paper 000's BELBIC inner loop (one BELBIC per axis) with documented rate damping."""

    name: ClassVar[str] = "belbic"
    param_id: ClassVar[int] = 1
    PARAM_DEFS: ClassVar[list[ParamDef]] = PARAM_DEFS

    def __init__(self, n: int, airframe: Any, params: Mapping[str, float | np.ndarray]) -> None:
        super().__init__(n, airframe, params)
        self.J = inertia_diag(airframe)
        self.core = BelbicCore((n, 3), params)
        self.last_error = np.zeros((n, 3))
        self.last_output = np.zeros((n, 3))
        self._euler_buf = (np.empty((4, n)), np.empty((4, n)), np.empty((2, n)))
        self.compiled = True  # False: the numpy reference (tests compare the two)
        self._gain_cache: np.ndarray | None = None
        self._gain_version: int | None = None

    def reset(self, mask: np.ndarray) -> None:
        self.core.reset(np.asarray(mask, dtype=bool))

    def update(
        self,
        dt_s: float,
        q_sp_wxyz: np.ndarray,
        rate_sp_body_radps: np.ndarray,
        rate_only: np.ndarray,
        q_wxyz: np.ndarray,
        omega_body_radps: np.ndarray,
    ) -> np.ndarray:
        """Body torque (n, 3) N m from the attitude setpoint (Euler error per axis)."""
        if not self.compiled:
            return self._update_reference(dt_s, q_sp_wxyz, rate_sp_body_radps, rate_only, q_wxyz, omega_body_radps)
        n = self.n
        rate_only = np.ascontiguousarray(np.asarray(rate_only, dtype=np.bool_).reshape(n, 3))
        omega = np.ascontiguousarray(np.asarray(omega_body_radps, dtype=np.float64).reshape(n, 3))
        rate_sp = np.ascontiguousarray(np.asarray(rate_sp_body_radps, dtype=np.float64).reshape(n, 3))
        # Euler angles: the arithmetic compiled, the arctan2/arcsin from numpy (its SIMD versions
        # differ from libm's in the last bit, and the reference uses numpy's)
        num, den, sarg = self._euler_buf
        _euler_args(np.ascontiguousarray(q_sp_wxyz, dtype=np.float64), np.ascontiguousarray(q_wxyz, dtype=np.float64),
                    num, den, sarg)
        ang = np.arctan2(num, den)  # (4, n): roll_sp, yaw_sp, roll, yaw
        pitch = np.arcsin(sarg)  # (2, n): pitch_sp, pitch
        c = self.core
        g = self._gains()
        e = np.empty((n, 3))
        eb = np.empty((n, 3))
        torque = np.empty((n, 3))
        _belbic_kernel(float(dt_s), ang, pitch, rate_only, omega, rate_sp, g, self.J, c.V, c.W, c.integ, c.u_prev,
                       e, eb, torque)
        self.last_error = e
        self.last_output = eb
        return torque

    def _gains(self) -> np.ndarray:
        version = getattr(self.params, "version", None)
        if self._gain_cache is None or version is None or version != self._gain_version:
            c = self.core
            self._gain_cache = np.array([c.p(k) for k in _KERNEL_PARAMS], dtype=np.float64)
            self._gain_version = version
        return self._gain_cache

    def _update_reference(self, dt_s: float, q_sp_wxyz: np.ndarray, rate_sp_body_radps: np.ndarray,
                          rate_only: np.ndarray, q_wxyz: np.ndarray, omega_body_radps: np.ndarray) -> np.ndarray:
        """The numpy law (BelbicCore.step); the compiled path is tested bit-identical to it."""
        rate_only = np.asarray(rate_only, dtype=bool).reshape(self.n, 3)
        omega = np.asarray(omega_body_radps, dtype=float).reshape(self.n, 3)
        rate_sp = np.asarray(rate_sp_body_radps, dtype=float).reshape(self.n, 3)
        rate_sp = np.where(np.isfinite(rate_sp), rate_sp, 0.0)
        # plain division, not quat.normalize: a non-finite quaternion must stay non-finite (the kernel's rule)
        q_sp = np.asarray(q_sp_wxyz, dtype=float)
        q = np.asarray(q_wxyz, dtype=float)
        e = quat.wrap_pi(quat.to_euler(q_sp / np.linalg.norm(q_sp, axis=-1, keepdims=True))
                         - quat.to_euler(q / np.linalg.norm(q, axis=-1, keepdims=True)))
        e = np.where(rate_only, 0.0, e)
        eb = self.core.step(e, dt_s, active=~rate_only)
        kd = self.core.p("BEL_KD")
        acc_att = self.core.p("BEL_OUT_K") * eb + kd * (rate_sp - omega)
        acc_rate = self.core.p("BEL_RATE_P") * (rate_sp - omega)
        acc = np.where(rate_only, acc_rate, acc_att)
        self.last_error = e
        self.last_output = eb
        return self.J[None, :] * acc

    def telemetry(self) -> dict[str, np.ndarray]:
        return {"belbic_error_rad": self.last_error.copy(), "belbic_output": self.last_output.copy()}


_KERNEL_PARAMS = ("BEL_I_MAX", "BEL_KS1", "BEL_KS2", "BEL_KR1", "BEL_KR2", "BEL_KR3", "BEL_LR_FRAC",
                  "BEL_ALPHA_V", "BEL_ALPHA_W", "BEL_W_RULE", "BEL_KD", "BEL_OUT_K", "BEL_RATE_P")


@jit
def _euler_args(q_sp, q, num, den, sarg):
    """quat_to_euler's arguments of arctan2 (roll, yaw) and arcsin (pitch) for q_sp and q, rows
    [roll_sp, yaw_sp, roll, yaw] and [pitch_sp, pitch]; the same operations as the reference."""
    for i in range(q.shape[0]):
        for src, r in ((q_sp, 0), (q, 2)):
            w0, x0, y0, z0 = src[i, 0], src[i, 1], src[i, 2], src[i, 3]
            nrm = np.sqrt(((w0 * w0 + x0 * x0) + y0 * y0) + z0 * z0)
            w, x, y, z = w0 / nrm, x0 / nrm, y0 / nrm, z0 / nrm
            num[r, i] = 2 * (w * x + y * z)
            den[r, i] = 1 - 2 * (x * x + y * y)
            num[r + 1, i] = 2 * (w * z + x * y)
            den[r + 1, i] = 1 - 2 * (y * y + z * z)
            a = 2 * (w * y - x * z)
            if a != a:
                pass
            elif a < -1.0:
                a = -1.0
            elif a > 1.0:
                a = 1.0
            sarg[r // 2, i] = a




@jit
def _wrap_pi(a):
    """wrap_pi for one float: -((-a + pi) % (2 pi) - pi) with numpy's float remainder."""
    x = -a + np.pi
    b = 2 * np.pi
    m = np.fmod(x, b)
    if m != 0.0:
        if (b < 0) != (m < 0):
            m += b
    else:
        m = math.copysign(0.0, b)
    return -(m - np.pi)


@jit
def _belbic_kernel(dt, ang, pitch, rate_only, omega, rate_sp, g, J, V, W, integ, u_prev, e_out, eb_out,
                   torque):
    """BelbicAttitude._update_reference for all drones and axes in one loop (tested equal)."""
    imax, ks1, ks2, kr1, kr2, kr3, lrf, alpha_v, alpha_w, rule, kd, out_k, rate_p = (
        g[0], g[1], g[2], g[3], g[4], g[5], g[6], g[7], g[8], g[9], g[10], g[11], g[12])
    paper_rule = int(rule) == 1
    for i in range(omega.shape[0]):
        for k in range(3):
            if k == 0:
                sp, cur = ang[0, i], ang[2, i]
            elif k == 1:
                sp, cur = pitch[0, i], pitch[1, i]
            else:
                sp, cur = ang[1, i], ang[3, i]
            ro = rate_only[i, k]
            e = 0.0 if ro else _wrap_pi(sp - cur)
            e_out[i, k] = e
            if not np.isfinite(e):
                e = 0.0
            act = not ro
            if act:
                integ[i, k] = np_min(np_max(integ[i, k] + e * dt, -imax), imax)
            else:
                integ[i, k] = 0.0
            si0 = ks1 * e
            si1 = ks2 * integ[i, k]
            a = V[i, k, 0] * si0 + V[i, k, 1] * si1
            o = W[i, k, 0] * si0 + W[i, k, 1] * si1
            rew = kr1 * e + kr2 * integ[i, k] + kr3 * u_prev[i, k]
            s2 = si0 * si0 + si1 * si1
            bound = lrf * 2.0 / s2 if s2 > 0 else np.inf
            av = np_min(alpha_v, bound)
            aw = np_min(alpha_w, bound)
            cv = av * np_max(0.0, rew - a)
            err_w = (rew - a + o) if paper_rule else (a - o - rew)
            cw = aw * err_w
            if act:
                V[i, k, 0] = V[i, k, 0] + cv * si0
                V[i, k, 1] = V[i, k, 1] + cv * si1
                W[i, k, 0] = W[i, k, 0] + cw * si0
                W[i, k, 1] = W[i, k, 1] + cw * si1
            out = (V[i, k, 0] - W[i, k, 0]) * si0 + (V[i, k, 1] - W[i, k, 1]) * si1
            if not (act and np.isfinite(out)):
                out = 0.0
            u_prev[i, k] = out
            eb_out[i, k] = out
            rs = rate_sp[i, k]
            if not np.isfinite(rs):
                rs = 0.0
            if ro:
                acc = rate_p * (rs - omega[i, k])
            else:
                acc = out_k * out + kd * (rs - omega[i, k])
            torque[i, k] = J[k] * acc
