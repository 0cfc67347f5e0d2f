"""Neighbour table staleness/ordering and truth-cache interpolation (no sockets)."""

from __future__ import annotations

import numpy as np
import pytest

from fleet.bus.bus import RateLimiter
from fleet.bus.neighbours import NeighbourTable
from fleet.controllers.base import Neighbour
from swarm_wire.codec import StateMsg
from swarm_wire.truth import TruthCache


def _m(j, seq, t, x=0.0):
    return StateMsg(j, seq, t, np.array([x, 0.0, 0.0]), np.zeros(3), np.array([float(j)]), 80)


def test_staleness_filters_old_entries():
    tab = NeighbourTable(3, self_id=0, staleness_s=0.5)
    assert tab.apply(_m(1, 0, 1.0), 1.0)
    assert tab.apply(_m(2, 0, 1.3), 1.3)
    nbs = tab.neighbours(1.4)
    assert [n.drone_id for n in nbs] == [1, 2] and all(isinstance(n, Neighbour) for n in nbs)
    assert [n.drone_id for n in tab.neighbours(1.55)] == [2]  # 1 is 0.55 s old
    assert tab.neighbours(1.81) == []
    assert tab.apply(_m(1, 1, 1.7), 1.8)  # a fresh message revives it
    assert [n.drone_id for n in tab.neighbours(1.81)] == [1]


def test_out_of_order_and_already_stale_are_late():
    tab = NeighbourTable(2, self_id=0, staleness_s=0.5)
    assert tab.apply(_m(1, 5, 2.0, x=5.0), 2.0)
    assert not tab.apply(_m(1, 4, 1.95, x=4.0), 2.0)  # older than what is held
    assert not tab.apply(_m(1, 6, 1.0), 2.0)  # newer seq but sent 1 s ago: stale on arrival
    (nb,) = tab.neighbours(2.0)
    assert nb.pos_ned_m[0] == 5.0


def test_own_entry_never_returned_and_read_only():
    tab = NeighbourTable(2, self_id=1, staleness_s=0.5)
    tab.apply(_m(1, 0, 1.0), 1.0)
    assert tab.neighbours(1.0) == []
    tab.apply(_m(0, 0, 1.0), 1.0)
    (nb,) = tab.neighbours(1.0)
    for a in (nb.pos_ned_m, nb.vel_ned_mps, nb.block):  # shared read-only views, not copies
        with pytest.raises(ValueError):
            a[:] = 99.0
    assert tab.pos_ned_m[0, 0] == 0.0 and nb.pos_ned_m[0] == 0.0


def test_neighbours_cache_follows_changes_and_staleness():
    tab = NeighbourTable(3, self_id=0, staleness_s=0.5)
    tab.apply(_m(1, 0, 1.0, x=1.0), 1.0)
    tab.apply(_m(2, 0, 1.2, x=2.0), 1.2)
    a = tab.neighbours(1.3)
    b = tab.neighbours(1.4)
    assert a == b and a is not b and a[0] is b[0]  # same objects, new list
    a.clear()  # the caller may modify its list
    assert [n.drone_id for n in tab.neighbours(1.5)] == [1, 2]
    assert [n.drone_id for n in tab.neighbours(1.5000001)] == [2]  # 1 went stale: cache rebuilt
    assert tab.apply(_m(1, 1, 1.6, x=3.0), 1.6)
    (n1, n2) = tab.neighbours(1.6)
    assert n1.pos_ned_m[0] == 3.0 and n1.t_s == 1.6 and n2 is b[1]
    assert [n.drone_id for n in tab.neighbours(1.0)] == [1, 2]  # time went back: recomputed
    tab.reset(2)
    assert [n.drone_id for n in tab.neighbours(1.6)] == [1]
    np.testing.assert_array_equal(tab.fresh_mask(1.6), [False, True, False])
    np.testing.assert_array_equal(tab.have, [False, True, False])
    assert tab.t_s[1] == 1.6 and tab.seq[1] == 1 and tab.pos_ned_m[1, 0] == 3.0


def test_truth_cache_interpolates_and_keeps_history():
    c = TruthCache(2, capacity=8)
    assert c.positions_at(0.0) is None
    for k in range(40):
        t = 0.1 * k
        c.add(t, np.array([[0.0, 0, 0], [10.0 * t, 0, 0]]))
    assert c.latest_t_s == pytest.approx(3.9)
    assert 8 <= len(c) <= 16
    assert c.distance_m(3.55, 0, 1) == pytest.approx(35.5)
    assert c.distance_m(5.0, 0, 1) is None
    assert c.distance_m(5.0, 0, 1, allow_extrapolate=True) == pytest.approx(39.0)
    assert not c.add(1.0, np.zeros((2, 3)))  # not newer: refused


def test_truth_cache_distance_matches_full_interpolation():
    rng = np.random.default_rng(3)
    n = 7
    c = TruthCache(n, capacity=16)
    ts = np.cumsum(rng.uniform(0.01, 0.03, 100))
    for t in ts:
        c.add(float(t), rng.normal(0.0, 50.0, (n, 3)))
    assert len(c.positions_at(float(ts[-1])).shape) == 2
    for t in np.concatenate([rng.uniform(ts[-30], ts[-1] + 0.1, 200), ts[-20:], [ts[0] - 1.0]]):
        for ext in (False, True):
            pos = c.positions_at(float(t), ext)
            dist = c.distances_from(float(t), 2, ext)
            for a, b in ((0, 1), (2, 6), (3, 3)):
                d = c.distance_m(float(t), a, b, ext)
                if pos is None:
                    assert d is None and dist is None
                else:
                    assert d == pytest.approx(float(np.linalg.norm(pos[a] - pos[b])), rel=1e-12, abs=1e-9)
            if pos is not None:
                np.testing.assert_allclose(dist, np.linalg.norm(pos - pos[2], axis=1), rtol=1e-12, atol=1e-9)


def test_rate_limiter_20hz():
    r = RateLimiter(20.0)
    fired = [k for k in range(1000) if r.due(k * 0.001)]  # 1 kHz loop for 1 s
    assert len(fired) == 20
    assert np.allclose(np.diff(fired), 50)
    r2 = RateLimiter(20.0)
    assert r2.due(5.0) and not r2.due(5.01) and r2.due(0.0)  # time went back: resync
