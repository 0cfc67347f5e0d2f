"""HostReceiver (one process, many hosted receivers) == one BusReceiver per hosted drone.

The reference is the per-receiver implementation (fleet.bus.receiver.BusReceiver) fed exactly the
same inputs. Randomised streams from N = 12 senders to 5 hosted receivers (two of which are also
senders, so own messages come back as in Zenoh), with range + Bernoulli loss + Gilbert-Elliott
bursts + latency/jitter + bandwidth, sender restarts, replays, seq gaps (one beyond MAX_GE_GAP),
garbage, future, unknown-id, bad-key and key-mismatch payloads, truth snapshots arriving late (and
out of order, and garbage), irregular deliver times (several messages of a link due in one call).
Compared message by message (ingest return value) and tick by tick (deliver count, counters of
every receiver, neighbour lists field by field, pending counts).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from fleet.bus import host_receiver
from fleet.bus.host_receiver import HostReceiver
from fleet.bus.link_emulation import GilbertElliott, LinkParams
from fleet.bus.receiver import BusReceiver
from swarm_wire.codec import decode_state, encode_state, state_key
from swarm_wire.truth import encode_truth

FLEET = "h1"
N = 12
HOSTED = (0, 3, 5, 9, 11)

LOSSY = LinkParams(
    range_m=40.0,
    p_loss=0.1,
    burst=GilbertElliott(0.05, 0.3, loss_good=0.02, loss_bad=0.9),
    latency_s=0.02,
    jitter_s=0.08,
    bandwidth_Bps=1500.0,
    bandwidth_burst_bytes=300.0,
    seed=5,
)
CONFIGS = {
    "lossy": dict(link=LOSSY, staleness_s=0.5, truth_capacity=256),
    "lossy_small_truth": dict(link=LOSSY, staleness_s=0.15, truth_capacity=8),
    "zero_delay_range": dict(link=LinkParams(range_m=35.0, p_loss=0.2, seed=11), staleness_s=0.5, truth_capacity=64),
    "ideal": dict(link=LinkParams(seed=3), staleness_s=0.3, truth_capacity=256),
    "burst_only_jitter": dict(
        link=LinkParams(burst=GilbertElliott(0.1, 0.2), jitter_s=0.15, seed=2), staleness_s=0.4, truth_capacity=256
    ),
}


def _nb_view(nbs):
    return [(nb.drone_id, nb.t_s, nb.pos_ned_m.tolist(), nb.vel_ned_mps.tolist(), nb.block.tolist()) for nb in nbs]


def _positions(t: float) -> np.ndarray:
    i = np.arange(N, dtype=float)
    return np.stack(
        [12.0 * (i % 4) + 9.0 * np.sin(0.4 * t + i), 12.0 * (i // 4) + 7.0 * np.cos(0.3 * t + 2 * i), -10.0 - 0.1 * i],
        axis=1,
    )


def _assert_same(host: HostReceiver, per: list[BusReceiver], t: float) -> None:
    for rx in per:
        assert host.counters(rx.drone_id).to_dict() == rx.counters.to_dict(), (t, rx.drone_id)
        assert _nb_view(host.neighbours(rx.drone_id, t)) == _nb_view(rx.neighbours(t)), (t, rx.drone_id)
        assert host.pending(rx.drone_id) == rx.n_pending, (t, rx.drone_id)


@pytest.mark.parametrize("name", sorted(CONFIGS))
@pytest.mark.parametrize("seed", [0, 1])
def test_host_equals_one_bus_receiver_per_hosted_drone(name, seed):
    _check_host_equals_bus_receivers(name, seed, HOSTED)


@pytest.mark.parametrize("hosted", [(4,), (7,), (2, 7)])
def test_vectorised_path_with_one_or_two_hosted(hosted, monkeypatch):
    monkeypatch.setattr(HostReceiver, "DELEGATE_SINGLE", False)
    _check_host_equals_bus_receivers("lossy", 3, hosted)
    assert HostReceiver(hosted, N, FLEET)._single is None


@pytest.mark.parametrize("name", ["lossy", "burst_only_jitter"])
def test_small_draw_blocks(name, monkeypatch):
    """Blocks of 4 seq numbers (what a host of ~2000 receivers gets): refills, and the flushes of
    queued messages they force, happen all the time."""
    monkeypatch.setattr(host_receiver, "DRAW_BLOCK_ELEMENTS", 20)
    assert HostReceiver(HOSTED, N, FLEET)._draw_block == 4
    _check_host_equals_bus_receivers(name, 5, HOSTED)


def test_single_hosted_receiver_delegates():
    host = HostReceiver([4], N, FLEET)
    assert isinstance(host._single, BusReceiver)
    with pytest.raises(KeyError):
        host.neighbours(3, 0.0)
    _check_host_equals_bus_receivers("lossy", 4, (4,))


def _check_host_equals_bus_receivers(name, seed, hosted):
    cfg = CONFIGS[name]
    kw = dict(link=cfg["link"], staleness_s=cfg["staleness_s"], truth_capacity=cfg["truth_capacity"], truth_wait_s=0.1)
    host = HostReceiver(hosted, N, FLEET, **kw)
    assert host.receiver_ids == hosted
    per = [BusReceiver(i, N, FLEET, **kw) for i in hosted]
    rng = np.random.default_rng(seed)
    seqs = [0] * N
    sent: list[tuple[str, bytes]] = []
    truth_q: list[tuple[float, bytes]] = []  # snapshots in flight: they arrive late
    n_ingest = n_delivered = 0
    t = 0.0
    for k in range(700):
        t = round(t + float(rng.choice([0.01, 0.02, 0.005])), 6)
        pos = _positions(t)
        truth_q.append((t, encode_truth(t, pos)))
        # truth arrives 0-150 ms late, in order, sometimes a whole batch at once
        while truth_q and (truth_q[0][0] <= t - rng.uniform(0.0, 0.15) or rng.random() < 0.05):
            _, tp = truth_q.pop(0)
            r = host.ingest_truth(tp)
            assert [rx.ingest_truth(tp) for rx in per] == [r] * len(per)
        if k % 97 == 13:  # garbage and out-of-order truth
            for tp in (b"T\x01junk", encode_truth(max(t - 1.0, 0.0), pos), encode_truth(t, pos[:-1])):
                r = host.ingest_truth(tp)
                assert [rx.ingest_truth(tp) for rx in per] == [r] * len(per)
        batch: list[tuple[str | None, bytes]] = []
        for i in range(N):
            if rng.random() < 0.45:
                if rng.random() < 0.01:
                    seqs[i] += int(rng.integers(2, 6))  # transport gap
                buf = encode_state(i, seqs[i], t, pos[i], rng.normal(size=3), rng.normal(size=int(rng.integers(0, 4))))
                seqs[i] += 1
                batch.append((state_key(FLEET, i), buf))
                sent.append(batch[-1])
        if k == 300:
            seqs[4] = 0  # sender 4 restarts
            seqs[9] = 0  # hosted sender 9 restarts
        if k == 420:
            seqs[7] += 20_000  # huge gap: Gilbert-Elliott chain re-drawn from its stationary law
        if k % 41 == 5 and sent:  # hostile and edge cases
            key, buf = sent[int(rng.integers(len(sent)))]
            batch += [
                (key, buf),  # replay (or, after a restart, maybe accepted: same rule both sides)
                (state_key(FLEET, 2), b"\x00garbage"),
                (state_key(FLEET, 1), encode_state(1, 10**6, t + 5.0, np.zeros(3), np.zeros(3))),  # future
                (None, encode_state(N, 0, t, np.zeros(3), np.zeros(3))),  # unknown id
                (f"swarm/{FLEET}/drone/x/state", buf),  # bad key
                (state_key(FLEET, 6), encode_state(5, 10**5, t, np.zeros(3), np.zeros(3))),  # key mismatch
                (None, encode_state(3, 10**5, t, np.full(3, np.nan), np.zeros(3), validate=False)),  # non finite
            ]
        rng.shuffle(batch)
        for key, buf in batch:
            n_ingest += 1
            if rng.random() < 0.3:  # the shared-decode entry point
                msg, reason = decode_state(buf, N + 1)  # lets unknown ids through to ingest_msg
                if msg is None:
                    continue
                r = host.ingest_msg(msg, t)
                rs = [rx.ingest_msg(msg, t) for rx in per]
            else:
                r = host.ingest(key, buf, t)
                rs = [rx.ingest(key, buf, t) for rx in per]
            counted = [x for x in rs if x is not None]
            assert r == (counted[0] if counted else None), (key, rs)
            assert len(set(counted)) <= 1
        if rng.random() < 0.6:  # irregular deliver calls
            got = host.deliver(t)
            want = sum(rx.deliver(t) for rx in per)
            assert got == want, t
            n_delivered += got
        if k % 7 == 0 or k > 690:
            _assert_same(host, per, t)
    t_end = t + 5.0
    assert host.deliver(t_end) == sum(rx.deliver(t_end) for rx in per)
    _assert_same(host, per, t_end)
    assert sum(host.pending(i) for i in hosted) == 0 and host.n_pending == 0
    tot = {f: sum(rx.counters.totals()[f] for rx in per) for f in per[0].counters.totals()}
    assert tot["delivered"] > 200 * len(hosted) and tot["dropped_invalid"] > 0 and tot["gaps"] > 0
    link = cfg["link"]
    if name.startswith("lossy"):
        for f in ("dropped_range", "dropped_loss", "dropped_bandwidth", "late"):
            assert tot[f] > 0, f  # every path exercised
    if link.range_m < math.inf:
        assert tot["dropped_range"] > 0


def test_same_tick_rule_and_own_messages():
    host = HostReceiver([0, 1], 3, FLEET)
    assert host.ingest(state_key(FLEET, 1), encode_state(1, 0, 1.0, np.ones(3), np.zeros(3)), 1.0) is None
    assert host.deliver(1.0) == 0  # published in this tick: not visible in this tick
    assert host.neighbours(0, 1.0) == [] and host.pending(0) == 1 and host.pending(1) == 0
    assert host.deliver(1.02) == 1  # receiver 0 only: receiver 1 is the sender
    (nb,) = host.neighbours(0, 1.02)
    assert nb.drone_id == 1 and nb.t_s == 1.0 and host.neighbours(1, 1.02) == []
    c0, c1 = host.counters(0), host.counters(1)
    assert c0.links["sent"].tolist() == [0, 1, 0] and c0.links["delivered"].tolist() == [0, 1, 0]
    assert c1.links["sent"].tolist() == [0, 0, 0]
    assert host.counters(0) is c0  # a live object (the host's companion bumps .published on it)


def test_neighbour_objects_are_shared_and_read_only():
    host = HostReceiver([0, 1, 2], 4, FLEET)
    host.ingest(None, encode_state(3, 0, 1.0, np.ones(3), np.zeros(3), np.arange(2.0)), 1.0)
    host.deliver(1.05)
    (a,), (b,), (c,) = (host.neighbours(i, 1.05) for i in range(3))
    assert a is b is c
    with pytest.raises(ValueError):
        a.pos_ned_m[0] = 5.0


def test_bad_receiver_ids_rejected():
    with pytest.raises(ValueError):
        HostReceiver([0, 0], 3, FLEET)
    with pytest.raises(ValueError):
        HostReceiver([3], 3, FLEET)
    with pytest.raises(ValueError):
        HostReceiver([], 3, FLEET)


@pytest.mark.parametrize("delegate_single", [True, False])
@pytest.mark.parametrize("latency_s", [0.0, 0.02])
def test_results_do_not_depend_on_run_order_or_grouping(latency_s, delegate_single, monkeypatch):
    """The delivery rule (never in the tick it was sent in) makes what each drone sees at tick t
    independent of the order in which companions run within the tick and of how they are grouped
    into hosts: one BusReceiver per companion, run in a random order per tick (each delivers, reads
    its neighbours, then publishes), equals hosts of any size that deliver once per tick."""
    monkeypatch.setattr(HostReceiver, "DELEGATE_SINGLE", delegate_single)  # K = 1 hosts: both paths
    n = 9
    link = LinkParams(range_m=30.0, p_loss=0.2, latency_s=latency_s, seed=4)
    solo = [BusReceiver(i, n, FLEET, link) for i in range(n)]
    groupings = [[list(range(n))], [[0, 1, 2, 3], [4, 5, 6, 7], [8]], [[i] for i in range(n)]]
    hosts = [[HostReceiver(g, n, FLEET, link) for g in grouping] for grouping in groupings]
    rng = np.random.default_rng(7)
    for k in range(300):
        t = k * 0.02
        pos = _positions(t)[:n]
        tp = encode_truth(t, pos)
        for rx in solo:
            rx.ingest_truth(tp)
        for grouping in hosts:
            for h in grouping:
                h.ingest_truth(tp)
        payloads = [encode_state(i, k, t, pos[i], np.zeros(3), np.array([float(k)])) for i in range(n)]
        seen = {}
        for i in rng.permutation(n).tolist():  # companions of one tick, in a random order
            solo[i].deliver(t)
            seen[i] = _nb_view(solo[i].neighbours(t))
            for rx in solo:
                rx.ingest(state_key(FLEET, i), payloads[i], t)
        for grouping in hosts:
            for h in grouping:
                h.deliver(t)
                for i in h.receiver_ids:
                    assert _nb_view(h.neighbours(i, t)) == seen[i], (k, i)
            for h in grouping:
                for i, buf in enumerate(payloads):
                    h.ingest(state_key(FLEET, i), buf, t)
    for grouping in hosts:
        for h in grouping:
            for i in h.receiver_ids:
                assert h.counters(i).to_dict() == solo[i].counters.to_dict()
    assert sum(rx.counters.totals()["delivered"] for rx in solo) > 500
