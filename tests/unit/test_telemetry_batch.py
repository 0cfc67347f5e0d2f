"""The batched telemetry path (PayloadPacker, frame_many, MavlinkEndpoints._send_streams) is
bit-identical to packing and framing one message at a time (struct, Encoder)."""

from __future__ import annotations

import os
import struct
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from simulator.mavlink import PARAM_DEFS
from simulator.mavlink.endpoint import MavlinkEndpoints
from simulator.mavlink.framing import Encoder, Parser, PayloadPacker, frame_many
from simulator.mavlink.telemetry import (
    ARRAY_BUILDERS,
    MSG_CLASS,
    STATE_BUILDERS,
    STREAMS,
    _clamp_int,
    clamp_int_array,
    sensor_payloads,
)
from simulator.sim import Simulation
from simulator.worlds.registry import load_world, make_world

EDGE_FLOATS = [0.0, -0.0, 1.5, np.nan, np.inf, -np.inf, 3.4028234e38, 3.4028236e38, 1e39, -1e39, 1e-46, 7e9]
ROOT = Path(__file__).resolve().parents[2]
PORT_BASE = int(os.environ.get("SWARM_TEST_PORT_BASE", 12000 + (os.getpid() % 400) * 20)) + 14


def _random_cols(codes: list[str], n: int, rng: np.random.Generator) -> list:
    cols: list = []
    for code in codes:
        if code in "fd":
            v = rng.normal(scale=100.0, size=n)
            v[: len(EDGE_FLOATS)] = EDGE_FLOATS[:n]
            cols.append(v if rng.random() < 0.8 else float(rng.normal()))
        else:
            info = np.iinfo({"B": np.uint8, "b": np.int8, "H": np.uint16, "h": np.int16, "I": np.uint32,
                             "i": np.int32, "Q": np.uint64, "q": np.int64}[code])
            lo, hi = max(int(info.min), -2**62), min(int(info.max), 2**62)
            v = rng.integers(lo, hi, size=n, endpoint=True, dtype=np.int64)
            edges = [int(info.min) - 1, int(info.min), int(info.max), int(info.max) + 1]
            v[-4:] = [e if -2**63 <= e < 2**63 else 0 for e in edges]
            cols.append(v)
    return cols


@pytest.mark.parametrize("cls", [MSG_CLASS[m] for m in ARRAY_BUILDERS] + [M.MAVLink_battery_status_message])
def test_payload_packer_matches_struct(cls):
    """Every row struct can pack gets struct's bytes; every row struct refuses is flagged."""
    rng = np.random.default_rng(cls.id)
    packer = PayloadPacker(cls)
    n = 40
    for _ in range(5):
        cols = _random_cols(packer.codes, n, rng)
        pay, ok = packer.pack(cols, n)
        for r in range(n):
            row = [c[r] if isinstance(c, np.ndarray) else c for c in cols]
            try:
                ref = cls.unpacker.pack(*row)
            except (struct.error, OverflowError):
                assert not ok[r], (cls.__name__, r, row)
                continue
            assert ok[r] and pay[r].tobytes() == ref, (cls.__name__, r)


def test_payload_packer_refuses_what_it_cannot_pack():
    with pytest.raises(ValueError):
        PayloadPacker(M.MAVLink_statustext_message)  # a char field
    packer = PayloadPacker(M.MAVLink_attitude_message)
    with pytest.raises(TypeError):
        packer.pack([np.zeros(2)] * 7, 2)  # time_boot_ms given floats
    with pytest.raises(ValueError):
        packer.pack([0] * 6, 2)


def test_clamp_int_array_matches_scalar():
    v = np.array(EDGE_FLOATS + [-32768.5, 32767.5, -2.7, 2.7, 1e12, -1e12])
    for lo, hi in ((-32768, 32767), (-2**31, 2**31 - 1), (0, 65534)):
        assert clamp_int_array(v, lo, hi).tolist() == [_clamp_int(float(x), lo, hi) for x in v]


