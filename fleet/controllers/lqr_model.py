"""The 12-state quadrotor model of paper 001 (LQR drone racing) and its hover linearisation.

State  x = [p (3), v (3), e (3), w (3)]:
  p  position, world NED (m)
  v  velocity, world NED (m/s)   (the paper writes body-frame velocity; at hover with yaw 0 the
                                  two linearisations are identical, and world-frame velocity is
                                  what the simulator integrates)
  e  Euler angles ZYX [roll phi, pitch theta, yaw psi] (rad), body FRD -> world NED
  w  body angular velocity, FRD (rad/s)
Input  u = [f3, tau_x, tau_y, tau_z]: total thrust (N, along body -z, i.e. upward at hover) and
body torques (N m). (The paper orders u = [tau, f3]; we put thrust first.)

Equations (the rigid body the simulator integrates, no drag):
  p' = v
  v' = g e3 - (f3 / m) R(e) e3                       (gravity +z down, thrust along -z body)
  e' = W(phi, theta) w                               (ZYX Euler kinematics)
  J w' = tau - w x (J w)                             (Euler's rotation equation)

Hover equilibrium: x_e = [p_e, 0, 0, 0] (any p_e, and any yaw: the dynamics are invariant under
rotation about the world z axis, which the controller exploits), u_e = [m g, 0, 0, 0].

The Jacobians A, B are taken numerically (central differences of F) and analytically; tests
compare them. Measurement model: y = [p, e] (telemetry position and attitude; C selects them).
A marker model (the paper's choice: world positions of body-fixed markers) is also provided.

Quaternion/Euler helpers here are small scalar versions (wxyz, body->world, ZYX), kept local so
the controller does not depend on the simulator package; they follow docs/architecture.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

G_MPS2 = 9.81
N_X = 12
N_U = 4
IDX_P = slice(0, 3)
IDX_V = slice(3, 6)
IDX_E = slice(6, 9)
IDX_W = slice(9, 12)


@dataclass(frozen=True)
class RigidBody:
    """Airframe constants the model needs: mass (kg), inertia diagonal (kg m^2), gravity (m/s^2)."""

    mass_kg: float = 1.3
    inertia_diag_kgm2: tuple[float, float, float] = (6.23e-3, 6.23e-3, 1.12e-3)
    g_mps2: float = G_MPS2
    J: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "J", np.diag(np.asarray(self.inertia_diag_kgm2, dtype=float)))

    @property
    def hover_thrust_N(self) -> float:
        return self.mass_kg * self.g_mps2


# ---------------------------------------------------------------- rotation helpers (scalar)


def euler_to_rotmat(phi: float, theta: float, psi: float) -> np.ndarray:
    """R = Rz(psi) Ry(theta) Rx(phi), body FRD -> world NED."""
    cf, sf = math.cos(phi), math.sin(phi)
    ct, st = math.cos(theta), math.sin(theta)
    cp, sp = math.cos(psi), math.sin(psi)
    return np.array(
        [
            [cp * ct, cp * st * sf - sp * cf, cp * st * cf + sp * sf],
            [sp * ct, sp * st * sf + cp * cf, sp * st * cf - cp * sf],
            [-st, ct * sf, ct * cf],
        ]
    )


def euler_rates_matrix(phi: float, theta: float) -> np.ndarray:
    """W with e' = W w for ZYX Euler angles (singular at theta = +-90 deg)."""
    cf, sf = math.cos(phi), math.sin(phi)
    ct = math.cos(theta)
    ct = math.copysign(max(abs(ct), 1e-6), ct)
    tt = math.sin(theta) / ct
    return np.array([[1.0, sf * tt, cf * tt], [0.0, cf, -sf], [0.0, sf / ct, cf / ct]])


# ---------------------------------------------------------------- dynamics and Jacobians


def dynamics(x: np.ndarray, u: np.ndarray, body: RigidBody) -> np.ndarray:
    """F(x, u): the nonlinear 12-state equations of motion (see module docstring)."""
    phi, theta, psi = x[6], x[7], x[8]
    w = x[IDX_W]
    R = euler_to_rotmat(phi, theta, psi)
    dx = np.empty(N_X)
    dx[IDX_P] = x[IDX_V]
    dx[IDX_V] = np.array([0.0, 0.0, body.g_mps2]) - (u[0] / body.mass_kg) * R[:, 2]
    dx[IDX_E] = euler_rates_matrix(phi, theta) @ w
    Jd = body.J.diagonal()
    dx[IDX_W] = (u[1:4] - cross3(w, Jd * w)) / Jd
    return dx


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b for two 3-vectors (faster than np.cross for single vectors)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def hover_point(body: RigidBody, p_ned_m: np.ndarray | None = None, yaw_rad: float = 0.0) -> tuple:
    """(x_e, u_e): hover at p_ned_m (default origin) with heading yaw_rad."""
    x_e = np.zeros(N_X)
    if p_ned_m is not None:
        x_e[IDX_P] = p_ned_m
    x_e[8] = yaw_rad
    u_e = np.array([body.hover_thrust_N, 0.0, 0.0, 0.0])
    return x_e, u_e


