"""Mixer: allocation signs (FRD, PX4 rotor order), exact round trip, saturation priorities."""

import numpy as np
import pytest

from simulator.physics.airframe import Airframe
from simulator.physics.mixer import Mixer

RNG = np.random.default_rng(2)


@pytest.fixture(params=["x", "+"])
def mixer(request):
    return Mixer(Airframe(layout=request.param))


def test_round_trip_unsaturated(mixer):
    af = mixer.airframe
    n = 500
    thrust = RNG.uniform(0.3, 0.7, n) * af.max_thrust_N
    torque = RNG.uniform(-1, 1, (n, 3)) * [0.3, 0.3, 0.02]
    cmd = mixer.wrench_to_rotor_cmd(thrust, torque)
    assert not mixer.last_saturated.any()
    t2, tau2 = mixer.rotor_to_wrench(cmd)
    np.testing.assert_allclose(t2, thrust, rtol=1e-12)
    np.testing.assert_allclose(tau2, torque, atol=1e-12)


def test_hover_is_uniform(mixer):
    af = mixer.airframe
    cmd = mixer.wrench_to_rotor_cmd(np.array([af.weight_N]), np.zeros((1, 3)))
    np.testing.assert_allclose(cmd, af.hover_omega_radps, rtol=1e-12)


def test_torque_signs_x_layout():
    m = Mixer(Airframe(layout="x"))  # 0 FR ccw, 1 RL ccw, 2 FL cw, 3 RR cw
    hov = m.airframe.weight_N
    roll = m.wrench_to_rotor_cmd(hov, [0.1, 0, 0])
    assert roll[1] > roll[0] and roll[2] > roll[3]  # positive roll (right down): left rotors faster
    pitch = m.wrench_to_rotor_cmd(hov, [0, 0.1, 0])
    assert pitch[0] > pitch[1] and pitch[2] > pitch[3]  # nose up: front rotors faster
    yaw = m.wrench_to_rotor_cmd(hov, [0, 0, 0.01])
    assert yaw[0] > yaw[2] and yaw[1] > yaw[3]  # yaw right (clockwise from above): CCW rotors faster


def test_torque_signs_plus_layout():
    m = Mixer(Airframe(layout="+"))  # 0 right, 1 left, 2 front, 3 back
    hov = m.airframe.weight_N
    roll = m.wrench_to_rotor_cmd(hov, [0.1, 0, 0])
    assert roll[1] > roll[0] and roll[2] == pytest.approx(roll[3])
    pitch = m.wrench_to_rotor_cmd(hov, [0, 0.1, 0])
    assert pitch[2] > pitch[3] and pitch[0] == pytest.approx(pitch[1])


def test_saturation_drops_yaw_first(mixer):
    af = mixer.airframe
    thrust, tau = np.array([af.weight_N]), np.array([[0.2, -0.1, 5.0]])  # impossible yaw
    cmd = mixer.wrench_to_rotor_cmd(thrust, tau)
    assert mixer.last_saturated.all()
    assert np.all(cmd >= af.omega_min_radps - 1e-9) and np.all(cmd <= af.omega_max_radps + 1e-9)
    t2, tau2 = mixer.rotor_to_wrench(cmd)
    np.testing.assert_allclose(t2, thrust, rtol=1e-9)
    np.testing.assert_allclose(tau2[:, :2], tau[:, :2], atol=1e-9)
    assert 0 < tau2[0, 2] < 5.0  # as much yaw as fits, same sign


def test_saturation_keeps_roll_pitch_over_thrust(mixer):
    af = mixer.airframe
    thrust, tau = np.array([0.98 * af.max_thrust_N]), np.array([[0.5, 0.0, 0.0]])
    cmd = mixer.wrench_to_rotor_cmd(thrust, tau)
    t2, tau2 = mixer.rotor_to_wrench(cmd)
    np.testing.assert_allclose(tau2[0], [0.5, 0.0, 0.0], atol=1e-9)
    assert t2[0] < thrust[0]


def test_saturation_scales_impossible_roll_pitch_keeping_direction(mixer):
    af = mixer.airframe
    tau = np.array([[30.0, -20.0, 0.0]])
    cmd = mixer.wrench_to_rotor_cmd(np.array([af.weight_N]), tau)
    _, tau2 = mixer.rotor_to_wrench(cmd)
    assert np.all(cmd >= af.omega_min_radps - 1e-9) and np.all(cmd <= af.omega_max_radps + 1e-9)
    assert tau2[0, 0] * tau[0, 1] - tau2[0, 1] * tau[0, 0] == pytest.approx(0.0, abs=1e-9)
    assert np.dot(tau2[0, :2], tau[0, :2]) > 0
    assert cmd.max() == pytest.approx(af.omega_max_radps) and cmd.min() == pytest.approx(af.omega_min_radps)


def test_zero_thrust_gives_idle(mixer):
    cmd = mixer.wrench_to_rotor_cmd(np.zeros(3), np.zeros((3, 3)))
    np.testing.assert_allclose(cmd, mixer.airframe.omega_min_radps)


def test_compiled_mixer_matches_numpy_mixer():
    from simulator.physics.airframe import default_airframe
    from simulator.physics.mixer import Mixer

    m = Mixer(default_airframe())
    rng = np.random.default_rng(3)
    thrust = rng.uniform(-5, 40, 500)
    torque = rng.normal(0, 1.0, (500, 3))
    np.testing.assert_allclose(m.wrench_to_rotor_cmd_fast(thrust, torque), m.wrench_to_rotor_cmd(thrust, torque),
                               rtol=1e-12, atol=1e-9)


def test_scalar_kernel_equals_reference_kernel(mixer):
    """The scalar-locals mixer kernel (the autopilot's hot path) is bit-identical to the first
    compiled version with per-drone temporaries, saturated or not, NaN included."""
    from simulator.physics.mixer import _mix_kernel, _mix_kernel_reference

    rng = np.random.default_rng(3)
    n = 4000
    thrust = rng.uniform(-5, 2.5 * mixer.airframe.max_thrust_N, n)
    torque = rng.normal(0, 1, (n, 3)) * rng.choice([0.01, 0.3, 5.0], (n, 1))
    torque[:10] = 0.0
    torque[10, 1] = np.nan
    thrust[11] = np.nan
    args = (mixer.allocation_inv, mixer.omega_min_radps**2, mixer.omega_max_radps**2)
    a, b = np.empty((n, 4)), np.empty((n, 4))
    _mix_kernel(thrust, torque, *args, a)
    _mix_kernel_reference(thrust, torque, *args, b)
    np.testing.assert_array_equal(a, b)
