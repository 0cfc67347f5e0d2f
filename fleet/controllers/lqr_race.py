"""LQR + Luenberger-observer ring racer (paper 001), registered as controller "lqr_race".

Pipeline per control step (docs/racing.md has the reasoning and the measured numbers):
1. Observer: x_hat (12-state, lqr_model) predicted with the ZOH-discretised hover model from the
   last applied input, corrected with y = [telemetry position, Euler angles of the telemetry
   quaternion]: x_hat += L dt (y - C x_hat). L from the continuous ARE of the dual problem
   (A^T, C^T) with Qo = qo I, Ro = ro I.
2. Reference from the "next_ring" sensor (ring rule below), shifted by the repulsion
   f_rep = kappa sum_j (p_i - p_j) / |p_i - p_j|^3 * rep_dt_s (eq. 17-18), p_j the neighbours'
   constant-velocity predictions to now.
3. du = -K (x_hat - x_ref), u = u_e + du, Qc = diag(q_pos I3, eta I3, zeta I3, q_rate I3),
   Rc = diag(rho, r_torque I3). K from scipy.linalg.solve_discrete_are on the ZOH model at the
   control rate with (Qc dt, Rc dt) (default; the continuous gain sampled at 50 Hz puts the fast
   yaw-rate pole at -89 rad/s * 0.02 s = -1.8, and past -2 for r_torque < ~70: unstable), or
   from solve_continuous_are (lqr_design = "continuous").
   Yaw: the hover model is invariant under rotation about world z, so the gain linearised at
   yaw psi0 is K0 T(psi0)^-1 (T rotates position and velocity by Rz(psi0)). Position/velocity
   errors (and the observer's position innovation) are rotated into the current estimated
   heading frame before K0 (and L) are applied: exact gain scheduling in yaw, no extra design.
4. SET_ATTITUDE_TARGET mapping: the closed-loop linear model is stepped attitude_lead_s ahead
   from (x_hat, u); its Euler angles become the attitude setpoint, its body rates the rate
   feed-forward, and thrust_01 = f3 / max_thrust_N.

Ring reference rule (n ring normal, c centre, R radius, s = (p_hat - c).n axial coordinate,
r = lateral distance from the ring axis):
- track (r <= capture_frac R + funnel_slope max(0, -s)): p_ref = c + n min(s + lookahead_m,
  past_m): a point on the ring axis lookahead_m ahead of the drone's projection, which is
  upstream of the ring while far and moves through it to past_m beyond when close;
  v_ref = speed_mps n.
- align (outside the funnel; hysteresis: back to track below half the funnel radius):
  p_ref = c + n min(s, -upstream_m) (onto the axis, and back upstream if too close), v_ref = 0.
- hold (no ring sensed: finished, DNF or before the first reading): hover at the latched point;
  with other drones, moved sideways by finish_spread_m (per drone side/distance) once the ring
  reading has been gone for 0.5 s (out of the race).
Attitude reference: roll = pitch = 0, yaw = atan2(n_e, n_n); rate reference 0.

Scenarios: the schema is registered with fleet.scenario (``[controller.params]``, defaults
filled). Per-drone configurations: ``drone_presets = "qwak,wark,kupo"`` (PRESETS; drone i takes
entry i mod len, its keys override the shared params). ``on_mission_start`` re-initialises the
observer and restarts the statistics; ``metrics()`` adds the latest estimate and reference
(``est_t_s``, ``p_hat_{n,e,d}``, ``p_ref_{n,e,d}``) for the trial runner's error figures.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np
from scipy.linalg import solve_continuous_are, solve_discrete_are

from fleet.control.separation import SeparationParams, separation_fields, separation_for
from fleet.controllers.base import Controller, Neighbour, Observation, Setpoint, VehicleInfo, register
from fleet.controllers.lqr_model import (
    IDX_E,
    IDX_P,
    IDX_V,
    IDX_W,
    N_X,
    RigidBody,
    discretise_zoh,
    numeric_jacobians,
    output_matrix_pose,
)
from simulator.physics import quaternion as quat
from swarm_wire.schema import Field, ScenarioError, validate_section

# The scenario loader (fleet/scenario.py) validates a [controller] section against this;
# validate_params does the same (swarm_wire.schema.validate_section).
F = Field
SCENARIO_SCHEMA: dict[str, Field] = {
    "name": F("str", ""),  # call sign for logs (Qwak, Wark, Kupo)
    # LQR weights: Qc = diag(q_pos I3, eta I3, zeta I3, q_rate I3), Rc = diag(rho, r_torque I3)
    "eta": F("float", 0.1, 1e-6, 1e6),  # velocity weight (paper: 0.1)
    "zeta": F("float", 0.1, 1e-6, 1e6),  # attitude weight (paper: 0.1)
    "rho": F("float", 1.0, 1e-6, 1e6),  # thrust weight (1/N^2) (paper: 1)
    "q_pos": F("float", 1.0, 1e-6, 1e6),  # position weight (paper: 1)
    "q_rate": F("float", 1.0, 1e-6, 1e6),  # angular-velocity weight (paper: 1)
    "r_torque": F("float", 100.0, 1e-6, 1e6),  # torque weight (1/(N m)^2) (paper: 100)
    # observer: Qo = qo I12, Ro = ro I6 (paper: identities)
    "qo": F("float", 1.0, 1e-9, 1e9),
    "ro": F("float", 1.0, 1e-9, 1e9),
    "control_dt_s": F("float", 0.02, 1e-4, 0.5),  # nominal control period (s), also the LQR design rate
    # "discrete": DARE on the ZOH model at control_dt_s with Qc dt, Rc dt (default);
    # "continuous": CARE gain used as is (the paper's; unstable sampled at 50 Hz for r_torque < ~70)
    "lqr_design": F("str", "discrete", choices=("discrete", "continuous")),
    # ring reference
    "speed_mps": F("float", 1.0, 0.0, 30.0),  # velocity reference along the ring normal (m/s)
    "lookahead_m": F("float", 2.0, 0.0, 50.0),  # carrot distance ahead of the axial projection (m)
    "past_m": F("float", 3.0, 0.0, 50.0),  # carrot never goes further than this past the ring (m)
    "upstream_m": F("float", 3.0, 0.0, 50.0),  # align-mode point upstream of the ring (m)
    "capture_frac": F("float", 0.5, 0.0, 1.0),  # funnel radius at the ring plane, fraction of R
    "funnel_slope": F("float", 0.5, 0.0, 10.0),  # funnel widening per metre upstream (m/m)
    # repulsion (eq. 17-18): shift = kappa sum (p_i - p_j)/|p_i - p_j|^3 * rep_dt_s, capped
    "kappa": F("float", 100.0, 0.0, 1e6),  # m^3/s
    "rep_dt_s": F("float", 0.02, 0.0, 10.0),  # Delta t in eq. 18 (paper: the control step) (s)
    "rep_range_m": F("float", 8.0, 0.0, 1e4),  # neighbours farther than this are ignored (m)
    "rep_max_shift_m": F("float", 2.0, 0.0, 100.0),  # cap on the reference shift (m)
    "max_extrapolation_s": F("float", 1.0, 0.0, 10.0),  # cap on neighbour prediction horizon (s)
    # setpoint mapping and limits
    "attitude_lead_s": F("float", 0.02, 0.0, 1.0),  # predict the attitude this far ahead (s)
    "tilt_max_deg": F("float", 35.0, 1.0, 80.0),
    "rate_max_rp_radps": F("float", 4.0, 0.1, 20.0),  # = autopilot RATE_MAX_RP
    "rate_max_y_radps": F("float", 2.0, 0.1, 20.0),  # = autopilot RATE_MAX_Y
    "thrust_min_01": F("float", 0.05, 0.0, 1.0),
    "thrust_max_01": F("float", 0.95, 0.0, 1.0),
    "inertia_diag_kgm2": F("vec3", [6.23e-3, 6.23e-3, 1.12e-3], 1e-6, 10.0),
    # per-drone configurations: comma-separated PRESETS names, drone i takes entry i mod len
    # ("qwak,wark,kupo" = the paper's 3-drone race); a preset's keys override the other params
    "drone_presets": F("str", ""),
    # multi-drone only: a drone out of the race holds finish_spread_m * (i // 2 + 1) to the left
    # (even i) or right (odd i) of its last carrot, clear of the course's finish line (m)
    "finish_spread_m": F("float", 3.0, 0.0, 50.0),
    # the shared short-range separation layer (fleet/control/separation.py), off by default (the
    # paper's repulsion above is the race's own); its acceleration a enters as a position-reference
    # shift a * 1 s^2, capped at separation_radius_m
    "separation": F("bool", False),
    **{k: f for k, f in separation_fields(False).items() if k != "separation"},
}

# The paper's three racers (Table 1). It gives numbers only for Qwak (the finalized weights);
# Wark ("more aggressive angular gains") and Kupo ("more conservative") values are ours.
PRESETS: dict[str, dict[str, Any]] = {
    "qwak": {"name": "Qwak"},
    "wark": {"name": "Wark", "zeta": 10.0, "r_torque": 10.0},
    "kupo": {"name": "Kupo", "eta": 1.0, "rho": 2.0, "speed_mps": 0.8},
}

SEPARATION_SHIFT_S2 = 1.0  # separation acceleration (m/s^2) -> position-reference shift (m)
BLOCK_SIZE = 7  # [p_hat (3) NED m, v_hat (3) NED m/s, next ring index (-1 if none)]


class LqrParamError(ScenarioError):
    """Bad lqr_race parameter; the message names the key."""


def validate_params(params: Mapping[str, Any], where: str = "controller") -> dict[str, Any]:
    """Check keys, types and ranges against SCENARIO_SCHEMA; return params with defaults filled in."""
    out = validate_section(params, SCENARIO_SCHEMA, where, LqrParamError)
    if out["thrust_min_01"] >= out["thrust_max_01"]:
        raise LqrParamError(f"{where}.thrust_min_01: must be below thrust_max_01")
    for name in preset_list(out["drone_presets"]):
        if name not in PRESETS:
            raise LqrParamError(f"{where}.drone_presets: unknown preset {name!r}; known: {', '.join(PRESETS)}")
    return out


def preset_list(spec: str) -> list[str]:
    """'qwak, wark,kupo' -> ['qwak', 'wark', 'kupo'] (lower case, empty entries dropped)."""
    return [s.strip().lower() for s in spec.split(",") if s.strip()]


def params_for_drone(params: Mapping[str, Any], drone_id: int) -> dict[str, Any]:
    """Validated params for one drone: drone_presets entry drone_id mod len applied on top."""
    p = validate_params(params)
    names = preset_list(p["drone_presets"])
    if not names:
        return p
    return validate_params({**p, **PRESETS[names[drone_id % len(names)]]})


# ---------------------------------------------------------------- design


def weight_matrices(p: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """(Qc, Rc) from the eta/zeta/rho parameters."""
    Q = np.diag(np.repeat([p["q_pos"], p["eta"], p["zeta"], p["q_rate"]], 3))
    R = np.diag([p["rho"], p["r_torque"], p["r_torque"], p["r_torque"]])
    return Q, R


def lqr_gain(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Continuous-time LQR gain K = R^-1 B^T P, P from the CARE."""
    P = solve_continuous_are(A, B, Q, R)
    return np.linalg.solve(R, B.T @ P)


