"""Wind / torque disturbance model: seeded, stationary OU statistics, config validation."""

import math

import numpy as np
import pytest

from simulator.physics.wind import Wind, WindConfig


def test_same_seed_same_disturbance_and_off_by_default():
    cfg = WindConfig(mean_ned_mps=(2.0, 0.0, 0.0), gust_std_mps=0.5, torque_std_Nm=1e-3)
    a, b, c = Wind(cfg, 5, seed=1), Wind(cfg, 5, seed=1), Wind(cfg, 5, seed=2)
    for _ in range(100):
        for w in (a, b, c):
            w.step(0.002)
    np.testing.assert_array_equal(a.wind_ned_mps, b.wind_ned_mps)
    np.testing.assert_array_equal(a.torque_body_Nm, b.torque_body_Nm)
    assert not np.allclose(a.wind_ned_mps, c.wind_ned_mps)
    quiet = Wind(WindConfig(), 3)
    quiet.step(0.002)
    assert not quiet.wind_ned_mps.any() and not quiet.torque_body_Nm.any()


def test_ou_statistics_match_config():
    cfg = WindConfig(
        mean_ned_mps=(1.0, -2.0, 0.0),
        gust_std_mps=(0.8, 0.8, 0.2),
        gust_tau_s=1.0,
        torque_mean_Nm=(0.0, 0.0, 1e-3),
        torque_std_Nm=(2e-3, 2e-3, 5e-4),
        torque_tau_s=0.5,
    )
    n = 4000
    w = Wind(cfg, n, seed=3)
    w0 = w.gust_ned_mps.copy()
    t0 = w.torque_gust_Nm.copy()
    for _ in range(50):  # 0.5 s in 10 ms steps
        w.step(0.01)
    np.testing.assert_allclose(w.wind_ned_mps.mean(axis=0), cfg.mean_ned_mps, atol=0.05)
    np.testing.assert_allclose(w.wind_ned_mps.std(axis=0), cfg.gust_std_mps, rtol=0.05)
    np.testing.assert_allclose(w.torque_body_Nm.std(axis=0), cfg.torque_std_Nm, rtol=0.05)
    # correlation after 0.5 s: exp(-0.5 / tau)
    corr_w = np.mean(w0[:, 0] * w.gust_ned_mps[:, 0]) / 0.8**2
    corr_t = np.mean(t0[:, 0] * w.torque_gust_Nm[:, 0]) / 2e-3**2
    assert corr_w == pytest.approx(math.exp(-0.5), abs=0.05)
    assert corr_t == pytest.approx(math.exp(-1.0), abs=0.05)


def test_reset_redraws_only_masked():
    w = Wind(WindConfig(gust_std_mps=1.0), 4, seed=0)
    before = w.wind_ned_mps.copy()
    w.reset(np.array([True, False, False, False]))
    assert not np.allclose(w.wind_ned_mps[0], before[0])
    np.testing.assert_array_equal(w.wind_ned_mps[1:], before[1:])


def test_config_validation_names_key():
    with pytest.raises(ValueError, match="gust_std_mps"):
        WindConfig(gust_std_mps=-1.0)
    with pytest.raises(ValueError, match="torque_tau_s"):
        WindConfig(torque_tau_s=0.0)
    with pytest.raises(ValueError, match="gust_sdt_mps"):
        WindConfig.from_dict({"gust_sdt_mps": 1.0})
    assert WindConfig.from_dict({"mean_ned_mps": [1, 2, 3]}).mean_ned_mps == (1.0, 2.0, 3.0)
