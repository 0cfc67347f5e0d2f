"""Radio emulation statistics and timing, pure logic on sim time (no sockets)."""

from __future__ import annotations

import math

import numpy as np

from fleet.bus.link_emulation import GilbertElliott, LinkChannel, LinkParams, uniform, uniform_block
from fleet.bus.receiver import BusReceiver
from swarm_wire.codec import encode_state, state_key
from swarm_wire.truth import encode_truth

FLEET = "t1"
DT = 0.05  # 20 Hz


def _send(rx, sender, seq, t, pos=(0.0, 0.0, 0.0)):
    buf = encode_state(sender, seq, t, np.array(pos), np.zeros(3), np.array([float(seq)]))
    assert rx.ingest(state_key(FLEET, sender), buf, t) is None


def _loss_pattern(rx, sender, n_msgs):
    """Send n_msgs at 20 Hz, deliver each half a period later (a message is never delivered in the
    tick it was sent in); per-message True = lost."""
    lost = np.zeros(n_msgs, dtype=bool)
    for k in range(n_msgs):
        before = int(rx.counters.links["dropped_loss"][sender])
        _send(rx, sender, k, k * DT)
        rx.deliver(k * DT + 0.5 * DT)
        lost[k] = rx.counters.links["dropped_loss"][sender] > before
    return lost


def test_uniform_is_uniform_and_deterministic():
    u = np.array([uniform(12345, s, 1) for s in range(20000)])
    assert abs(u.mean() - 0.5) < 4 * math.sqrt(1 / 12 / u.size)
    assert u.min() >= 0.0 and u.max() < 1.0
    assert uniform(12345, 7, 1) == uniform(12345, 7, 1) != uniform(12345, 7, 2)


def test_vectorised_draws_are_bit_identical():
    rng = np.random.default_rng(4)
    for _ in range(50):
        key, seq0, stream = (
            int(rng.integers(0, 2**63)) * 2 + 1,
            int(rng.integers(0, 2**32 - 600)),
            int(rng.integers(1, 6)),
        )
        assert uniform_block(key, seq0, 600, stream) == [uniform(key, s, stream) for s in range(seq0, seq0 + 600)]
    ch = LinkChannel(LinkParams(seed=9), 3, 1)
    seqs = [5, 6, 300, 299, 0, 2**32 - 1]  # forward, jump, back, restart
    assert [ch.draw(s, 4) for s in seqs] == [uniform(ch.key, s, 4) for s in seqs]


def test_bernoulli_delivery_ratio_within_binomial_tolerance():
    for p in (0.1, 0.3, 0.7):
        rx = BusReceiver(0, 2, FLEET, LinkParams(p_loss=p, seed=42))
        n = 4000
        lost = _loss_pattern(rx, 1, n)
        c = rx.counters.links
        assert c["sent"][1] == n and c["delivered"][1] + c["dropped_loss"][1] == n
        ratio = c["delivered"][1] / n
        assert abs(ratio - (1 - p)) < 4 * math.sqrt(p * (1 - p) / n), (p, ratio)
        assert lost.sum() == c["dropped_loss"][1]


def test_same_seed_same_drops_regardless_of_poll_pattern():
    params = LinkParams(p_loss=0.3, burst=GilbertElliott(0.05, 0.3), jitter_s=0.02, seed=7)
    a = BusReceiver(0, 2, FLEET, params)
    la = _loss_pattern(a, 1, 500)
    b = BusReceiver(0, 2, FLEET, params)  # ingest everything, deliver once at the end
    for k in range(500):
        _send(b, 1, k, k * DT)
    b.deliver(1e9)
    assert b.counters.links["dropped_loss"][1] == la.sum()
    c = BusReceiver(0, 2, FLEET, LinkParams(p_loss=0.3, burst=GilbertElliott(0.05, 0.3), seed=8))
    assert not np.array_equal(_loss_pattern(c, 1, 500), la)  # another seed: another pattern
    d = BusReceiver(2, 3, FLEET, params)  # another receiver of the same sender: its own link
    assert not np.array_equal(_loss_pattern(d, 1, 500), la)


