"""LeaderWorld: helix in NED, process noise, range-gated sensor, spawn, config errors."""

import math

import numpy as np
import pytest

from simulator.worlds.leader import LeaderConfigError, LeaderWorld, paper_helix_ned


def test_helix_converted_to_ned_and_consistent_derivatives():
    x0 = paper_helix_ned(0.0)
    # paper z-up point (x, y, z) -> NED (y, x, -z)
    x_up = 60 * math.sin(math.pi / 120 * -90) + 135
    y_up = 60 * math.cos(math.pi / 120 * -90) + 128
    np.testing.assert_allclose(x0[:3], [y_up, x_up, -128.0])
    assert x0[5] == pytest.approx(-0.5)  # climbing 0.5 m/s = negative down velocity
    h = 1e-4
    num_v = (paper_helix_ned(10 + h)[:3] - paper_helix_ned(10 - h)[:3]) / (2 * h)
    num_a = (paper_helix_ned(10 + h)[3:6] - paper_helix_ned(10 - h)[3:6]) / (2 * h)
    np.testing.assert_allclose(num_v, paper_helix_ned(10)[3:6], atol=1e-6)
    np.testing.assert_allclose(num_a, paper_helix_ned(10)[6:9], atol=1e-6)


def test_time_offset_and_ned_offset():
    w = LeaderWorld({"kind": "leader", "t0_s": 5.0, "offset_ned_m": [1.0, 2.0, 3.0]}, 2, 0)
    np.testing.assert_allclose(w.nominal(5.0)[:3], paper_helix_ned(0.0)[:3] + [1, 2, 3])
    np.testing.assert_allclose(w.nominal(7.0), paper_helix_ned(2.0) + np.r_[1, 2, 3, np.zeros(6)])
    np.testing.assert_allclose(w.nominal(0.0), paper_helix_ned(-5.0) + np.r_[1, 2, 3, np.zeros(6)])


def test_tracked_noise_bounded_open_noise_grows_none_is_exact():
    pos = np.zeros((1, 3))
    devs = {}
    for mode in ("tracked", "open", "none"):
        w = LeaderWorld({"kind": "leader", "noise_mode": mode}, 1, 7)
        for k in range(1, 3001):
            w.step(k * 0.02, 0.02, pos, pos)
        devs[mode] = np.linalg.norm(w.state - w.nominal(w.t_s))
    assert devs["none"] == 0.0
    assert 0.0 < devs["tracked"] < 5.0
    assert devs["open"] > devs["tracked"]


def test_tracked_deviation_statistics_match_stationary_covariance():
    # many independent leaders (different seeds) after 20 s: position deviation var ~ Lyapunov value
    from scipy.linalg import solve_continuous_lyapunov

    w0 = LeaderWorld({"kind": "leader"}, 1, 0)
    acl = np.block([[np.zeros((3, 3)), np.eye(3), np.zeros((3, 3))],
                    [np.zeros((3, 3)), np.zeros((3, 3)), np.eye(3)],
                    [np.zeros((3, 3)), np.zeros((3, 3)), np.zeros((3, 3))]])
    b = np.vstack([np.zeros((6, 3)), np.eye(3)])
    p_inf = solve_continuous_lyapunov(acl - b @ w0.K, -b @ b.T)
    samples = []
    for s in range(60):
        w = LeaderWorld({"kind": "leader", "path": "hover"}, 1, s)
        for k in range(1, 201):
            w.step(k * 0.1, 0.1, np.zeros((1, 3)), np.zeros((1, 3)))
        samples.append(w.dev[:3])
    var = np.mean(np.array(samples) ** 2)
    assert 0.5 * p_inf[0, 0] < var < 2.0 * p_inf[0, 0]


def test_sensor_range_gate_and_noise():
    w = LeaderWorld({"kind": "leader", "path": "hover", "noise_mode": "none", "R_max_m": 10.0}, 3, 0)
    pos = np.array([[0.0, 0, 0], [9.0, 0, 0], [11.0, 0, 0]])
    rng = np.random.default_rng(0)
    zs = [w.sensors(0.0, pos, pos, rng)["leader"] for _ in range(400)]
    assert all(set(z) == {0, 1} for z in zs)
    err = np.array([z[0] - w.state for z in zs])
    np.testing.assert_allclose(err.var(axis=0), 0.5, rtol=0.25)
    far = np.full((3, 3), 100.0)
    assert w.sensors(0.0, far, far, rng) == {}
    assert set(w.truth()) == {"leader_state", "leader_nominal"}


def test_spawn_seeded_bounded_separated():
    w = LeaderWorld({"kind": "leader"}, 50, 3)
    a = w.spawn(np.random.default_rng(5))
    b = w.spawn(np.random.default_rng(5))
    np.testing.assert_array_equal(a.pos_ned_m, b.pos_ned_m)
    centre = w.nominal(0.0)[:3]
    assert np.all(np.abs(a.pos_ned_m - centre) <= 40.0 + 1e-9)
    d = np.linalg.norm(a.pos_ned_m[:, None] - a.pos_ned_m[None], axis=2) + np.eye(50) * 1e9
    assert d.min() >= 2.0
    assert np.all(np.abs(a.vel_ned_mps) <= 1.0) and np.any(a.vel_ned_mps != 0)


@pytest.mark.parametrize(
    "cfg, key",
    [
        ({"kind": "leader", "R_max": 60}, "world.R_max"),
        ({"kind": "leader", "R_max_m": "far"}, "world.R_max_m"),
        ({"kind": "leader", "R_max_m": -1.0}, "world.R_max_m"),
        ({"kind": "leader", "offset_ned_m": [0, 0]}, "world.offset_ned_m"),
        ({"kind": "leader", "noise_mode": "loud"}, "world.noise_mode"),
        ({"kind": "leader", "q_psd": True}, "world.q_psd"),
    ],
)
def test_config_errors_name_the_key(cfg, key):
    with pytest.raises(LeaderConfigError, match=key.replace(".", r"\.")):
        LeaderWorld(cfg, 1, 0)
