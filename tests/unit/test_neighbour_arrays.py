"""HostReceiver.neighbour_lists / neighbour_arrays == the neighbour lists; KCF's array path == update,
KCF metrics_batch == metrics().

The arrays are the fast path of the batch runner and the companion host (KCF reads its neighbours
as numeric rows instead of walking Neighbour objects). Reference: `HostReceiver.neighbours` per
receiver, each Neighbour converted with `vec_row` (the conversion the controller used before).
Streams with range, loss, latency/jitter (several messages of a link due at once), a sender
restart, blocks of varied size, NaN and wrong-sized states through `ingest_msg`, arrays switched
on mid-run and with another block width, per-receiver times.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest

from fleet.bus.host_receiver import HostReceiver
from fleet.bus.link_emulation import LinkParams
from fleet.bus.neighbour_arrays import NeighbourLists
from fleet.controllers import make_controller
from fleet.controllers.base import Observation, VehicleInfo, vec_row
from swarm_wire.codec import StateMsg, encode_state, state_key
from swarm_wire.truth import encode_truth

FLEET = "na"
N = 10
LINK = LinkParams(range_m=45.0, p_loss=0.15, latency_s=0.02, jitter_s=0.06, seed=7)


def _pos(t: float) -> np.ndarray:
    i = np.arange(N, dtype=float)
    return np.stack([10.0 * (i % 4) + 8.0 * np.sin(0.5 * t + i), 10.0 * (i // 4) + 6.0 * np.cos(0.4 * t + 2 * i),
                     -10.0 - 0.2 * i], axis=1)


def _reference(rx: HostReceiver, ids, ts, width: int):
    """Flat rows of [rx.neighbours(i, t) ...] as the controller converted them (vec_row per part)."""
    owner, sender, t_s, vals, ok = [], [], [], [], []
    if isinstance(ts, float):
        ts = [ts] * len(ids)
    for b, (i, t) in enumerate(zip(ids, ts, strict=True)):
        for nb in rx.neighbours(i, t):
            q, fq = vec_row(nb.pos_ned_m, 3, True)
            v, fv = vec_row(nb.vel_ned_mps, 3, True)
            k, fk = vec_row(nb.block, width, False)
            row = np.concatenate([q, v, k])
            fin = np.isfinite(row)
            owner.append(b)
            sender.append(nb.drone_id)
            t_s.append(nb.t_s)
            vals.append(row)
            ok.append((fq and fin[:3].all(), fv and fin[3:6].all(), fk and fin[6:].all()))
    return (np.array(owner, dtype=np.int64), np.array(sender, dtype=np.int64), np.array(t_s),
            np.array(vals).reshape(-1, 6 + width), np.array(ok, dtype=bool).reshape(-1, 3))


def _assert_arrays(rx: HostReceiver, ids, ts, width: int) -> None:
    lists = rx.neighbour_lists(ids, ts)
    assert isinstance(lists, NeighbourLists) and len(lists) == len(ids)
    na = lists.arrays(width)
    owner, sender, t_s, vals, ok = _reference(rx, ids, ts, width)
    np.testing.assert_array_equal(na.owner, owner)
    np.testing.assert_array_equal(na.sender, sender)
    np.testing.assert_array_equal(na.t_s, t_s)
    np.testing.assert_array_equal(na.vals, vals)  # NaN == NaN here
    np.testing.assert_array_equal(na.ok, ok)
    np.testing.assert_array_equal(na.counts, np.bincount(owner, minlength=len(ids)))
    assert [len(x) for x in lists] == na.counts.tolist()


def _odd_msg(rng: np.random.Generator, j: int, seq: int, t: float, pos: np.ndarray) -> StateMsg:
    """A message through ingest_msg (no decode): NaN, wrong-sized or int states, odd blocks."""
    kind = int(rng.integers(4))
    p = pos.copy()
    v = rng.normal(size=3)
    blk = rng.normal(size=9)
    if kind == 0:
        p[1] = np.nan
    elif kind == 1:
        v = np.zeros(4)
    elif kind == 2:
        p = p.reshape(3, 1)
        blk = rng.normal(size=12).reshape(3, 4)
    else:
        blk = np.arange(9)  # int block
    return StateMsg(drone_id=j, seq=seq, t_s=t, pos_ned_m=p, vel_ned_mps=v, block=blk, size_bytes=100)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_neighbour_arrays_equal_the_lists(seed: int) -> None:
    hosted = (0, 2, 3, 7, 9)
    rx = HostReceiver(hosted, N, FLEET, LINK, staleness_s=0.3)
    late = HostReceiver(hosted, N, FLEET, LINK, staleness_s=0.3)  # arrays switched on mid-run
    rng = np.random.default_rng(seed)
    seqs = [0] * N
    t = 0.0
    for k in range(400):
        t = round(t + float(rng.choice([0.01, 0.02, 0.04])), 6)
        pos = _pos(t)
        for r in (rx, late):
            r.ingest_truth(encode_truth(t, pos))
        for j in range(N):
            if rng.random() < 0.5:
                if rng.random() < 0.1:
                    msg = _odd_msg(rng, j, seqs[j], t, pos[j])
                    for r in (rx, late):
                        r.ingest_msg(msg, t)
                else:
                    width = int(rng.choice([0, 3, 9, 9, 9, 14]))
                    buf = encode_state(j, seqs[j], t, pos[j], rng.normal(size=3), rng.normal(size=width))
                    for r in (rx, late):
                        r.ingest(state_key(FLEET, j), buf, t)
                seqs[j] += 1
        if k == 150:
            seqs[4] = 0  # sender 4 restarts
        if rng.random() < 0.7:
            assert rx.deliver(t) == late.deliver(t)
        _assert_arrays(rx, hosted, t, 9)
        if k >= 200:
            _assert_arrays(late, hosted, t, 9)
        if k % 50 == 49:  # another width (re-converted), a subset, per-receiver times
            _assert_arrays(rx, hosted[1:4], t, 4)
            _assert_arrays(rx, (9, 0), [t, t + 0.15], 4)
            _assert_arrays(rx, hosted, t, 9)
    assert rx.version > 0


def test_single_receiver_gives_plain_lists() -> None:
    rx = HostReceiver((3,), N, FLEET, LINK)
    out = rx.neighbour_lists([3], 1.0)
    assert out == [rx.neighbours(3, 1.0)]
    assert not hasattr(out, "arrays")


def test_kcf_array_path_equals_update_loop() -> None:
    """KCF update_batch fed a NeighbourLists (array path) == the scalar update on the same lists."""
    n = 12
    rng = np.random.default_rng(3)
    rx = HostReceiver(range(n), n, FLEET, LinkParams(range_m=50.0, p_loss=0.1, latency_s=0.01, jitter_s=0.03, seed=2),
                      staleness_s=0.5)
    veh = VehicleInfo(mass_kg=1.5, max_thrust_N=30.0)
    params = {"interaction_tau_s": 0.125, "neighbour_max_age_s": 0.08}
    ref = [make_controller("kcf", i, n, params, veh) for i in range(n)]
    bat = copy.deepcopy(ref)
    pos = rng.uniform(-20, 20, (n, 3))
    vel = rng.uniform(-1, 1, (n, 3))
    seq = 0
    leader = np.array([0.0, 0.0, -20.0, 1.0, 0.5, 0.0, 0.0, 0.0, 0.0])
    for k in range(150):
        t = round(1.0 + 0.02 * k, 6)
        pos = pos + vel * 0.02
        rx.ingest_truth(encode_truth(t, pos))
        rx.deliver(t)
        obs = []
        for i in range(n):
            sensors = {"leader": leader + rng.normal(0, 0.5, 9)} if (i % 3 and rng.random() < 0.3) else {}
            obs.append(Observation(t_s=t, drone_id=i, pos_ned_m=pos[i] + rng.normal(0, 0.1, 3),
                                   vel_ned_mps=vel[i] + rng.normal(0, 0.05, 3), quat_wxyz=np.array([1.0, 0, 0, 0]),
                                   omega_body_radps=np.zeros(3), sensors=sensors))
        sa = [c.update(o, rx.neighbours(i, t)) for i, (c, o) in enumerate(zip(ref, obs, strict=True))]
        sb = type(bat[0]).update_batch(bat, obs, rx.neighbour_lists(range(n), t))
        for x, y, a, b in zip(sa, sb, ref, bat, strict=True):
            np.testing.assert_array_equal(x.quat_wxyz, y.quat_wxyz)
            assert x.thrust_01 == y.thrust_01
            np.testing.assert_array_equal(x.accel_cmd_ned_mps2, y.accel_cmd_ned_mps2)
            np.testing.assert_array_equal(a.block(), b.block())
            np.testing.assert_array_equal(a.kcf.P, b.kcf.P)
        if k % 10 == 0:  # metrics_batch (the batch runner's record) == metrics() per controller
            got, want = type(bat[0]).metrics_batch(bat), [c.metrics() for c in bat]
            assert [m.keys() for m in got] == [m.keys() for m in want]
            for mg, mw in zip(got, want, strict=True):
                assert all(mg[key] == mw[key] or (np.isnan(mg[key]) and np.isnan(mw[key])) for key in mw)
        if k % 2 == 0:
            for i in range(n):
                blk = ref[i].block()
                if rng.random() < 0.1:
                    blk = rng.normal(size=4)  # wrong-sized block
                if np.isfinite(blk).all():
                    rx.ingest(None, encode_state(i, seq, t, obs[i].pos_ned_m, obs[i].vel_ned_mps, blk), t)
                elif rng.random() < 0.5:  # NaN estimate (uninitialised KCF), not decoded: ingest_msg
                    rx.ingest_msg(StateMsg(drone_id=i, seq=seq, t_s=t, pos_ned_m=obs[i].pos_ned_m,
                                           vel_ned_mps=obs[i].vel_ned_mps, block=blk, size_bytes=100), t)
            seq += 1
    assert sum(c.kcf.initialised for c in ref) >= n // 2
    assert max(c.kcf.last_n_neighbours for c in ref) > 0
