"""Kalman-Consensus Filter: equals a KF with mu = 0, converges on a graph, robust to bad data."""

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter
from scipy.linalg import expm

from fleet.estimators.kcf import KalmanConsensusFilter
from simulator.worlds.leader import A_LEADER, B_LEADER, LeaderWorld, discretise


def test_van_loan_matches_closed_form():
    dt = 0.1
    f, qd = discretise(A_LEADER, B_LEADER, np.eye(3), dt)
    np.testing.assert_allclose(f, expm(A_LEADER * dt))
    # scalar triple integrator driven by white jerk: Qd[q,q] = dt^5/20, Qd[u,u] = dt
    assert qd[0, 0] == pytest.approx(dt**5 / 20)
    assert qd[6, 6] == pytest.approx(dt)
    assert qd[0, 6] == pytest.approx(dt**3 / 6)


def test_mu_zero_single_agent_equals_filterpy_kf():
    dt = 0.02
    rng = np.random.default_rng(0)
    world = LeaderWorld({"kind": "leader"}, 1, 0)
    kcf = KalmanConsensusFilter(q_psd=1.0, r_meas=0.5, mu=0.0)
    ref = KalmanFilter(dim_x=9, dim_z=9)
    ref.F, ref.Q = discretise(A_LEADER, B_LEADER, np.eye(3), dt)
    ref.H, ref.R = np.eye(9), 0.5 * np.eye(9)
    for k in range(300):
        t = k * dt
        world.step(t, dt if k else 0.0, np.zeros((1, 3)), np.zeros((1, 3)))
        z = world.state + rng.normal(0, np.sqrt(0.5), 9)
        if k == 0:
            x = kcf.step(dt, z)
            ref.x = z.reshape(9, 1).copy()
            ref.P = kcf.P
            continue
        x = kcf.step(dt, z, [world.state + 1.0])  # neighbours ignored with mu = 0
        ref.predict()
        ref.update(z)
        np.testing.assert_allclose(x, ref.x.ravel(), atol=1e-9)
        np.testing.assert_allclose(kcf.P, ref.P, atol=1e-9)
    assert np.linalg.norm(x[:3] - world.state[:3]) < 1.0


def _ring_plus_chords(n: int) -> list[list[int]]:
    return [[(i - 1) % n, (i + 1) % n] for i in range(n)]


def test_partial_sensing_connected_graph_all_converge():
    n, dt = 6, 0.04
    rng = np.random.default_rng(1)
    world = LeaderWorld({"kind": "leader"}, n, 2)
    filters = [KalmanConsensusFilter(mu=1.0) for _ in range(n)]
    sensing = {0, 3}  # only two drones ever see the leader
    nbrs = _ring_plus_chords(n)
    err_hist = []
    for k in range(800):
        t = k * dt
        world.step(t, dt if k else 0.0, np.zeros((n, 3)), np.zeros((n, 3)))
        published = [f.x for f in filters]  # what was on the bus from the last tick
        for i, f in enumerate(filters):
            z = world.state + rng.normal(0, np.sqrt(0.5), 9) if i in sensing else None
            f.step(dt, z, [published[j] for j in nbrs[i]])
        err_hist.append(max(np.linalg.norm(f.x[:3] - world.state[:3]) for f in filters))
    assert all(f.initialised for f in filters)
    assert max(err_hist[-100:]) < 3.0  # everyone tracks within a few metres (leader moves ~1.6 m/s)
    non_sensing = [np.linalg.norm(filters[i].x[3:6] - world.state[3:6]) for i in range(n) if i not in sensing]
    assert max(non_sensing) < 1.5