def numeric_jacobians(
    body: RigidBody, x_e: np.ndarray | None = None, u_e: np.ndarray | None = None, h: float = 1e-6
) -> tuple[np.ndarray, np.ndarray]:
    """A = dF/dx, B = dF/du at (x_e, u_e) (default hover at the origin, yaw 0) by central differences."""
    if x_e is None or u_e is None:
        x_e, u_e = hover_point(body)
    A = np.zeros((N_X, N_X))
    B = np.zeros((N_X, N_U))
    for j in range(N_X):
        d = np.zeros(N_X)
        d[j] = h
        A[:, j] = (dynamics(x_e + d, u_e, body) - dynamics(x_e - d, u_e, body)) / (2 * h)
    for j in range(N_U):
        d = np.zeros(N_U)
        d[j] = h
        B[:, j] = (dynamics(x_e, u_e + d, body) - dynamics(x_e, u_e - d, body)) / (2 * h)
    return A, B


def analytic_jacobians(body: RigidBody) -> tuple[np.ndarray, np.ndarray]:
    """A, B at hover with yaw 0: a_x = -g theta, a_y = +g phi, a_z = -df3/m, e' = w, w' = J^-1 tau."""
    A = np.zeros((N_X, N_X))
    A[IDX_P, IDX_V] = np.eye(3)
    A[3, 7] = -body.g_mps2  # pitch up (nose up) tilts thrust backwards: -x
    A[4, 6] = body.g_mps2  # roll right tilts thrust to +y (east)
    A[IDX_E, IDX_W] = np.eye(3)
    B = np.zeros((N_X, N_U))
    B[5, 0] = -1.0 / body.mass_kg
    B[9:12, 1:4] = np.diag(1.0 / np.asarray(body.inertia_diag_kgm2))
    return A, B


# ---------------------------------------------------------------- measurement models


def output_matrix_pose() -> np.ndarray:
    """C (6 x 12) for y = [p, e]: telemetry position and Euler angles (the default measurement)."""
    C = np.zeros((6, N_X))
    C[0:3, IDX_P] = np.eye(3)
    C[3:6, IDX_E] = np.eye(3)
    return C


def marker_output(x: np.ndarray, markers_body_m: np.ndarray) -> np.ndarray:
    """g(x): world NED positions of body-fixed markers (k, 3) stacked into (3k,) (paper's model)."""
    R = euler_to_rotmat(x[6], x[7], x[8])
    return (x[IDX_P][None, :] + markers_body_m @ R.T).ravel()


def output_matrix_markers(markers_body_m: np.ndarray, x_e: np.ndarray | None = None, h: float = 1e-6) -> np.ndarray:
    """C = dg/dx of the marker model at x_e (default hover at origin), central differences."""
    if x_e is None:
        x_e = np.zeros(N_X)
    m = marker_output(x_e, markers_body_m).size
    C = np.zeros((m, N_X))
    for j in range(N_X):
        d = np.zeros(N_X)
        d[j] = h
        C[:, j] = (marker_output(x_e + d, markers_body_m) - marker_output(x_e - d, markers_body_m)) / (2 * h)
    return C


def controllability_matrix(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """W_c = [B, AB, ..., A^(n-1) B]."""
    blocks = [B]
    for _ in range(A.shape[0] - 1):
        blocks.append(A @ blocks[-1])
    return np.hstack(blocks)


def observability_matrix(A: np.ndarray, C: np.ndarray) -> np.ndarray:
    """W_o = [C; CA; ...; C A^(n-1)]."""
    blocks = [C]
    for _ in range(A.shape[0] - 1):
        blocks.append(blocks[-1] @ A)
    return np.vstack(blocks)


def discretise_zoh(A: np.ndarray, B: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold (Ad, Bd) by the matrix exponential (scipy.linalg.expm)."""
    from scipy.linalg import expm

    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n] = A
    M[:n, n:] = B
    E = expm(M * dt_s)
    return E[:n, :n], E[:n, n:]
