"""Quaternion helpers: conventions (wxyz, body FRD -> world NED, ZYX Euler) and round trips."""

import numpy as np
import pytest

from simulator.physics import quaternion as Q

RNG = np.random.default_rng(1)


def random_quats(n: int) -> np.ndarray:
    return Q.normalize(RNG.standard_normal((n, 4)))


def test_identity_and_normalize():
    assert np.array_equal(Q.identity(), [1, 0, 0, 0])
    assert Q.identity(3).shape == (3, 4)
    q = Q.normalize(np.array([[2.0, 0, 0, 0], [0, 0, 0, 0], [1, 1, 1, 1]]))
    np.testing.assert_allclose(q, [[1, 0, 0, 0], [1, 0, 0, 0], [0.5, 0.5, 0.5, 0.5]])


def test_multiply_matches_matrix_product_and_conjugate_inverts():
    a, b = random_quats(50), random_quats(50)
    ra, rb, rab = Q.to_rotation_matrix(a), Q.to_rotation_matrix(b), Q.to_rotation_matrix(Q.multiply(a, b))
    np.testing.assert_allclose(rab, ra @ rb, atol=1e-12)
    np.testing.assert_allclose(Q.canonical(Q.multiply(a, Q.conjugate(a))), Q.identity(50), atol=1e-12)


