"""accel_to_attitude: hover, tilt direction, limits, round trip through the rigid-body equation."""

import math

import numpy as np
import pytest

from fleet.control.accel_to_attitude import (
    accel_to_attitude,
    quat_wxyz_to_euler_zyx,
    quat_wxyz_to_rotmat,
    thrust_attitude_to_accel,
)

M, TMAX, G = 1.3, 25.652, 9.81


def test_hover_is_level_with_weight_thrust():
    c = accel_to_attitude(np.zeros(3), 0.0, M, TMAX)
    np.testing.assert_allclose(c.quat_wxyz, [1, 0, 0, 0], atol=1e-12)
    assert c.thrust_N == pytest.approx(M * G)
    assert c.thrust_01 == pytest.approx(M * G / TMAX)
    assert not c.saturated


def test_north_accel_pitches_nose_down_east_accel_rolls_right():
    c = accel_to_attitude(np.array([2.0, 0, 0]), 0.0, M, TMAX)
    assert c.pitch_rad < 0 and abs(c.roll_rad) < 1e-12
    assert c.pitch_rad == pytest.approx(-math.atan2(2.0, G))
    # body x (nose) points north and down
    nose = quat_wxyz_to_rotmat(c.quat_wxyz) @ [1, 0, 0]
    assert nose[0] > 0 and nose[2] > 0
    c = accel_to_attitude(np.array([0, 2.0, 0]), 0.0, M, TMAX)
    assert c.roll_rad > 0 and abs(c.pitch_rad) < 1e-12
    # with yaw = 90 deg (nose east), north accel is a roll to the left
    c = accel_to_attitude(np.array([2.0, 0, 0]), math.pi / 2, M, TMAX)
    assert c.roll_rad < 0 and abs(c.pitch_rad) < 1e-9


def test_round_trip_reproduces_u_vectorised():
    rng = np.random.default_rng(3)
    u = rng.uniform(-4, 4, size=(200, 3))
    yaw = rng.uniform(-math.pi, math.pi, size=200)
    c = accel_to_attitude(u, yaw, M, TMAX, max_tilt_rad=math.radians(60))
    assert c.quat_wxyz.shape == (200, 4) and c.thrust_01.shape == (200,)
    assert not np.any(c.saturated)
    np.testing.assert_allclose(thrust_attitude_to_accel(c.quat_wxyz, c.thrust_N, M), u, atol=1e-9)
    np.testing.assert_allclose(quat_wxyz_to_euler_zyx(c.quat_wxyz)[:, 2], yaw, atol=1e-9)
    np.testing.assert_allclose(c.thrust_N, M * np.linalg.norm(u - [0, 0, G], axis=1))
    # single vector and batch agree
    c1 = accel_to_attitude(u[7], yaw[7], M, TMAX, max_tilt_rad=math.radians(60))
    np.testing.assert_allclose(c1.quat_wxyz, c.quat_wxyz[7])


def test_body_z_is_along_minus_the_thrust_vector_and_yaw_is_kept():
    """Against an independent rotation implementation (scipy): body z = -(u - g e_down)/|..| in NED."""
    from scipy.spatial.transform import Rotation

    u = np.array([[1.0, -2.0, 0.5], [0.0, 0.0, 0.0], [-3.0, 1.0, -2.0]])
    yaw = np.array([0.3, -1.2, 2.5])
    c = accel_to_attitude(u, yaw, M, TMAX, max_tilt_rad=math.radians(80))
    r = Rotation.from_quat(np.roll(c.quat_wxyz, -1, axis=1))
    f = u - np.array([0.0, 0.0, 9.81])
    np.testing.assert_allclose(r.apply([0.0, 0.0, 1.0]), -f / np.linalg.norm(f, axis=1, keepdims=True), atol=1e-9)
    # heading: the body x axis projected on the horizontal plane points along yaw
    x_b = r.apply([1.0, 0.0, 0.0])
    np.testing.assert_allclose(np.arctan2(x_b[:, 1], x_b[:, 0]), yaw, atol=1e-9)


