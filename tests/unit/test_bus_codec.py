"""Codec round trip and every rejection reason, counted and never raised (no sockets)."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from fleet.bus.receiver import BusReceiver
from swarm_wire.codec import (
    HEADER_SIZE,
    MAX_BLOCK_LEN,
    REJECT_REASONS,
    STATUS_CRASHED,
    STATUS_FLYING,
    STATUS_LANDED,
    decode_state,
    encode_state,
    parse_state_key,
    sender_status,
    state_key,
)
from swarm_wire.truth import decode_truth, encode_truth

FLEET = "t1"
N = 3


def _msg(i=1, seq=0, t=1.0, pos=(1.0, 2.0, -3.0), vel=(0.1, 0.2, 0.3), block=(4.0, 5.0), **kw):
    return encode_state(i, seq, t, np.array(pos), np.array(vel), np.array(block), **kw)


def test_round_trip_exact():
    blk = np.random.default_rng(0).normal(size=7)
    buf = encode_state(2, 123456, 12.345, np.array([1.5, -2.0, -30.0]), np.array([0.5, 0.0, -1.0]), blk)
    assert len(buf) == HEADER_SIZE + 8 * 7
    msg, reason = decode_state(buf, n_drones=N, t_now_s=12.345)
    assert reason is None
    assert (msg.drone_id, msg.seq, msg.t_s) == (2, 123456, 12.345)
    np.testing.assert_array_equal(msg.pos_ned_m, [1.5, -2.0, -30.0])
    np.testing.assert_array_equal(msg.vel_ned_mps, [0.5, 0.0, -1.0])
    np.testing.assert_array_equal(msg.block, blk)
    assert msg.size_bytes == len(buf)


@pytest.mark.parametrize("status", [STATUS_FLYING, STATUS_LANDED, STATUS_CRASHED])
def test_status_round_trip_and_reaches_the_neighbour(status):
    msg, reason = decode_state(_msg(status=status), N)
    assert reason is None and msg.status == status
    rx = BusReceiver(0, N, FLEET)
    rx.ingest_truth(encode_truth(1.0, np.zeros((N, 3))))
    assert rx.ingest(None, _msg(status=status), 1.0) is None
    rx.deliver(1.2)  # delivered strictly after the send time (plus the default latency)
    (nb,) = rx.neighbours(1.2)
    assert nb.status == status and nb.flying == (status == STATUS_FLYING)


def test_sender_status_crashed_wins():
    assert sender_status(False, False) == STATUS_FLYING
    assert sender_status(False, True) == STATUS_LANDED
    assert sender_status(True, True) == sender_status(True, False) == STATUS_CRASHED


def test_empty_block_round_trip():
    buf = encode_state(0, 0, 0.0, np.zeros(3), np.zeros(3), None)
    msg, reason = decode_state(buf, N)
    assert reason is None and msg.block.shape == (0,)


def test_encode_refuses_bad_local_state():
    with pytest.raises(ValueError):
        _msg(pos=(np.nan, 0, 0))
    with pytest.raises(ValueError):
        _msg(i=-1)
    with pytest.raises(ValueError):
        _msg(t=-1.0)


def _hostile_cases():
    """(reason, key, payload, t_now_s) for every reason in REJECT_REASONS."""
    good = _msg()
    big_k = struct.pack("<BBhId6dHB", 0x53, 2, 1, 0, 1.0, *([0.0] * 6), MAX_BLOCK_LEN + 1, 0)
    return [
        ("truncated", None, b"", 1.0),
        ("truncated", None, good[:-3], 1.0),
        ("truncated", None, good[: HEADER_SIZE - 1], 1.0),
        ("bad_magic", None, b"\x00garbage" * 20, 1.0),
        ("bad_magic", None, b"\xff", 1.0),
        ("bad_version", None, _msg(version=1, validate=False), 1.0),  # version 1 had no status byte
        ("bad_version", None, _msg(version=3, validate=False), 1.0),
        ("bad_status", None, _msg(status=3, validate=False), 1.0),
        ("bad_length", None, good + b"\x00", 1.0),
        ("block_too_long", None, big_k, 1.0),
        ("non_finite", None, _msg(pos=(np.nan, 0, 0), validate=False), 1.0),
        ("non_finite", None, _msg(vel=(0, np.inf, 0), validate=False), 1.0),
        ("non_finite", None, _msg(block=(1.0, -np.inf), validate=False), 1.0),
        ("non_finite", None, _msg(t=float("nan"), validate=False), 1.0),
        ("bad_time", None, _msg(t=-0.5, validate=False), 1.0),
        ("unknown_id", None, _msg(i=N), 1.0),
        ("unknown_id", None, _msg(i=-1, validate=False), 1.0),
        ("future", None, _msg(t=5.0), 1.0),
        ("bad_key", "swarm/other/drone/1/state", good, 1.0),
        ("bad_key", f"swarm/{FLEET}/drone/x/state", good, 1.0),
        ("key_mismatch", state_key(FLEET, 2), good, 1.0),
    ]


def test_every_reject_reason_is_counted_never_raised_never_applied():
    rx = BusReceiver(0, N, FLEET)
    cases = _hostile_cases()
    for reason, key, payload, t_now in cases:
        assert rx.ingest(key, payload, t_now) == reason, reason
    # replay: a valid message, then the same one again
    assert rx.ingest(state_key(FLEET, 1), _msg(seq=3), 1.0) is None
    assert rx.ingest(state_key(FLEET, 1), _msg(seq=3), 1.0) == "replay"
    expected = {r: 0 for r in REJECT_REASONS}
    for reason, *_ in cases:
        expected[reason] += 1
    expected["replay"] += 1
    assert rx.counters.invalid == expected
    assert all(expected[r] > 0 for r in REJECT_REASONS), "a reason is not exercised"
    # only the one good message was queued and delivered
    assert rx.deliver(1.0) == 0  # never delivered in the tick it was sent in
    assert rx.deliver(1.02) == 1
    assert rx.counters.links["sent"].tolist() == [0, 1, 0]
    assert [nb.drone_id for nb in rx.neighbours(1.02)] == [1]


def test_future_tolerance_accepts_small_skew():
    msg, reason = decode_state(_msg(t=1.5), N, t_now_s=1.0, future_tol_s=1.0)
    assert reason is None and msg is not None


def test_random_garbage_never_raises():
    rng = np.random.default_rng(1)
    rx = BusReceiver(0, N, FLEET)
    good = _msg()
    for k in range(3000):
        if k % 2:
            buf = rng.bytes(int(rng.integers(0, 200)))
        else:  # flip bytes of a valid message
            b = bytearray(good)
            for _ in range(int(rng.integers(1, 4))):
                b[int(rng.integers(0, len(b)))] = int(rng.integers(0, 256))
            buf = bytes(b)
        rx.ingest(state_key(FLEET, 1), buf, 1.0)
    # most of the 3000 are rejected, each counted under one reason (a flip inside a float field may
    # still decode: those are delivered and must be finite)
    assert sum(rx.counters.invalid.values()) > 1500, rx.counters.invalid
    rx.deliver(10.0)
    for nb in rx.neighbours(1.0):
        assert np.all(np.isfinite(nb.pos_ned_m)) and np.all(np.isfinite(nb.block))


def test_parse_state_key():
    assert parse_state_key("swarm/t1/drone/12/state", "t1") == 12
    assert parse_state_key("swarm/t1/drone/12/stats", "t1") is None
    assert parse_state_key("swarm/t1/drone/-1/state", "t1") is None


def test_truth_round_trip_and_rejections():
    pos = np.arange(9.0).reshape(3, 3)
    (t, p), r = decode_truth(encode_truth(2.5, pos), 3)
    assert r is None and t == 2.5
    np.testing.assert_array_equal(p, pos)
    assert decode_truth(b"", 3)[1] == "truncated"
    assert decode_truth(encode_truth(2.5, pos)[:-1], 3)[1] == "truncated"
    assert decode_truth(encode_truth(2.5, pos) + b"x", 3)[1] == "bad_length"
    assert decode_truth(encode_truth(2.5, pos), 4)[1] == "bad_n"
    assert decode_truth(b"S" + encode_truth(2.5, pos)[1:], 3)[1] == "bad_magic"
    bad = pos.copy()
    bad[1, 1] = np.nan
    assert decode_truth(encode_truth(2.5, bad), 3)[1] == "non_finite"
    rx = BusReceiver(0, 3, FLEET)
    assert rx.ingest_truth(encode_truth(2.5, pos))
    assert not rx.ingest_truth(encode_truth(2.0, pos))
    assert not rx.ingest_truth(b"junk")
    assert rx.counters.truth_invalid["not_monotonic"] == 1
    assert rx.counters.truth_invalid["truncated"] == 1


def test_encode_state_bytes_are_the_documented_layout():
    """The one-concatenation encoder against the wire layout written out field by field: header
    <BBhId6dHB (magic, version, id, seq, t, pos, vel, block length, status), then the block as <f8."""
    from swarm_wire.codec import STATE_MAGIC, STATE_VERSION

    rng = np.random.default_rng(4)
    for k in (0, 1, 9, 40):
        pos, vel, blk = rng.normal(size=3), rng.normal(size=3), rng.normal(size=k)
        want = struct.pack("<BBhId6dHB", STATE_MAGIC, STATE_VERSION, 7, 123, 4.5, *pos, *vel, k, 1)
        want += struct.pack(f"<{k}d", *blk)
        assert encode_state(7, 123, 4.5, pos, vel, blk if k else None, 1) == want
        # lists, column vectors and integer arrays are the same numbers
        assert encode_state(7, 123, 4.5, pos.tolist(), vel.reshape(3, 1), blk.tolist() if k else None, 1) == want
    ints = encode_state(1, 1, 1.0, np.array([1, 2, 3]), np.zeros(3), np.array([4, 5]))
    assert ints == encode_state(1, 1, 1.0, [1.0, 2.0, 3.0], [0.0, 0.0, 0.0], [4.0, 5.0])
    for bad in ((np.zeros(4), np.zeros(3)), (np.zeros(3), np.zeros(2)), (["a", "b", "c"], np.zeros(3))):
        with pytest.raises(ValueError):
            encode_state(0, 0, 0.0, *bad)


def test_truth_size_is_the_snapshot_s_drone_count_or_none():
    import numpy as np

    from swarm_wire.truth import encode_truth, truth_size

    buf = encode_truth(1.5, np.zeros((7, 3)))
    assert truth_size(buf) == 7
    assert truth_size(buf[:-1]) is None and truth_size(b"") is None  # torn
    assert truth_size(b"\x00" + buf[1:]) is None  # not a truth snapshot


@pytest.mark.parametrize("k", [0, 1, 9, MAX_BLOCK_LEN + 1])
def test_encode_states_equals_encode_state_per_message(k: int) -> None:
    """The batch runner's packing of all due messages at once: the same bytes as encode_state per
    row, None where encode_state raises ValueError (non-finite, ids / seqs / status out of range)."""
    from swarm_wire.codec import encode_states

    rng = np.random.default_rng(k)
    nb = 24
    pos, vel, blk = rng.normal(size=(nb, 3)), rng.normal(size=(nb, 3)), rng.normal(size=(nb, k))
    pos[3, 1], vel[4, 0], pos[5, 2], vel[6, 1] = np.nan, np.inf, -0.0, -np.inf
    if k:
        blk[7, 0], blk[8, -1] = np.nan, -0.0
    ids = list(range(nb))
    ids[9], ids[10] = 32768, -1
    seqs = rng.integers(0, 2**32, nb).tolist()
    seqs[11], seqs[12], seqs[13] = 2**32, -1, 2**32 - 1
    status = [STATUS_FLYING, STATUS_LANDED, STATUS_CRASHED] * (nb // 3)
    status[14] = 3
    for t in (12.5, 0.0, -1.0, float("nan")):
        got = encode_states(ids, seqs, t, pos, vel, blk, status)
        for b in range(nb):
            try:
                want = encode_state(ids[b], seqs[b], t, pos[b], vel[b], blk[b], status[b])
            except ValueError:
                want = None
            assert got[b] == want, (t, b)
        if t == 12.5 and k <= MAX_BLOCK_LEN:
            assert sum(g is not None for g in got) == nb - (9 if k else 8)
