"""Flocking law: term-by-term values, vectorisation, variant, and a short consensus run."""

import numpy as np
import pytest

from fleet.controllers.flocking import FlockingParams, flocking_accel, flocking_accel_all, flocking_terms, phi

PRM = FlockingParams()


def test_phi_shape():
    assert phi(60.0, 0.5, 1.0, 60.0) == pytest.approx(0.0)
    assert phi(61.0, 0.5, 1.0, 60.0) == 0.0
    assert phi(0.0, 0.5, 1.0, 60.0) == pytest.approx((1 - 1 / 3601) / 0.5)
    r = np.linspace(0, 60, 50)
    assert np.all(np.diff(phi(r, 0.5, 1.0, 60.0)) < 0)


def test_two_agents_terms_by_hand():
    qi, pi = np.zeros(3), np.zeros(3)
    qj, pj = np.array([[20.0, 0, 0]]), np.array([[1.0, 2.0, 0]])
    ua, ub, ug = flocking_terms(qi[None], pi[None], qj[None], pj[None], None, None, None, None, None, PRM)
    r = 20.0
    exp_a = PRM.k1 * phi(r, PRM.alpha, PRM.beta, PRM.d_max_m) * pj[0]
    exp_b = PRM.k2 * (PRM.sigma1 / (2 * r * r) * (1.0 * 20.0) * qj[0] + PRM.sigma2 / (2 * r) * (r - 15.0) * qj[0])
    np.testing.assert_allclose(ua[0], exp_a)
    np.testing.assert_allclose(ub[0], exp_b)
    np.testing.assert_allclose(ug[0], 0.0)
    # closer than R0: repulsion
    _, ub, _ = flocking_terms(qi[None], pi[None], np.array([[[5.0, 0, 0]]]), np.zeros((1, 1, 3)),
                              None, None, None, None, None, PRM)
    assert ub[0, 0] < 0
    # beyond d_max: nothing
    u = flocking_accel(qi, pi, np.array([[70.0, 0, 0]]), np.array([[5.0, 0, 0]]), None, None, None, None, PRM)
    np.testing.assert_allclose(u, 0.0)


def test_leader_term_gamma_and_limit():
    q, p = np.array([10.0, 0, 0]), np.array([0.0, 1.0, 0])
    lq, lp, lu = np.zeros(3), np.zeros(3), np.array([0.0, 0, 0.1])
    u = flocking_accel(q, p, np.zeros((0, 3)), np.zeros((0, 3)), lq, lp, lu, 1.0, PRM)
    np.testing.assert_allclose(u, lu - 0.75 * q - 0.75 * p)
    u0 = flocking_accel(q, p, np.zeros((0, 3)), np.zeros((0, 3)), lq, lp, lu, 0.0, PRM)
    np.testing.assert_allclose(u0, 0.0)
    far = flocking_accel(np.array([1000.0, 0, 0]), p, np.zeros((0, 3)), np.zeros((0, 3)), lq, lp, lu, 1.0, PRM)
    assert np.linalg.norm(far) == pytest.approx(10.0)  # a_max
    nan = flocking_accel(q, p, np.zeros((0, 3)), np.zeros((0, 3)), np.full(3, np.nan), lp, lu, 1.0, PRM)
    np.testing.assert_allclose(nan, 0.0)  # no estimate -> no leader term


def test_all_pairs_equals_per_agent_and_nan_neighbours_ignored():
    rng = np.random.default_rng(0)
    q, p = rng.uniform(-30, 30, (7, 3)), rng.uniform(-2, 2, (7, 3))
    lq, lp, lu = np.zeros(3), np.ones(3), np.zeros(3)
    prm = FlockingParams(a_max_mps2=0.0)
    u_all = flocking_accel_all(q, p, lq, lp, lu, np.ones(7), prm)
    for i in range(7):
        others = [j for j in range(7) if j != i]
        qj = np.vstack([q[others], np.full((1, 3), np.nan)])  # a NaN neighbour is skipped
        pj = np.vstack([p[others], np.zeros((1, 3))])
        np.testing.assert_allclose(flocking_accel(q[i], p[i], qj, pj, lq, lp, lu, 1.0, prm), u_all[i], atol=1e-12)


def test_near_variant_drops_far_springs():
    qi, pi = np.zeros((1, 3)), np.zeros((1, 3))
    qj, pj = np.array([[[40.0, 0, 0]]]), np.zeros((1, 1, 3))
    _, ub_paper, _ = flocking_terms(qi, pi, qj, pj, None, None, None, None, None, PRM)
    _, ub_near, _ = flocking_terms(qi, pi, qj, pj, None, None, None, None, None, FlockingParams(potential="near"))
    assert ub_paper[0, 0] > 0 and ub_near[0, 0] == 0.0
    with pytest.raises(ValueError):
        FlockingParams(potential="far")


def test_short_double_integrator_run_reaches_velocity_consensus():
    # 12 agents, paper gains, ideal knowledge of a leader moving at constant velocity
    rng = np.random.default_rng(4)
    n, dt = 12, 0.005
    q = rng.uniform(-25, 25, (n, 3))
    p = rng.uniform(-1, 1, (n, 3))
    lv = np.array([1.0, -0.5, -0.5])
    d_min = np.inf
    for k in range(int(15.0 / dt)):
        lq = lv * k * dt
        gamma = (np.linalg.norm(q - lq, axis=1) <= PRM.R_max_m).astype(float)
        u = flocking_accel_all(q, p, lq, lv, np.zeros(3), gamma, PRM)
        p = p + u * dt
        q = q + p * dt
        if k % 20 == 0:
            d = np.linalg.norm(q[:, None] - q[None], axis=2) + np.eye(n) * 1e9
            d_min = min(d_min, d.min())
    assert np.max(np.linalg.norm(p - lv, axis=1)) < 0.5
    assert d_min > 0.5