def test_out_of_range_never_delivered_and_range_uses_send_time():
    rx = BusReceiver(0, 2, FLEET, LinkParams(range_m=50.0, latency_s=1.0), staleness_s=2.0)
    # truth: drone 1 flies from 0 m to 200 m north at 10 m/s (receiver stays at the origin)
    for k in range(0, 401):
        t = k * 0.05
        rx.ingest_truth(encode_truth(t, np.array([[0.0, 0.0, 0.0], [10.0 * t, 0.0, 0.0]])))
    delivered_t = []
    for k in range(0, 381):
        t = k * 0.05
        before = int(rx.counters.links["delivered"][1])
        _send(rx, 1, k, t, pos=(10.0 * t, 0, 0))
        rx.deliver(t + 1.0)  # delivered 1 s later, when the sender is 10 m further away
        if rx.counters.links["delivered"][1] > before:
            delivered_t.append(t)
    c = rx.counters.links
    assert max(delivered_t) < 5.0 and len(delivered_t) == 100  # distance 10 t < 50 m at SEND time
    assert c["dropped_range"][1] == 381 - 100 and c["dropped_loss"][1] == 0


def test_far_away_drone_is_never_delivered():
    rx = BusReceiver(0, 3, FLEET, LinkParams(range_m=100.0))
    pos = np.array([[0.0, 0, 0], [30.0, 0, 0], [0.0, 1000.0, 0]])
    for k in range(200):
        t = k * DT
        rx.ingest_truth(encode_truth(t, pos))
        _send(rx, 1, k, t)
        _send(rx, 2, k, t)
        rx.deliver(t + 0.5 * DT)
    c = rx.counters.links
    assert c["delivered"][2] == 0 and c["dropped_range"][2] == 200
    assert c["delivered"][1] == 200
    assert [nb.drone_id for nb in rx.neighbours(199.5 * DT)] == [1]


def test_no_truth_with_finite_range_is_counted_not_delivered():
    rx = BusReceiver(0, 2, FLEET, LinkParams(range_m=100.0), truth_wait_s=0.2)
    _send(rx, 1, 0, 1.0)
    assert rx.deliver(1.1) == 0 and rx.n_pending == 1  # waiting for truth
    assert rx.deliver(1.2) == 0 and rx.n_pending == 0
    assert rx.counters.links["dropped_no_truth"][1] == 1


def test_latency_shows_up_in_sim_time():
    rx = BusReceiver(0, 2, FLEET, LinkParams(latency_s=0.3))
    _send(rx, 1, 0, 1.0)
    assert rx.deliver(1.0) == 0
    assert rx.deliver(1.2999) == 0
    assert rx.neighbours(1.2999) == []
    assert rx.deliver(1.3) == 1
    (nb,) = rx.neighbours(1.3)
    assert nb.t_s == 1.0 and nb.drone_id == 1


def test_never_delivered_in_the_tick_it_was_sent_in():
    """Delivery rule: t_deliver <= t_now AND t_send < t_now (strictly)."""
    rx = BusReceiver(0, 2, FLEET)  # zero latency, no jitter
    _send(rx, 1, 0, 1.0)
    assert rx.deliver(1.0) == 0 and rx.neighbours(1.0) == [] and rx.n_pending == 1
    assert rx.deliver(1.02) == 1
    (nb,) = rx.neighbours(1.02)
    assert nb.t_s == 1.0
    # a message stamped ahead of the receiver's clock (within future_tol_s) waits for t > t_send
    _send(rx, 1, 1, 1.5)
    assert rx.deliver(1.04) == 0 and rx.deliver(1.5) == 0 and rx.deliver(1.5 + 1e-9) == 1
    # with latency > 0 the rule changes nothing: due exactly at t_send + latency
    rx = BusReceiver(0, 2, FLEET, LinkParams(latency_s=0.02))
    _send(rx, 1, 0, 1.0)
    assert rx.deliver(1.0) == 0 and rx.deliver(1.02) == 1


def test_jitter_bounds_and_reordering_counted_late():
    params = LinkParams(latency_s=0.1, jitter_s=0.2, seed=3)
    ch = LinkChannel(params, 1, 0)
    delays = np.array([ch.decide(k, k * DT, 80).t_deliver_s - k * DT for k in range(5000)])
    assert delays.min() >= 0.1 and delays.max() < 0.3
    assert abs(delays.mean() - 0.2) < 4 * 0.2 / math.sqrt(12 * 5000)
    rx = BusReceiver(0, 2, FLEET, params, staleness_s=1.0)
    for k in range(400):
        _send(rx, 1, k, k * DT)
        rx.deliver(k * DT)
    rx.deliver(1e3)
    c = rx.counters.links
    assert c["late"][1] > 0  # jitter 0.2 s >> 0.05 s period: reordering happens
    assert c["delivered"][1] + c["late"][1] == 400


