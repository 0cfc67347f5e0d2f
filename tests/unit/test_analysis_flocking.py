"""gcs.analysis.flocking: pure functions on synthetic data."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gcs.analysis import flocking as fl


def test_consensus_time_first_time_error_stays_below_tol() -> None:
    t = np.arange(0.0, 10.0, 0.1)
    err = np.where(t < 3.0, 2.0, 0.1)
    err[40] = 0.7  # a late excursion at t = 4.0 s resets the clock
    assert fl.consensus_time(t, err) == pytest.approx(4.1)
    assert fl.consensus_time(t, err, t0=1.0) == pytest.approx(3.1)


def test_consensus_time_none_when_final_sample_above_tol() -> None:
    t = np.arange(0.0, 5.0, 0.1)
    assert fl.consensus_time(t, np.full(t.shape, 0.6)) is None
    assert fl.consensus_time(t, np.full(t.shape, 0.1)) == pytest.approx(0.0)
    assert fl.consensus_time(np.array([]), np.array([])) is None


def _path_laplacian_lambda2(n: int) -> float:
    return 2.0 - 2.0 * math.cos(math.pi / n)


@pytest.mark.parametrize("n", [2, 3, 5, 8])
def test_lambda2_path_graph(n: int) -> None:
    a = np.zeros((n, n))
    for i in range(n - 1):
        a[i, i + 1] = a[i + 1, i] = 1.0
    assert fl.algebraic_connectivity(a) == pytest.approx(_path_laplacian_lambda2(n))


@pytest.mark.parametrize("n", [2, 4, 7])
def test_lambda2_complete_graph_is_n(n: int) -> None:
    a = np.ones((n, n)) - np.eye(n)
    assert fl.algebraic_connectivity(a) == pytest.approx(float(n))


def test_lambda2_disconnected_is_zero_and_proximity_graph() -> None:
    pos = np.array([[0.0, 0, 0], [10.0, 0, 0], [100.0, 0, 0]])
    assert fl.algebraic_connectivity(fl.adjacency(pos, 60.0)) == pytest.approx(0.0, abs=1e-12)
    line = np.array([[0.0, 0, 0], [50.0, 0, 0], [100.0, 0, 0]])  # path graph with d_max = 60
    assert fl.lambda2_series(line[None], 60.0)[0] == pytest.approx(1.0)


def test_order_is_one_for_aligned_velocities_and_minus_one_for_opposed() -> None:
    rng = np.random.default_rng(0)
    pos = rng.uniform(-10, 10, (6, 3))
    vel = np.tile([1.0, 2.0, -0.5], (6, 1)) * rng.uniform(0.5, 2.0, (6, 1))
    assert fl.order_parameter(pos, vel) == pytest.approx(1.0)
    assert fl.order_parameter(pos[:2], np.array([[1.0, 0, 0], [-1.0, 0, 0]])) == pytest.approx(-1.0)
    assert math.isnan(fl.order_parameter(pos[:1], vel[:1]))


def test_distances_and_flocking_metrics_on_a_converging_flock() -> None:
    t = np.arange(0.0, 20.0, 0.1)
    k, n = t.size, 4
    leader = np.zeros((k, 9))
    leader[:, 3] = 2.0  # leader flies north at 2 m/s
    leader[:, 0] = 2.0 * t
    offsets = np.array([[0.0, 0, 0], [15.0, 0, 0], [0.0, 15.0, 0], [15.0, 15.0, 0]])
    pos = leader[:, None, :3] + offsets[None]
    decay = np.exp(-t / 2.0)[:, None, None]
    vel = leader[:, None, 3:6] + decay * np.array([1.0, -1.0, 0.5])[None, None, :] * np.arange(1, n + 1)[None, :, None]
    q_hat = leader[:, None, :3] + 0.2
    m = fl.flocking_metrics(t, pos, vel, leader, np.repeat(q_hat, n, axis=1), d_max=60.0, t0=0.0)
    err_max = np.linalg.norm(vel - leader[:, None, 3:6], axis=-1).max(axis=1)
    expect = t[np.flatnonzero(err_max >= 0.5)[-1] + 1]
    assert m["consensus_time_s"] == pytest.approx(expect, abs=1e-6)
    assert m["min_distance_sampled_m"] == pytest.approx(15.0)
    assert m["mean_nn_distance_m"] == pytest.approx(15.0)
    assert m["algebraic_connectivity_min"] == pytest.approx(4.0)  # complete graph of 4
    assert m["kcf_error_final_m"] == pytest.approx(math.sqrt(3 * 0.04), rel=1e-4)
    assert m["order"] == pytest.approx(1.0, abs=1e-3)
    assert m["velocity_error_final_mps"] < 0.01


def test_metrics_without_leader_are_null() -> None:
    t = np.arange(0.0, 2.0, 0.1)
    pos = np.zeros((t.size, 2, 3))
    pos[:, 1, 0] = 5.0
    vel = np.ones((t.size, 2, 3))
    m = fl.flocking_metrics(t, pos, vel)
    assert m["consensus_time_s"] is None and m["kcf_error_final_m"] is None
    assert m["min_distance_sampled_m"] == pytest.approx(5.0)
