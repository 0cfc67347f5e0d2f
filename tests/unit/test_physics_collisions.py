"""Collision / proximity helpers: brute-force and KD-tree paths agree with a direct check."""

import itertools

import numpy as np
import pytest

from simulator.physics import collisions as C


def direct_pairs(pos, d):
    i, j = np.array(list(itertools.combinations(range(len(pos)), 2))).T
    close = np.linalg.norm(pos[i] - pos[j], axis=1) < d
    return sorted(zip(i[close].tolist(), j[close].tolist(), strict=True))


def test_known_pairs():
    pos = np.array([[0, 0, 0], [0.4, 0, 0], [10, 0, 0], [10, 0.49, 0], [10, 0, 0.5]], dtype=float)
    pairs = C.colliding_pairs(pos, 0.25)
    assert pairs.tolist() == [[0, 1], [2, 3]]  # (2, 4) at exactly 2 r is not a collision
    assert C.colliding_mask(pos, 0.25).tolist() == [True, True, True, True, False]
    active = np.array([True, False, True, True, True])
    assert C.colliding_pairs(pos, 0.25, active).tolist() == [[2, 3]]


@pytest.mark.parametrize("n", [30, 400])
def test_random_pairs_both_paths(n, monkeypatch):
    rng = np.random.default_rng(n)
    pos = rng.uniform(0, 0.8 * n ** (1 / 3), (n, 3))
    expected = direct_pairs(pos, 0.5)
    assert len(expected) > 0
    got = C.colliding_pairs(pos, 0.25)
    assert [tuple(p) for p in got] == expected
    monkeypatch.setattr(C, "BRUTE_FORCE_MAX_N", 1 if n < 100 else 10_000)  # the other path
    assert [tuple(p) for p in C.colliding_pairs(pos, 0.25)] == expected


@pytest.mark.parametrize("n", [20, 300])
def test_nearest_and_min_distance(n, monkeypatch):
    rng = np.random.default_rng(7)
    pos = rng.uniform(-20, 20, (n, 3))
    d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    np.testing.assert_allclose(C.nearest_neighbour_distances(pos), d.min(axis=1), rtol=1e-12)
    assert C.min_pairwise_distance(pos) == pytest.approx(d.min())
    monkeypatch.setattr(C, "BRUTE_FORCE_MAX_N", 1 if n < 100 else 10_000)
    np.testing.assert_allclose(C.nearest_neighbour_distances(pos), d.min(axis=1), rtol=1e-12)
    active = np.ones(n, dtype=bool)
    active[0] = False
    nn = C.nearest_neighbour_distances(pos, active)
    assert nn[0] == np.inf and np.all(np.isfinite(nn[1:]))
    assert C.min_pairwise_distance(pos[:1]) == np.inf


def test_ground_and_boxes():
    pos = np.array([[0, 0, -1.0], [0, 0, -0.1], [5, 5, -5.0], [20, 0, -1]])
    assert C.ground_contact(pos, 0.0, 0.25).tolist() == [False, True, False, False]
    lo = np.array([[4, 4, -6.0], [-1, -1, -0.5]])
    hi = np.array([[6, 6, -4.0], [1, 1, -0.3]])
    assert C.spheres_hit_boxes(pos, 0.25, lo, hi).tolist() == [-1, 1, 0, -1]
    assert C.spheres_hit_boxes(pos, 0.25, np.zeros((0, 3)), np.zeros((0, 3))).tolist() == [-1] * 4


@pytest.mark.parametrize("n", [0, 1, 2, 7, 50, 128, 129, 400])
@pytest.mark.parametrize("spread", [3.0, 30.0])
def test_compiled_scan_equals_reference(n, spread):
    """min_distance_and_pairs (compiled sweep, the simulator's hot path) is bit-identical to
    min_pairwise_distance + colliding_pairs (numpy dense below BRUTE_FORCE_MAX_N, cKDTree above)."""
    rng = np.random.default_rng(n + int(spread))
    for trial in range(5):
        pos = rng.uniform(-spread, spread, (n, 3))
        if n > 3 and trial == 1:
            pos[:, 0] = np.round(pos[:, 0])  # many equal x: the sweep's ties
        active = rng.random(n) > 0.2 if trial % 2 else None
        dmin, pairs = C.min_distance_and_pairs(pos, 0.4, active)
        want_min = C.min_pairwise_distance(pos, active)
        want_pairs = C.colliding_pairs(pos, 0.4, active)
        assert dmin == want_min or (np.isinf(dmin) and np.isinf(want_min))
        assert pairs.dtype == want_pairs.dtype
        np.testing.assert_array_equal(pairs, want_pairs)