def dlqr_gain(Ad: np.ndarray, Bd: np.ndarray, Qd: np.ndarray, Rd: np.ndarray) -> np.ndarray:
    """Discrete-time LQR gain K = (Rd + Bd^T P Bd)^-1 Bd^T P Ad, P from the DARE."""
    P = solve_discrete_are(Ad, Bd, Qd, Rd)
    return np.linalg.solve(Rd + Bd.T @ P @ Bd, Bd.T @ P @ Ad)


def observer_gain(A: np.ndarray, C: np.ndarray, Qo: np.ndarray, Ro: np.ndarray) -> np.ndarray:
    """Luenberger gain from the dual LQR: L = (lqr_gain(A^T, C^T, Qo, Ro))^T."""
    return lqr_gain(A.T, C.T, Qo, Ro).T


def design(body: RigidBody, p: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """A, B (numeric Jacobians at hover), Ad, Bd (ZOH at control_dt_s), C, K, L for the parameters p.

    K: p["lqr_design"] "discrete" = DARE on (Ad, Bd) with (Qc dt, Rc dt), the sampled equivalent
    of the paper's cost; "continuous" = CARE on (A, B). L: CARE of the dual (A^T, C^T, Qo, Ro).
    """
    A, B = numeric_jacobians(body)
    A[np.abs(A) < 1e-9] = 0.0
    B[np.abs(B) < 1e-9] = 0.0
    dt = p["control_dt_s"]
    Ad, Bd = discretise_zoh(A, B, dt)
    C = output_matrix_pose()
    Q, R = weight_matrices(p)
    K = dlqr_gain(Ad, Bd, Q * dt, R * dt) if p["lqr_design"] == "discrete" else lqr_gain(A, B, Q, R)
    L = observer_gain(A, C, p["qo"] * np.eye(N_X), p["ro"] * np.eye(C.shape[0]))
    return {"A": A, "B": B, "Ad": Ad, "Bd": Bd, "C": C, "K": K, "L": L, "Qc": Q, "Rc": R}


def to_heading(x: np.ndarray, psi: float) -> np.ndarray:
    """Rotate the position and velocity parts of a 12-vector by Rz(-psi) (world -> heading frame)."""
    c, s = math.cos(psi), math.sin(psi)
    out = x.copy()
    for sl in (IDX_P, IDX_V):
        a, b = x[sl.start], x[sl.start + 1]
        out[sl.start], out[sl.start + 1] = c * a + s * b, -s * a + c * b
    return out


def from_heading(x: np.ndarray, psi: float) -> np.ndarray:
    """Inverse of to_heading."""
    return to_heading(x, -psi)


class HeadingObserver:
    """Discrete Luenberger observer on the hover model, applied in the estimated heading frame.

    predict: x <- Ad(dt) x + Bd(dt) du (ZOH); correct: x <- x + L dt (y - C x) (yaw innovation
    wrapped). Absolute states are used: the hover A has zero position and yaw columns.
    """

    def __init__(self, A: np.ndarray, B: np.ndarray, C: np.ndarray, L: np.ndarray) -> None:
        self.A, self.B, self.C, self.L = A, B, C, L
        self._disc: dict[float, tuple[np.ndarray, np.ndarray]] = {}

    def disc(self, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
        key = round(dt_s, 6)
        if key not in self._disc:
            if len(self._disc) > 32:
                self._disc.pop(next(iter(self._disc)))
            self._disc[key] = discretise_zoh(self.A, self.B, key)
        return self._disc[key]

    def predict(self, x_hat: np.ndarray, du: np.ndarray, dt_s: float) -> np.ndarray:
        psi = float(x_hat[8])
        Ad, Bd = self.disc(dt_s)
        xh = Ad @ to_heading(x_hat, psi) + Bd @ du
        out = from_heading(xh, psi)
        out[8] = float(quat.wrap_pi_one(out[8]))
        return out

    def correct(self, x_hat: np.ndarray, y: np.ndarray, dt_s: float) -> np.ndarray:
        psi = float(x_hat[8])
        innov = y - self.C @ x_hat
        innov[5] = float(quat.wrap_pi_one(innov[5]))
        c, s = math.cos(psi), math.sin(psi)
        innov[0], innov[1] = c * innov[0] + s * innov[1], -s * innov[0] + c * innov[1]
        dx = from_heading(self.L @ innov, psi) * dt_s
        out = x_hat + dx
        out[8] = float(quat.wrap_pi_one(out[8]))
        return out


# ---------------------------------------------------------------- reference and repulsion


def ring_normal(q_wxyz: np.ndarray) -> np.ndarray:
    """The ring frame's +x axis in NED: first column of R(q)."""
    w, x, y, z = (float(c) for c in q_wxyz)
    n = np.array([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)])
    return n / (np.linalg.norm(n) or 1.0)


def ring_reference(
    p_hat: np.ndarray, ring: np.ndarray, p: Mapping[str, Any], aligning: bool
) -> tuple[np.ndarray, np.ndarray, float, bool]:
    """(p_ref, v_ref, yaw_ref, aligning) from a next_ring reading (see module docstring)."""
    c = np.asarray(ring[0:3], dtype=float)
    n = ring_normal(ring[3:7])
    radius = float(ring[7])
    d = p_hat - c
    s = float(d @ n)
    r = float(np.linalg.norm(d - s * n))
    funnel = p["capture_frac"] * radius + p["funnel_slope"] * max(0.0, -s)
    aligning = r > 0.5 * funnel if aligning else r > funnel
    if aligning:
        p_ref = c + n * min(s, -p["upstream_m"])
        v_ref = np.zeros(3)
    else:
        p_ref = c + n * min(s + p["lookahead_m"], p["past_m"])
        v_ref = p["speed_mps"] * n
    return p_ref, v_ref, math.atan2(n[1], n[0]), aligning


def repulsion(
    p_self: np.ndarray, t_s: float, neighbours: list[Neighbour], kappa: float, range_m: float, max_extrap_s: float
) -> np.ndarray:
    """f_rep = kappa sum_j (p_i - p_j)/|p_i - p_j|^3 (m/s) over neighbours within range_m.

    p_j is the constant-velocity prediction pos + vel (t_s - t_j), horizon clipped to
    [0, max_extrap_s]. Zero without neighbours.
    """
    f = np.zeros(3)
    for nb in neighbours:
        h = min(max(t_s - nb.t_s, 0.0), max_extrap_s)
        pj = np.asarray(nb.pos_ned_m, dtype=float) + h * np.asarray(nb.vel_ned_mps, dtype=float)
        d = p_self - pj
        dist = float(np.linalg.norm(d))
        if not math.isfinite(dist) or dist > range_m or dist < 1e-6:
            continue
        f += kappa * d / dist**3
    return f


# ---------------------------------------------------------------- the controller


@register
class LqrRaceController(Controller):
    """LQR + observer ring racer; see the module docstring. Params: SCENARIO_SCHEMA."""

    name: ClassVar[str] = "lqr_race"
    block_size: ClassVar[int] = BLOCK_SIZE
    records_compute_time: ClassVar[bool] = True  # the compute-time histogram (paper Fig. 2)

    def __init__(self, drone_id: int, n_drones: int, params: Mapping[str, Any], vehicle: VehicleInfo,
                 shared: dict[str, Any] | None = None) -> None:
        p = params_for_drone(params, drone_id)
        super().__init__(drone_id, n_drones, p, vehicle, shared)
        self.p = p
        self.body = RigidBody(vehicle.mass_kg, tuple(p["inertia_diag_kgm2"]), vehicle.g_mps2)
        d = design(self.body, p)
        self.A, self.B, self.C, self.K, self.L = d["A"], d["B"], d["C"], d["K"], d["L"]
        self.observer = HeadingObserver(self.A, self.B, self.C, self.L)
        self.u_e = np.array([self.body.hover_thrust_N, 0.0, 0.0, 0.0])
        self.sep = SeparationParams.from_params(p, default_on=False)
        self.max_thrust_N = float(vehicle.max_thrust_N)
        self.x_hat: np.ndarray | None = None
        self.x_ref = np.zeros(N_X)
        self.du = np.zeros(4)
        self.u = self.u_e.copy()
        self.mode = "init"
        self.next_ring = -1
        self.f_rep = np.zeros(3)
        self._aligning = False
        self._hold: np.ndarray | None = None
        self._t_prev: float | None = None
        self._ref_err_sum = 0.0
        self._n_ref = 0
        self._est_t_s = math.nan
        self._lost_t: float | None = None
        self._spread = False

    def on_mission_start(self, obs: Observation) -> None:
        """Mission start (OFFBOARD follows): re-initialise the observer from telemetry and restart
        the compute-time and error statistics, so they cover the race only (not the take-off,
        when the setpoints were not applied)."""
        self.x_hat = None
        self._t_prev = None
        self._aligning = False
        self._hold = None
        self._lost_t, self._spread = None, False
        self.du = np.zeros(4)
        self.compute.clear()
        self._ref_err_sum = 0.0
        self._n_ref = 0

    # -- estimation

    def _measure(self, obs: Observation) -> np.ndarray:
        return np.concatenate([np.asarray(obs.pos_ned_m, dtype=float), quat.to_euler_one(obs.quat_wxyz)])

    def _estimate(self, obs: Observation, y: np.ndarray) -> np.ndarray:
        if self.x_hat is None or self._t_prev is None or not (0.0 < obs.t_s - self._t_prev < 1.0):
            x = np.zeros(N_X)  # (re)initialise from telemetry
            x[IDX_P], x[IDX_E] = y[0:3], y[3:6]
            x[IDX_V] = np.asarray(obs.vel_ned_mps, dtype=float)
            x[IDX_W] = np.asarray(obs.omega_body_radps, dtype=float)
            if not np.all(np.isfinite(x)):
                x = np.nan_to_num(x)
            return x
        dt = obs.t_s - self._t_prev
        x = self.observer.predict(self.x_hat, self.du, dt)
        return self.observer.correct(x, y, dt)

    # -- reference

    def _reference(self, obs: Observation, x_hat: np.ndarray, neighbours: list[Neighbour]) -> np.ndarray:
        p_hat = x_hat[IDX_P]
        ring = obs.sensors.get("next_ring")
        x_ref = np.zeros(N_X)
        if ring is not None and len(ring) >= 8 and np.all(np.isfinite(ring[:8])):
            p_ref, v_ref, yaw_ref, self._aligning = ring_reference(p_hat, np.asarray(ring), self.p, self._aligning)
            self.mode = "align" if self._aligning else "track"
            self.next_ring = int(ring[8]) if len(ring) >= 9 else max(self.next_ring, 0)
            self._hold = p_ref.copy()  # if the ring disappears (finished), hold the last carrot
            self._hold_yaw = yaw_ref
            self._lost_t, self._spread = None, False
        else:
            if self._hold is None:
                self._hold = p_hat.copy()
                self._hold_yaw = float(x_hat[8])
            elif self._lost_t is None:
                self._lost_t = obs.t_s  # the ring reading just stopped
            elif not self._spread and self.n_drones > 1 and obs.t_s - self._lost_t >= 0.5:
                # out of the race (finished or DNF) for 0.5 s: clear the finish line sideways, a
                # different side and distance per drone, so later finishers do not hit a hovering one
                self._spread = True
                k = self.drone_id // 2 + 1
                side = self.p["finish_spread_m"] * (k if self.drone_id % 2 == 0 else -k)
                yaw = self._hold_yaw
                self._hold = self._hold + side * np.array([-math.sin(yaw), math.cos(yaw), 0.0])
            p_ref, v_ref, yaw_ref = self._hold, np.zeros(3), self._hold_yaw
            self.mode = "hold"
            self.next_ring = -1
        self.f_rep = repulsion(
            p_hat, obs.t_s, neighbours, self.p["kappa"], self.p["rep_range_m"], self.p["max_extrapolation_s"]
        )
        shift = self.f_rep * self.p["rep_dt_s"]
        norm = float(np.linalg.norm(shift))
        if norm > self.p["rep_max_shift_m"]:
            shift *= self.p["rep_max_shift_m"] / norm
        if self.sep.active and neighbours:
            a_sep = separation_for(obs.t_s, self.drone_id, p_hat, x_hat[IDX_V], neighbours, self.sep)
            sep_shift = a_sep * SEPARATION_SHIFT_S2
            norm = float(np.linalg.norm(sep_shift))
            if norm > self.sep.radius_m:
                sep_shift *= self.sep.radius_m / norm
            shift = shift + sep_shift
        x_ref[IDX_P] = p_ref + shift
        x_ref[IDX_V] = v_ref
        x_ref[8] = yaw_ref
        return x_ref

    # -- control

    def update(self, obs: Observation, neighbours: list[Neighbour]) -> Setpoint:
        """One control step: observer, reference, LQR, setpoint mapping (module docstring)."""
        p = self.p
        y = self._measure(obs)
        x_hat = self._estimate(obs, y)
        x_ref = self._reference(obs, x_hat, neighbours)
        psi = float(x_hat[8])
        err = x_hat - x_ref
        err[8] = float(quat.wrap_pi_one(err[8]))
        err_h = to_heading(err, psi)
        du = -self.K @ err_h
        u = self.u_e + du
        u[0] = float(np.clip(u[0], p["thrust_min_01"] * self.max_thrust_N, p["thrust_max_01"] * self.max_thrust_N))
        du = u - self.u_e
        # closed-loop prediction attitude_lead_s ahead (heading frame; attitude part is frame-free)
        Ad, Bd = self.observer.disc(p["attitude_lead_s"]) if p["attitude_lead_s"] > 0 else (np.eye(N_X), None)
        x_pred = Ad @ to_heading(x_hat, psi) + (Bd @ du if Bd is not None else 0.0)
        tilt = math.radians(p["tilt_max_deg"])
        roll = float(np.clip(x_pred[6], -tilt, tilt))
        pitch = float(np.clip(x_pred[7], -tilt, tilt))
        rates = x_pred[IDX_W].copy()
        rmax = np.array([p["rate_max_rp_radps"], p["rate_max_rp_radps"], p["rate_max_y_radps"]])
        rates = np.clip(rates, -rmax, rmax)
        q_sp = quat.from_euler_one(roll, pitch, float(x_pred[8]))
        thrust_01 = float(u[0] / self.max_thrust_N)

        self.x_hat, self.x_ref, self.du, self.u, self._t_prev = x_hat, x_ref, du, u, obs.t_s
        self._est_t_s = obs.t_s
        self._ref_err_sum += float(np.linalg.norm(err[IDX_P]))
        self._n_ref += 1
        R = _rotmat_from_quat(q_sp)
        accel = np.array([0.0, 0.0, self.body.g_mps2]) - (u[0] / self.body.mass_kg) * R[:, 2]
        return Setpoint(quat_wxyz=q_sp, thrust_01=thrust_01, body_rates_radps=rates, accel_cmd_ned_mps2=accel)

    def block(self) -> np.ndarray:
        """[p_hat (3), v_hat (3), next ring index] for neighbours (zeros before the first update)."""
        out = np.zeros(BLOCK_SIZE)
        if self.x_hat is not None:
            out[0:3], out[3:6] = self.x_hat[IDX_P], self.x_hat[IDX_V]
        out[6] = float(self.next_ring)
        return out

    def compute_times_ns(self) -> np.ndarray:
        """Per-step wall time of update() (ns), for the compute-time histogram (paper Fig. 2)."""
        return np.asarray(self.compute.wall_ns, dtype=np.int64)

    def cpu_times_ns(self) -> np.ndarray:
        """Per-step thread CPU time of update() (ns): compute without the preemption a loaded
        machine adds to the wall time (coarser on some platforms)."""
        return np.asarray(self.compute.cpu_ns, dtype=np.int64)

    def metrics(self) -> dict[str, float]:
        ns = self.compute_times_ns()
        out: dict[str, float] = {"steps": float(ns.size), "next_ring": float(self.next_ring)}
        if ns.size:
            us = ns / 1e3
            out.update(
                compute_mean_us=float(us.mean()),
                compute_p50_us=float(np.percentile(us, 50)),
                compute_p99_us=float(np.percentile(us, 99)),
                compute_max_us=float(us.max()),
                compute_frac_under_2ms=float(np.mean(us < 2000.0)),
                ref_pos_err_mean_m=self._ref_err_sum / max(self._n_ref, 1),
            )
        if self.x_hat is not None:  # latest estimate and reference, stamped with its telemetry time
            out["est_t_s"] = float(self._est_t_s)
            for k, ax in enumerate("ned"):
                out[f"p_hat_{ax}"] = float(self.x_hat[k])
                out[f"p_ref_{ax}"] = float(self.x_ref[k])
        return out


def _rotmat_from_quat(q: np.ndarray) -> np.ndarray:
    w, x, y, z = (float(c) for c in q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _register_schema() -> None:
    from fleet.scenario import register_controller_schema

    register_controller_schema(LqrRaceController.name, SCENARIO_SCHEMA)


_register_schema()