def test_frame_many_matches_encoder():
    """Mixed message types, zero tails (MAVLink 2 truncation, an all-zero payload), three links
    whose sequence numbers wrap."""
    rng = np.random.default_rng(5)
    classes = [M.MAVLink_attitude_message, M.MAVLink_heartbeat_message, M.MAVLink_highres_imu_message,
               M.MAVLink_global_position_int_message]
    links = [Parser(None, srcSystem=s, srcComponent=1) for s in (1, 7, 200)]
    for mav, s0 in zip(links, (250, 0, 255), strict=True):
        mav.seq = s0
    seq = np.array([mav.seq for mav in links], dtype=np.uint8)
    encs = [Encoder(mav) for mav in links]
    pays, cls_of, link_of = [], [], []
    for e in range(300):
        cls = classes[e % len(classes)]
        p = bytearray(rng.integers(0, 256, size=cls.unpacker.size, dtype=np.uint8).tobytes())
        cut = int(rng.integers(0, len(p) + 1))
        p[cut:] = bytes(len(p) - cut)
        pays.append(bytes(p))
        cls_of.append(cls)
        link_of.append(int(rng.integers(0, 3)))
    lens = np.array([len(p) for p in pays])
    offs = np.concatenate(([0], np.cumsum(lens)[:-1]))
    stamps = np.frombuffer(b"".join(struct.pack(">Q", 10**15 + lk) for lk in range(3)), dtype=np.uint8)
    buf, off, logged = frame_many(np.frombuffer(b"".join(pays), dtype=np.uint8), offs, lens, [c.id for c in cls_of],
                                  [c.crc_extra for c in cls_of], link_of, seq, [1, 7, 200], [1, 1, 1], stamps)
    raw, rec = buf.tobytes(), logged.tobytes()
    for e, (p, cls, lk) in enumerate(zip(pays, cls_of, link_of, strict=True)):
        frame = encs[lk].pack_raw(cls, p)
        assert raw[off[e]:off[e + 1]] == frame, e
        assert rec[off[e] + 8 * e:off[e + 1] + 8 * (e + 1)] == struct.pack(">Q", 10**15 + lk) + frame, e  # tlog record
    assert seq.tolist() == [mav.seq for mav in links]


def _reference_frames(ep: MavlinkEndpoints, batch, due: np.ndarray, sensors, t_s: float, seqs: list[int]):
    """What queuing one message at a time gives: each due (drone, stream) in row-major order,
    built by the one-row builder or sensor_payloads and framed by an Encoder."""
    rows = np.flatnonzero(due[:, [not s.sensor for s in STREAMS]].any(axis=1)).tolist()
    out: dict[int, tuple[list[bytes], int]] = {}
    for i in sorted(set(np.nonzero(due)[0].tolist())):
        mav = Parser(None, srcSystem=i + 1, srcComponent=1)
        mav.seq = seqs[i]
        enc = Encoder(mav)
        frames = []
        for k in np.flatnonzero(due[i]).tolist():
            s = STREAMS[k]
            if s.sensor:
                try:
                    items = sensor_payloads(s.sensor, sensors[s.sensor][i], t_s, ep.origin, batch.pos[rows.index(i)]
                                            if i in rows else None)
                except Exception:
                    continue
            else:
                vals = STATE_BUILDERS[s.msg_id](batch, rows.index(i))
                items = [] if vals is None else [(MSG_CLASS[s.msg_id], vals)]
            for cls, vals in items:
                try:
                    frames.append(enc.pack(cls, vals))
                except (struct.error, OverflowError, TypeError, ValueError):
                    pass
        out[i] = frames, mav.seq
    return out