def test_no_neighbours_no_measurement_and_bad_neighbours():
    f = KalmanConsensusFilter()
    assert np.all(np.isnan(f.step(0.02)))  # uninitialised, nothing known
    x0 = np.arange(9.0)
    f.step(0.02, None, [x0])  # initialise from a neighbour
    assert f.initialised
    np.testing.assert_allclose(f.x, x0)
    before = f.x
    bad = [np.full(9, np.nan), np.ones(4), np.r_[np.inf, np.zeros(8)], x0 + 100.0]
    x = f.step(0.0, None, bad, neighbour_ages_s=[0.0, 0.0, 0.0, 5.0])  # all invalid or stale
    np.testing.assert_allclose(x, before)
    assert f.last_n_neighbours == 0
    # prediction only: P grows, estimate follows the model
    p_before = np.trace(f.P)
    f.step(0.5)
    assert np.trace(f.P) > p_before and np.all(np.isfinite(f.x))


def test_consensus_step_never_overshoots_even_with_huge_P():
    f = KalmanConsensusFilter(mu=1.0, p0_diag=1e8, p_max=1e12)
    f.step(0.0, np.zeros(9))
    target = np.full(9, 10.0)
    x = f.step(1.0, None, [target, target, target])
    # x moves toward the neighbour mean but not past it (consensus_cap = 0.5)
    assert np.all(x[:3] <= 10.0 + 1e-9) and np.all(x[:3] > 0.0)
    assert f.last_consensus_gain * 3 * np.linalg.eigvalsh(f.P)[-1] <= 0.5 + 1e-9


def test_kcf_controller_closed_loop_on_point_masses():
    """Controller "kcf" on 5 point masses driven by thrust + attitude (the rigid-body equation)."""
    import fleet.controllers.kcf_flocking  # noqa: F401  (registers "kcf")
    from fleet.control.accel_to_attitude import thrust_attitude_to_accel
    from fleet.controllers.base import REGISTRY, Neighbour, Observation, VehicleInfo, make

    assert "kcf" in REGISTRY
    veh = VehicleInfo(mass_kg=1.3, max_thrust_N=25.652)
    n, dt = 5, 0.02
    world = LeaderWorld({"kind": "leader", "R_max_m": 60.0}, n, 0)
    rng = np.random.default_rng(0)
    sp = world.spawn(rng)
    q, p = sp.pos_ned_m.copy(), sp.vel_ned_mps.copy()
    ctls = [make("kcf", i, n, {"neighbour_max_age_s": 0.5}, veh) for i in range(n)]
    with pytest.raises(ValueError, match="controller.params.k9"):
        make("kcf", 0, n, {"k9": 1.0}, veh)
    blocks = [c.block() for c in ctls]
    assert blocks[0].shape == (9,) and np.all(np.isnan(blocks[0]))
    for k in range(600):
        t = k * dt
        world.step(t, dt if k else 0.0, q, p)
        sens = world.sensors(t, q, p, rng).get("leader", {})
        sens.pop(1, None)  # drone 1 never senses the leader: it relies on consensus
        a = np.zeros((n, 3))
        for i, c in enumerate(ctls):
            obs = Observation(t, i, q[i].copy(), p[i].copy(), np.array([1.0, 0, 0, 0]), np.zeros(3),
                              sensors={"leader": sens[i]} if i in sens else {})
            nb = [Neighbour(j, t - dt, q[j], p[j], blocks[j]) for j in range(n) if j != i]
            setp = c.update(obs, nb)
            assert 0.0 <= setp.thrust_01 <= 1.0
            a[i] = thrust_attitude_to_accel(setp.quat_wxyz, setp.thrust_01 * veh.max_thrust_N, veh.mass_kg)
        blocks = [c.block() for c in ctls]
        p = p + a * dt
        q = q + p * dt
    m = ctls[1].metrics()
    assert m["kcf_initialised"] == 1.0 and m["gamma"] == 1.0
    assert np.linalg.norm(ctls[1].kcf.x[:3] - world.state[:3]) < 3.0
    assert np.max(np.linalg.norm(p - world.state[3:6], axis=1)) < 1.0  # velocity consensus with the leader
    assert "kcf_err_pos_m" in ctls[0].metrics()
