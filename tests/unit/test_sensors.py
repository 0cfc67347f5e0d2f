"""Sensor noise model: zero std is exact, stds are honoured, seeds reproduce."""

from __future__ import annotations

import numpy as np

from simulator.sensors.noise import STD_DEFAULTS, SensorModel, Truth


def truth(k: int) -> Truth:
    q = np.tile([np.cos(0.3), 0.0, np.sin(0.3), 0.0], (k, 1))
    return Truth(np.tile([1.0, 2.0, -3.0], (k, 1)), np.tile([0.1, 0.0, 0.0], (k, 1)), q,
                 np.zeros((k, 3)), np.tile([0.0, 0.0, -9.81], (k, 1)))


def test_zero_std_is_truth():
    t = truth(4)
    m = SensorModel(4, seed=3).measure(np.arange(4), t, np.zeros((4, 6)))
    assert np.array_equal(m.pos_ned_m, t.pos_ned_m) and np.allclose(m.quat_wxyz, t.quat_wxyz)
    assert np.allclose(m.baro_alt_m, 3.0)


def test_noise_statistics_and_unit_quaternions():
    k = 20000
    std = np.tile([0.5, 0.2, 0.01, 0.05, 0.3, 1.0], (k, 1))
    t = truth(k)
    m = SensorModel(k, seed=1).measure(np.arange(k), t, std)
    assert abs(np.std(m.pos_ned_m - t.pos_ned_m) - 0.5) < 0.02
    assert abs(np.std(m.vel_ned_mps - t.vel_ned_mps) - 0.2) < 0.01
    assert abs(np.std(m.omega_body_radps) - 0.05) < 0.003
    assert abs(np.std(m.specific_force_body_mps2 - t.specific_force_body_mps2) - 0.3) < 0.01
    assert abs(np.std(m.baro_alt_m - 3.0) - 1.0) < 0.03
    assert np.allclose(np.linalg.norm(m.quat_wxyz, axis=1), 1.0)
    # angle between true and noisy attitude ~ Maxwell with sigma 0.01: mean 0.01 * sqrt(8/pi)
    dots = np.abs(np.sum(m.quat_wxyz * t.quat_wxyz, axis=1)).clip(0, 1)
    ang = 2 * np.arccos(dots)
    assert abs(ang.mean() - 0.01 * np.sqrt(8 / np.pi)) < 0.001


def test_seeded_reproducible_and_rows():
    std = np.tile(STD_DEFAULTS, (5, 1))
    a = SensorModel(5, seed=9).measure(np.array([1, 3]), truth(2), std)
    b = SensorModel(5, seed=9).measure(np.array([1, 3]), truth(2), std)
    c = SensorModel(5, seed=10).measure(np.array([1, 3]), truth(2), std)
    assert np.array_equal(a.pos_ned_m, b.pos_ned_m) and not np.array_equal(a.pos_ned_m, c.pos_ned_m)
    assert a.pos_ned_m.shape == (2, 3)


def test_perturb_attitude_matches_reference():
    """The compiled attitude perturbation gives the numpy reference's bits (random attitudes, noise
    from tiny to large, the exponential map's Taylor branch at zero noise)."""
    from simulator.sensors.noise import perturb_attitude, perturb_attitude_reference

    rng = np.random.default_rng(11)
    q = rng.normal(size=(30_000, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    rv = rng.normal(size=(30_000, 3)) * rng.choice([0.0, 1e-9, 1e-3, 0.1, 3.0], size=(30_000, 1))
    assert np.array_equal(perturb_attitude(q, rv), perturb_attitude_reference(q, rv))