@pytest.mark.filterwarnings("ignore:invalid value encountered in cast")  # to_global of the 1e39 position
def test_send_streams_matches_one_message_at_a_time():
    """A leader world (FOLLOW_TARGET from the sensor), 4 drones flying, 1.2 s of telemetry ticks
    (50 Hz ticks and the 1 Hz / 5 Hz ones that mix in the other streams), a broken sensor reading
    and a position that overflows float32: per drone the same frames, in the same order, with the
    same sequence numbers as the reference, and the failures counted."""
    n = 4
    given = load_world(str(ROOT / "scenarios" / "flock50.toml"))
    sim = Simulation(n, make_world(given.config, n, 2, given.source), seed=2, extra_param_defs=PARAM_DEFS)
    ep = MavlinkEndpoints(sim.autopilot, base_port=PORT_BASE, seed=2)
    captured = []
    real_batch = ep._batch

    def recording_batch(rows, t_s, model):
        b = real_batch(rows, t_s, model)
        captured.append(b)
        return b

    ep._batch = recording_batch
    ap = sim.autopilot
    for i in range(n):
        ap.arm(i)
        ap.takeoff(i, 3.0)
    try:
        next_send, sensors, checked = 0.0, {}, 0
        while sim.t_s < 1.2:
            sim.step()
            t = sim.t_s
            if t + 1e-9 < next_send:
                continue
            next_send = t + 0.004
            sensors = {k: dict(v) for k, v in sim.sensors().items()}
            if 0.5 < t < 0.6:
                sensors["leader"][1] = np.zeros(4)  # a wrong-sized reading: bad_sensor, no frame
            if 0.7 < t < 0.8:
                sim.physics.pos_ned_m[2, 0] = 1e39  # LOCAL_POSITION_NED cannot carry it: encode_errors
            due = ep._schedule.due(t)
            present = np.zeros_like(due)
            present[:, [not s.sensor for s in STREAMS]] = True
            for kind, per in sensors.items():
                col = next((k for k, s in enumerate(STREAMS) if s.sensor == kind), None)
                if col is not None:
                    present[list(per), col] = True
            due &= present
            if not due.any():
                continue
            seqs = [d.mav.seq for d in ep._drones]
            for d in ep._drones:
                d.out.clear()
                d.out_frames = 0
            captured.clear()
            ep._send_streams(t, due, sensors)
            ref = _reference_frames(ep, captured[0], due, sensors, t, seqs)
            for i, (frames, seq_after) in ref.items():
                d = ep._drones[i]
                assert b"".join(d.out) == b"".join(frames) and d.out_frames == len(frames), (t, i)
                assert all(len(c) <= ep.max_datagram_bytes for c in d.out)
                assert ep._drones[i].mav.seq == seq_after, (t, i)
            ep._schedule.advance(due, t)
            checked += 1
            if 0.7 < t < 0.8:
                sim.physics.pos_ned_m[2, 0] = 0.0
        assert checked >= 60
        assert ep.counters(1)["bad_sensor"] > 0 and ep.counters(2)["encode_errors"] > 0
    finally:
        ep.close()


def test_cross_matches_numpy():
    """rotate_world_to_body's cross product gives np.cross's bits."""
    from simulator.mavlink.telemetry import _cross

    rng = np.random.default_rng(0)
    for scale in (1e-6, 1.0, 1e6):
        a, b = rng.normal(size=(50, 3)) * scale, rng.normal(size=(50, 3))
        assert np.array_equal(np.cross(a, b), _cross(a, b))


def test_more_drones_than_system_ids_is_refused():
    """sysid i + 1 is one byte: a 256th drone cannot have an endpoint (it used to fail every frame)."""
    sim = Simulation(256, seed=0, extra_param_defs=PARAM_DEFS)
    with pytest.raises(ValueError, match="at most 255"):
        MavlinkEndpoints(sim.autopilot, base_port=PORT_BASE)


def test_euler_and_mag_match_their_references():
    """StateBatch's compiled attitude terms give euler_zyx's and rotate_world_to_body's bits, also
    for non-unit quaternions (pitch argument clipped), signed zeros and a NaN row."""
    from simulator.mavlink.telemetry import MAG_NED_GAUSS, euler_and_mag, euler_zyx, rotate_world_to_body

    rng = np.random.default_rng(5)
    q = rng.normal(size=(20_000, 4))
    q[:10_000] /= np.linalg.norm(q[:10_000], axis=1, keepdims=True)
    q[-3:] = [[1.0, -0.0, 0.0, -0.0], [0.0, 1.0, 0.0, 0.0], [np.nan, 0.0, 0.0, 0.0]]
    eul, mag = euler_and_mag(q)
    with np.errstate(invalid="ignore"):
        ref_eul = euler_zyx(q)
    ref_mag = rotate_world_to_body(q, np.broadcast_to(np.array(MAG_NED_GAUSS), (q.shape[0], 3)))
    assert np.array_equal(eul, ref_eul, equal_nan=True)
    assert np.array_equal(mag, ref_mag, equal_nan=True)


def test_stamp_many_is_stamp_per_link(tmp_path):
    """A tick's stamps in one call: the bytes and writer state of one `stamp` per link, a None link
    8 zero bytes, a link whose last frame was later keeps that time (stamps never go back)."""
    from simulator.mavlink.tlog import TlogWriter, stamp_many

    def writers(tag: str) -> list:
        ws = [TlogWriter(tmp_path / f"{tag}{k}.tlog", 1.7e9) for k in range(4)]
        ws[2].stamp(5.0)  # this link logged a frame at t = 5 s already
        return [ws[0], None, ws[2], ws[3], ws[1]]

    a, b = writers("a"), writers("b")
    for t in (1.0, 1.0, 2.5, 6.0):
        ref = b"".join(w.stamp(t) if w is not None else bytes(8) for w in a)
        assert stamp_many(b, t) == ref
        assert [w._last_us for w in a if w is not None] == [w._last_us for w in b if w is not None]
    for w in a + b:
        if w is not None:
            w.close()