def test_rotation_matrix_is_orthonormal_and_rotates_like_quaternion():
    q = random_quats(50)
    r = Q.to_rotation_matrix(q)
    np.testing.assert_allclose(r @ np.swapaxes(r, -1, -2), np.broadcast_to(np.eye(3), r.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-12)
    v = RNG.standard_normal((50, 3))
    np.testing.assert_allclose(Q.rotate_body_to_world(q, v), np.einsum("nij,nj->ni", r, v), atol=1e-12)
    np.testing.assert_allclose(Q.rotate_world_to_body(q, Q.rotate_body_to_world(q, v)), v, atol=1e-12)


def test_from_rotation_matrix_round_trip_including_180_deg():
    q = Q.canonical(random_quats(200))
    q[0] = [0.0, 1.0, 0.0, 0.0]  # 180 deg about x: trace = -1 branch
    q[1] = [0.0, 0.0, 0.0, 1.0]
    np.testing.assert_allclose(Q.from_rotation_matrix(Q.to_rotation_matrix(q)), q, atol=1e-12)


def test_euler_conventions_frd_ned():
    # yaw 90 deg: body forward points east
    q = Q.from_euler(0.0, 0.0, np.pi / 2)
    np.testing.assert_allclose(Q.rotate_body_to_world(q, [1, 0, 0]), [0, 1, 0], atol=1e-12)
    # pitch up 30 deg: nose up = forward axis gets a negative (up) z component in NED
    q = Q.from_euler(0.0, np.radians(30), 0.0)
    np.testing.assert_allclose(
        Q.rotate_body_to_world(q, [1, 0, 0]), [np.cos(np.radians(30)), 0, -0.5], atol=1e-12
    )
    # roll right 30 deg: right wing goes down (+z)
    q = Q.from_euler(np.radians(30), 0.0, 0.0)
    np.testing.assert_allclose(
        Q.rotate_body_to_world(q, [0, 1, 0]), [0, np.cos(np.radians(30)), 0.5], atol=1e-12
    )


def test_euler_round_trip_and_yaw():
    rpy = np.stack([RNG.uniform(-3, 3, 300), RNG.uniform(-1.5, 1.5, 300), RNG.uniform(-3, 3, 300)], axis=1)
    q = Q.from_euler(rpy[:, 0], rpy[:, 1], rpy[:, 2])
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(Q.to_euler(q), rpy, atol=1e-9)
    np.testing.assert_allclose(Q.yaw(q), rpy[:, 2], atol=1e-9)
    np.testing.assert_allclose(Q.yaw(Q.from_yaw(rpy[:, 2])), rpy[:, 2], atol=1e-12)


def test_rotvec_exp_log_and_axis_angle():
    rv = RNG.standard_normal((100, 3))
    rv *= (RNG.uniform(0, np.pi - 1e-3, 100) / np.linalg.norm(rv, axis=1))[:, None]
    rv[0] = [1e-12, 0, 0]
    np.testing.assert_allclose(Q.to_rotvec(Q.from_rotvec(rv)), rv, atol=1e-9)
    axis, angle = Q.to_axis_angle(Q.from_rotvec(rv))
    np.testing.assert_allclose(axis[1:] * angle[1:, None], rv[1:], atol=1e-9)
    q = Q.from_rotvec([0, 0, np.pi / 2])
    np.testing.assert_allclose(q, [np.sqrt(0.5), 0, 0, np.sqrt(0.5)], atol=1e-12)


def test_error_is_body_frame_and_shortest():
    q = random_quats(100)
    delta = Q.from_rotvec(RNG.uniform(-0.5, 0.5, (100, 3)))
    q_sp = Q.multiply(q, delta)  # setpoint = current rotated by delta in the body frame
    np.testing.assert_allclose(Q.error(q, q_sp), Q.canonical(delta), atol=1e-12)
    np.testing.assert_allclose(Q.error(q, -q_sp), Q.canonical(delta), atol=1e-12)  # sign-invariant
    np.testing.assert_allclose(
        Q.angle_between(q, q_sp), np.linalg.norm(Q.to_rotvec(delta), axis=1), atol=1e-7
    )


@pytest.mark.parametrize("tilt_deg", [0.0, 20.0, 90.0, 180.0])
def test_tilt(tilt_deg):
    q = Q.from_euler(np.radians(tilt_deg), 0.0, 1.0)
    assert Q.tilt_rad(q) == pytest.approx(np.radians(tilt_deg), abs=1e-7)


def _scipy(q_wxyz: np.ndarray):
    from scipy.spatial.transform import Rotation

    return Rotation.from_quat(np.roll(q_wxyz, -1, axis=-1))  # scipy is scalar-last (xyzw)


def test_agrees_with_scipy_rotation():
    """Every conversion against scipy.spatial.transform.Rotation (an independent implementation)."""
    q = random_quats(200)
    r = _scipy(q)
    np.testing.assert_allclose(Q.to_rotation_matrix(q), r.as_matrix(), atol=1e-12)
    p = random_quats(200)
    qp_scipy = np.roll((r * _scipy(p)).as_quat(), 1, axis=-1)
    np.testing.assert_allclose(Q.canonical(Q.multiply(q, p)), Q.canonical(qp_scipy), atol=1e-12)
    v = RNG.standard_normal((200, 3))
    np.testing.assert_allclose(Q.rotate_body_to_world(q, v), r.apply(v), atol=1e-12)
    np.testing.assert_allclose(Q.rotate_world_to_body(q, v), r.inv().apply(v), atol=1e-12)
    np.testing.assert_allclose(Q.to_rotvec(q), r.as_rotvec(), atol=1e-9)
    rv = RNG.uniform(-3.0, 3.0, (200, 3))
    np.testing.assert_allclose(Q.canonical(Q.from_rotvec(rv)),
                               Q.canonical(np.roll(type(r).from_rotvec(rv).as_quat(), 1, axis=-1)), atol=1e-12)
    # ZYX Euler [roll, pitch, yaw] = scipy's intrinsic "ZYX" angles reversed
    np.testing.assert_allclose(Q.to_euler(q), r.as_euler("ZYX")[:, ::-1], atol=1e-9)
    e = Q.to_euler(q)
    np.testing.assert_allclose(Q.canonical(Q.from_euler(e[:, 0], e[:, 1], e[:, 2])), Q.canonical(q), atol=1e-9)
    np.testing.assert_allclose(Q.from_rotation_matrix(r.as_matrix()), Q.canonical(q), atol=1e-12)


def test_scalar_fast_paths_equal_the_vectorised_ones():
    e = RNG.uniform([-3.0, -1.5, -3.1], [3.0, 1.5, 3.1], (100, 3))
    q = Q.from_euler(e[:, 0], e[:, 1], e[:, 2])
    for k in range(100):
        np.testing.assert_allclose(Q.from_euler_one(*e[k]), q[k], atol=1e-15)
        np.testing.assert_allclose(Q.to_euler_one(3.0 * q[k]), Q.to_euler(Q.normalize(q[k])), atol=1e-12)
    a = np.concatenate([RNG.uniform(-20.0, 20.0, 200), [np.pi, -np.pi, 0.0, 3 * np.pi]])
    w = Q.wrap_pi(a)
    assert np.all((w > -np.pi) & (w <= np.pi))
    np.testing.assert_allclose(np.cos(w), np.cos(a), atol=1e-12)
    np.testing.assert_allclose(np.sin(w), np.sin(a), atol=1e-12)
    assert Q.wrap_pi(-np.pi) == np.pi and Q.wrap_pi_one(-np.pi) == np.pi
    assert [Q.wrap_pi_one(float(x)) for x in a] == w.tolist()
