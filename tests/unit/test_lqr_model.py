"""12-state model of paper 001: equations, Jacobians (numeric vs analytic), rank tests."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fleet.controllers.lqr_model import (
    N_X,
    RigidBody,
    analytic_jacobians,
    controllability_matrix,
    dynamics,
    euler_to_rotmat,
    hover_point,
    numeric_jacobians,
    observability_matrix,
    output_matrix_markers,
    output_matrix_pose,
)
from simulator.physics import quaternion as quat

BODY = RigidBody()  # m = 1.3 kg, J = diag(6.23e-3, 6.23e-3, 1.12e-3), g = 9.81


def test_hover_is_an_equilibrium_and_signs_follow_ned_frd() -> None:
    x_e, u_e = hover_point(BODY, np.array([1.0, 2.0, -3.0]), yaw_rad=0.7)
    assert np.allclose(dynamics(x_e, u_e, BODY), 0.0, atol=1e-12)
    x = np.zeros(N_X)
    x[7] = 0.1  # pitch nose-up
    dx = dynamics(x, u_e, BODY)
    assert dx[3] < 0.0 and abs(dx[4]) < 1e-12  # thrust tilts backwards: decelerate north
    dx = dynamics(np.zeros(N_X), u_e + np.array([1.0, 0, 0, 0]), BODY)
    assert dx[5] == pytest.approx(-1.0 / BODY.mass_kg)  # more thrust accelerates up (-z)
    x = np.zeros(N_X)
    x[9:12] = [1.0, 2.0, 3.0]
    dx = dynamics(x, u_e, BODY)
    J = np.diag(BODY.J)
    assert np.allclose(dx[9:12], -np.cross(x[9:12], J * x[9:12]) / J)  # J w' = tau - w x J w


def test_numeric_jacobians_match_analytic() -> None:
    A_num, B_num = numeric_jacobians(BODY)
    A, B = analytic_jacobians(BODY)
    assert np.allclose(A_num, A, atol=1e-6)
    assert np.allclose(B_num, B, atol=1e-6)
    assert A[3, 7] == pytest.approx(-9.81) and A[4, 6] == pytest.approx(9.81)
    assert B[5, 0] == pytest.approx(-1 / 1.3) and B[9, 1] == pytest.approx(1 / 6.23e-3)


def test_linearisation_at_any_yaw_is_a_rotation_of_yaw_zero() -> None:
    """The property the controller's heading-frame gain scheduling relies on."""
    psi = 1.1
    x_e, u_e = hover_point(BODY, yaw_rad=psi)
    A_psi, B_psi = numeric_jacobians(BODY, x_e, u_e)
    A0, B0 = analytic_jacobians(BODY)
    c, s = math.cos(psi), math.sin(psi)
    Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    T = np.eye(N_X)
    T[0:3, 0:3] = Rz
    T[3:6, 3:6] = Rz
    assert np.allclose(A_psi, T @ A0 @ T.T, atol=1e-6)
    assert np.allclose(B_psi, T @ B0, atol=1e-6)
    assert not np.allclose(A_psi, A0, atol=1e-3)


def test_euler_quaternion_rotation_consistent() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        e = rng.uniform([-1.0, -1.2, -3.0], [1.0, 1.2, 3.0])
        q = quat.from_euler_one(*e)
        assert np.linalg.norm(q) == pytest.approx(1.0)
        assert np.allclose(quat.to_euler_one(q), e, atol=1e-9)
        w, x, y, z = q
        R_q = np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
            ]
        )
        assert np.allclose(euler_to_rotmat(*e), R_q, atol=1e-12)


def test_controllable_and_observable() -> None:
    A, B = numeric_jacobians(BODY)
    assert np.linalg.matrix_rank(controllability_matrix(A, B)) == 12
    assert np.linalg.matrix_rank(controllability_matrix(A, B[:, 1:])) < 12  # no thrust: z uncontrollable
    C = output_matrix_pose()
    assert C.shape == (6, 12)
    assert np.linalg.matrix_rank(observability_matrix(A, C)) == 12
    assert np.linalg.matrix_rank(observability_matrix(A, C[:3])) == 10  # position only: yaw, yaw rate lost


def test_marker_output_model_is_observable() -> None:
    """The paper's alternative: world positions of body-fixed markers (two arms' tips)."""
    A, _ = numeric_jacobians(BODY)
    markers = np.array([[0.2, 0.0, 0.0], [0.0, 0.2, 0.0]])
    C = output_matrix_markers(markers)
    assert C.shape == (6, 12)
    assert np.linalg.matrix_rank(observability_matrix(A, C)) == 12
    C1 = output_matrix_markers(markers[:1])  # one marker on the x arm cannot see roll
    assert np.linalg.matrix_rank(observability_matrix(A, C1)) < 12