def test_tilt_limit_keeps_vertical_and_scales_horizontal():
    tilt = math.radians(30)
    u = np.array([20.0, 10.0, -1.0])
    c = accel_to_attitude(u, 0.0, M, TMAX, max_tilt_rad=tilt)
    lim = c.accel_limited_ned_mps2
    assert c.saturated
    assert lim[2] == pytest.approx(-1.0)  # vertical kept
    assert lim[0] * u[1] - lim[1] * u[0] == pytest.approx(0.0, abs=1e-9)  # direction kept
    assert np.dot(lim[:2], u[:2]) > 0
    tilt_real = math.acos(quat_wxyz_to_rotmat(c.quat_wxyz)[2, 2])
    assert tilt_real == pytest.approx(tilt, abs=1e-9)
    np.testing.assert_allclose(thrust_attitude_to_accel(c.quat_wxyz, c.thrust_N, M), lim, atol=1e-9)


def test_thrust_limits():
    # climb demand beyond max thrust: vertical clipped to Tmax/m, horizontal squeezed to zero
    c = accel_to_attitude(np.array([3.0, 0, -30.0]), 0.0, M, TMAX)
    assert c.thrust_N == pytest.approx(TMAX) and c.thrust_01 == pytest.approx(1.0)
    assert c.accel_limited_ned_mps2[2] == pytest.approx(G - TMAX / M)
    assert c.accel_limited_ned_mps2[0] == pytest.approx(0.0)
    # max thrust with tilt room: total thrust stays <= Tmax
    c = accel_to_attitude(np.array([15.0, 0, -5.0]), 0.0, M, TMAX, max_tilt_rad=math.radians(80))
    assert c.thrust_N <= TMAX + 1e-9 and c.saturated
    # push-down demand beyond free fall: vertical held at min thrust, tilt within the limit
    c = accel_to_attitude(np.array([2.0, 0, 15.0]), 0.0, M, TMAX, min_thrust_N=1.0)
    assert c.accel_limited_ned_mps2[2] == pytest.approx(G - 1.0 / M) and c.saturated
    assert c.thrust_N >= 1.0
    assert abs(c.pitch_rad) <= math.radians(45) + 1e-12
    c = accel_to_attitude(np.array([2.0, 0, 15.0]), 0.0, M, TMAX)  # min thrust 0: level, no thrust
    assert c.thrust_N == pytest.approx(0.0)
    np.testing.assert_allclose(c.quat_wxyz, [1, 0, 0, 0], atol=1e-12)


def test_bad_input():
    with pytest.raises(ValueError):
        accel_to_attitude(np.zeros(2), 0.0, M, TMAX)
    with pytest.raises(ValueError):
        accel_to_attitude(np.zeros(3), 0.0, M, TMAX, max_tilt_rad=2.0)
    c = accel_to_attitude(np.array([np.nan, 0, 0]), 0.0, M, TMAX)
    assert np.all(np.isfinite(c.quat_wxyz)) and c.thrust_N == pytest.approx(M * G)


def test_single_drone_fast_path_equals_vectorised_path():
    import numpy as np

    from fleet.control.accel_to_attitude import accel_to_attitude

    rng = np.random.default_rng(5)
    u = rng.normal(0.0, 8.0, (300, 3))
    u[::7, 2] = 30.0  # free fall demanded: thrust floor
    u[::11] = np.nan
    yaw = rng.uniform(-3, 3, 300)
    vec = accel_to_attitude(u, yaw, 1.3, 25.6, min_thrust_N=1.0)
    for k in range(300):
        one = accel_to_attitude(u[k], float(yaw[k]), 1.3, 25.6, min_thrust_N=1.0)
        np.testing.assert_allclose(one.quat_wxyz, vec.quat_wxyz[k], atol=1e-12)
        np.testing.assert_allclose(one.thrust_N, vec.thrust_N[k], rtol=1e-12)
        np.testing.assert_allclose(one.accel_limited_ned_mps2, vec.accel_limited_ned_mps2[k], atol=1e-12)
        assert bool(one.saturated) == bool(vec.saturated[k])