def test_gilbert_elliott_bursts_mean_length():
    ge = GilbertElliott(p_good_to_bad=0.05, p_bad_to_good=0.25, loss_good=0.0, loss_bad=1.0)
    rx = BusReceiver(0, 2, FLEET, LinkParams(burst=ge, seed=11))
    n = 20000
    lost = _loss_pattern(rx, 1, n)
    # runs of consecutive losses
    edges = np.diff(np.concatenate([[0], lost.astype(int), [0]]))
    lengths = np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)
    mean_len = lengths.mean()
    p = ge.p_bad_to_good
    sd = math.sqrt(1 - p) / p  # geometric burst length
    assert abs(mean_len - 1 / p) < 4 * sd / math.sqrt(lengths.size), mean_len
    rate = lost.mean()
    assert abs(rate - ge.mean_loss) < 0.03
    # Bernoulli at the same loss rate would give mean runs of 1 / (1 - rate) ~ 1.2
    assert mean_len > 2.5


def test_bandwidth_cap_per_sender():
    # 80-byte messages at 20 Hz = 1600 B/s offered; cap at 800 B/s -> about half get through
    params = LinkParams(bandwidth_Bps=800.0, bandwidth_burst_bytes=160.0)
    rx = BusReceiver(0, 2, FLEET, params)
    n = 2000
    for k in range(n):
        _send(rx, 1, k, k * DT)
        rx.deliver(k * DT + 0.5 * DT)
    c = rx.counters.links
    size = len(encode_state(1, 0, 0.0, np.zeros(3), np.zeros(3), np.zeros(1)))
    expected = 800.0 * n * DT / size
    assert abs(c["delivered"][1] - expected) <= 0.02 * n
    assert c["delivered"][1] + c["dropped_bandwidth"][1] == n


def test_gaps_and_sender_restart():
    rx = BusReceiver(0, 2, FLEET)
    _send(rx, 1, 0, 1.0)
    _send(rx, 1, 5, 1.25)  # seq 1..4 never arrived
    assert rx.counters.links["gaps"][1] == 4
    _send(rx, 1, 0, 3.0)  # seq back to 0 with newer time: restart, accepted
    rx.deliver(3.01)
    (nb,) = rx.neighbours(3.01)
    assert nb.t_s == 3.0


def test_shared_decode_path_gives_identical_counters():
    """ingest_many/ingest_msg (one decode, many receivers) == ingest(None, payload) per receiver."""
    from fleet.bus.receiver import ingest_many

    n = 5
    params = LinkParams(
        range_m=40.0,
        p_loss=0.1,
        burst=GilbertElliott(0.05, 0.3),
        latency_s=0.02,
        jitter_s=0.08,
        bandwidth_Bps=1000.0,
        bandwidth_burst_bytes=300.0,
        seed=5,
    )
    per = [BusReceiver(i, n, FLEET, params) for i in range(n)]
    shared = [BusReceiver(i, n, FLEET, params) for i in range(n)]
    rng = np.random.default_rng(2)
    seqs = [0] * n
    for k in range(400):
        t = k * 0.02
        pos = np.array([[15.0 * i + 5.0 * math.sin(0.3 * t + i), 3.0 * i, -10.0] for i in range(n)])
        tp = encode_truth(t, pos)
        for rx in per + shared:
            rx.ingest_truth(tp)
        payloads = []
        for i in range(n):
            if (k + i) % 3 == 0:
                payloads.append(encode_state(i, seqs[i], t, pos[i], np.zeros(3), rng.normal(size=3)))
                seqs[i] += 1
        if k % 50 == 7:  # hostile and edge cases: garbage, replay, future, unknown id, sender restart
            payloads += [
                b"\x00garbage",
                payloads[0] if payloads else b"",
                encode_state(1, 10**6, t + 5.0, np.zeros(3), np.zeros(3)),
                encode_state(n, 0, t, np.zeros(3), np.zeros(3)),
            ]
        if k == 200:
            seqs[3] = 0
        for buf in payloads:
            for rx in per:
                rx.ingest(None, buf, t)
            ingest_many(shared, buf, t)
        if k % 2:
            for a, b in zip(per, shared, strict=True):
                assert a.deliver(t) == b.deliver(t)
                assert [(nb.drone_id, nb.t_s) for nb in a.neighbours(t)] == [
                    (nb.drone_id, nb.t_s) for nb in b.neighbours(t)
                ]
    for a, b in zip(per, shared, strict=True):
        a.deliver(1e9)
        b.deliver(1e9)
        assert a.counters.to_dict() == b.counters.to_dict()
        assert a.n_pending == b.n_pending == 0
    tot = {f: sum(rx.counters.totals()[f] for rx in per) for f in per[0].counters.totals()}
    for f in ("delivered", "dropped_range", "dropped_loss", "dropped_bandwidth", "late", "dropped_invalid"):
        assert tot[f] > 0, f  # every path exercised
