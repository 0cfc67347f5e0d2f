"""Versioned binary codec for neighbour-bus state messages (struct, little-endian, never pickle).

Layout of a STATE payload (version 2), 67 bytes + 8 bytes per block element::

    offset size type     field
    0      1    u8       magic 0x53 ('S', the message kind)
    1      1    u8       version (2; version 1 had no status byte and is rejected as bad_version)
    2      2    i16      drone_id (signed so a negative id is representable and rejected)
    4      4    u32      seq, per-sender sequence number (starts at 0, +1 per published message)
    8      8    f64      t_s, sim time at which the sender published, seconds
    16     24   3 x f64  pos_ned_m
    40     24   3 x f64  vel_ned_mps
    64     2    u16      k = block length (number of float64 elements)
    66     1    u8       status of the sender: 0 flying, 1 landed (on the ground or disarmed), 2 crashed
    67     8k   k x f64  controller-specific block

The status lets receivers drop landed and crashed drones from their consensus terms while still
seeing them as obstacles (issue 12: the swarm followed frozen wrecks' altitude).

Decoding never raises: every failure returns a reason string from `REJECT_REASONS` so that the
receiver can count it. Nothing that fails validation is ever applied.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

STATE_MAGIC = 0x53
STATE_VERSION = 2
STATUS_FLYING, STATUS_LANDED, STATUS_CRASHED = 0, 1, 2
STATUS_NAMES = ("flying", "landed", "crashed")


def sender_status(crashed: bool, on_ground: bool) -> int:
    """The status byte from what a drone knows of itself (crashed wins over on the ground)."""
    return STATUS_CRASHED if crashed else STATUS_LANDED if on_ground else STATUS_FLYING

MAX_BLOCK_LEN = 1024  # float64 elements; bigger is rejected as "block_too_long"

_HEADER = struct.Struct("<BBhId6dHB")
HEADER_SIZE = _HEADER.size  # 67

# Every reason a decoded (or transport-level) message can be rejected for, in a fixed order.
REJECT_REASONS: tuple[str, ...] = (
    "truncated",  # shorter than the header or than header + block
    "bad_magic",  # first byte is not STATE_MAGIC (garbage or another message kind)
    "bad_version",  # magic fine, version unknown
    "bad_length",  # trailing bytes after the declared block
    "block_too_long",  # declared block length > MAX_BLOCK_LEN
    "non_finite",  # NaN/Inf in time, position, velocity or block
    "bad_time",  # negative sim time
    "unknown_id",  # drone_id < 0 or >= n_drones
    "future",  # t_s > receiver sim time + future tolerance
    "bad_key",  # key expression does not parse as swarm/<fleet>/drone/<id>/state
    "key_mismatch",  # id in the key differs from the id in the payload
    "replay",  # seq not increasing and time not increasing (duplicate or replayed message)
    "bad_status",  # status byte not one of STATUS_NAMES
)


@dataclass(frozen=True)
class StateMsg:
    """A validated state message."""

    drone_id: int
    seq: int
    t_s: float
    pos_ned_m: np.ndarray  # (3,) float64
    vel_ned_mps: np.ndarray  # (3,) float64
    block: np.ndarray  # (k,) float64
    size_bytes: int  # payload size on the wire, for the bandwidth emulation
    status: int = STATUS_FLYING  # STATUS_FLYING / STATUS_LANDED / STATUS_CRASHED


_F8 = np.dtype("<f8")
_NO_BLOCK = np.zeros(0)
_NO_BLOCK.flags.writeable = False


def encode_state(
    drone_id: int,
    seq: int,
    t_s: float,
    pos_ned_m: np.ndarray,
    vel_ned_mps: np.ndarray,
    block: np.ndarray | None = None,
    status: int = STATUS_FLYING,
    *,
    validate: bool = True,
    version: int = STATE_VERSION,
    magic: int = STATE_MAGIC,
) -> bytes:
    """Pack one state message. With validate=True (default) bad local input raises ValueError.

    validate=False / version / magic exist so tests can build hostile payloads. One concatenation
    and one finiteness check for all numbers (a companion host packs 1,000 of these a second).
    """
    pos, vel = np.ravel(pos_ned_m), np.ravel(vel_ned_mps)
    blk = _NO_BLOCK if block is None else np.ravel(block)
    if pos.size != 3 or vel.size != 3:
        raise ValueError(f"position and velocity need 3 numbers each, got {pos.size} and {vel.size}")
    try:
        vals = np.concatenate((pos, vel, blk), dtype=np.float64)
    except TypeError:  # e.g. strings: not numbers
        raise ValueError("position, velocity and block must be numbers") from None
    if validate:
        if not (0 <= drone_id <= 32767):
            raise ValueError(f"drone_id {drone_id} out of range")
        if not (0 <= seq < 2**32):
            raise ValueError(f"seq {seq} out of range")
        if not (math.isfinite(t_s) and t_s >= 0.0):
            raise ValueError(f"bad t_s {t_s}")
        if not np.isfinite(vals).all():
            raise ValueError("non-finite position, velocity or block")
        if blk.size > MAX_BLOCK_LEN:
            raise ValueError(f"block of {blk.size} > {MAX_BLOCK_LEN} elements")
        if status not in (STATUS_FLYING, STATUS_LANDED, STATUS_CRASHED):
            raise ValueError(f"bad status {status}")
    head = _HEADER.pack(magic, version, drone_id, seq, t_s, *vals[:6].tolist(), blk.size, status)
    return head + vals[6:].astype(_F8, copy=False).tobytes()


_RECORDS: dict[int, np.dtype] = {}  # block length -> the packed record of one message


def _record_dtype(k: int) -> np.dtype:
    """One message as a packed numpy record, byte for byte `_HEADER` + k little-endian doubles."""
    dt = _RECORDS.get(k)
    if dt is None:
        dt = _RECORDS[k] = np.dtype([("magic", "u1"), ("version", "u1"), ("id", "<i2"), ("seq", "<u4"), ("t", "<f8"),
                                     ("vals", "<f8", (6,)), ("k", "<u2"), ("status", "u1"), ("blk", "<f8", (k,))])
        assert dt.itemsize == HEADER_SIZE + 8 * k
    return dt


def encode_states(
    drone_ids: Sequence[int],
    seqs: Sequence[int],
    t_s: float,
    pos_ned_m: np.ndarray,
    vel_ned_mps: np.ndarray,
    blocks: np.ndarray,
    statuses: Sequence[int],
) -> list[bytes | None]:
    """`encode_state` of B messages sent at one time t_s at once: row b is the payload of
    ``encode_state(drone_ids[b], seqs[b], t_s, pos_ned_m[b], vel_ned_mps[b], blocks[b], statuses[b])``,
    the same bytes, or None where that call raises ValueError. pos / vel (B, 3), blocks (B, k)."""
    pos = np.asarray(pos_ned_m, dtype=np.float64)
    vel = np.asarray(vel_ned_mps, dtype=np.float64)
    blk = np.asarray(blocks, dtype=np.float64)
    nb = len(drone_ids)
    if pos.shape != (nb, 3) or vel.shape != (nb, 3) or blk.ndim != 2 or blk.shape[0] != nb or len(seqs) != nb \
            or len(statuses) != nb:
        raise ValueError("encode_states: need (B, 3) positions and velocities, (B, k) blocks, B ids, seqs, statuses")
    k = blk.shape[1]
    ids = np.asarray(drone_ids, dtype=np.int64).reshape(nb)
    sq = np.asarray(seqs, dtype=np.int64).reshape(nb)
    st = np.asarray(statuses, dtype=np.int64).reshape(nb)
    good = np.isfinite(pos).all(axis=1) & np.isfinite(vel).all(axis=1) & np.isfinite(blk).all(axis=1)
    good &= (ids >= 0) & (ids <= 32767) & (sq >= 0) & (sq < 2**32)
    good &= (st == STATUS_FLYING) | (st == STATUS_LANDED) | (st == STATUS_CRASHED)
    if not (math.isfinite(t_s) and t_s >= 0.0) or k > MAX_BLOCK_LEN:
        good[:] = False
    rec = np.zeros(nb, dtype=_record_dtype(k))
    rec["magic"] = STATE_MAGIC
    rec["version"] = STATE_VERSION
    rec["id"] = np.where(good, ids, 0)
    rec["seq"] = np.where(good, sq, 0)
    rec["t"] = t_s
    rec["vals"][:, :3] = pos
    rec["vals"][:, 3:] = vel
    rec["k"] = k
    rec["status"] = np.where(good, st, 0)
    rec["blk"] = blk
    raw = rec.tobytes()
    size = rec.dtype.itemsize
    return [raw[b * size:(b + 1) * size] if g else None for b, g in enumerate(good.tolist())]


_new = object.__new__
_frombuffer = np.frombuffer
_BLOCK_STRUCTS: dict[int, struct.Struct] = {}  # k -> "<kd", compiled on first use


def _block_struct(k: int) -> struct.Struct:
    st = _BLOCK_STRUCTS.get(k)
    if st is None:
        st = _BLOCK_STRUCTS[k] = struct.Struct(f"<{k}d")
    return st


def decode_state(
    buf: bytes,
    n_drones: int,
    t_now_s: float | None = None,
    future_tol_s: float = 1.0,
) -> tuple[StateMsg | None, str | None]:
    """Validate and unpack. Returns (msg, None) or (None, reason); never raises.

    t_now_s is the receiver's sim time; a message stamped later than t_now_s + future_tol_s is
    rejected as "future" (the tolerance absorbs the normal skew between processes' sim clocks).
    t_now_s None skips that check (shared decode: `BusReceiver.ingest_msg` does it per receiver).

    The arrays of the returned message are READ-ONLY zero-copy views of `buf` (bytes), so one
    decoded message can be shared by many receivers and neighbour tables.
    """
    try:
        size = len(buf)
        if size < HEADER_SIZE:
            if size >= 1 and buf[0] != STATE_MAGIC:
                return None, "bad_magic"
            if size >= 2 and buf[1] != STATE_VERSION:
                return None, "bad_version"
            return None, "truncated"
        magic, version, drone_id, seq, t_s, px, py, pz, vx, vy, vz, k, status = _HEADER.unpack_from(buf, 0)
        if magic != STATE_MAGIC:
            return None, "bad_magic"
        if version != STATE_VERSION:
            return None, "bad_version"
        if k > MAX_BLOCK_LEN:
            return None, "block_too_long"
        need = HEADER_SIZE + 8 * k
        if size != need:
            return None, "truncated" if size < need else "bad_length"
        # finiteness: a sum of finite values minus itself is 0; NaN/Inf (or an overflowing sum of
        # huge finite values, re-checked exactly) is not
        s = t_s + px + py + pz + vx + vy + vz
        if s - s != 0.0 and not all(map(math.isfinite, (t_s, px, py, pz, vx, vy, vz))):
            return None, "non_finite"
        if k:
            vals = _block_struct(k).unpack_from(buf, HEADER_SIZE)
            s = sum(vals)
            if s - s != 0.0 and not all(map(math.isfinite, vals)):
                return None, "non_finite"
        if t_s < 0.0:
            return None, "bad_time"
        if status > STATUS_CRASHED:
            return None, "bad_status"
        if drone_id < 0 or drone_id >= n_drones:
            return None, "unknown_id"
        if t_now_s is not None and t_s > t_now_s + future_tol_s:
            return None, "future"
        if not isinstance(buf, bytes):
            buf = bytes(buf)  # views must not alias a mutable buffer
        tpv = _frombuffer(buf, _F8, 7, 8)  # positional args: ~2x faster than keywords
        block = _frombuffer(buf, _F8, k, HEADER_SIZE) if k else _NO_BLOCK
        msg = _new(StateMsg)  # frozen-dataclass __init__ costs ~2x; same fields, same object
        msg.__dict__.update(
            drone_id=drone_id, seq=seq, t_s=t_s, pos_ned_m=tpv[1:4], vel_ned_mps=tpv[4:7], block=block, size_bytes=size,
            status=status,
        )
        return msg, None
    except Exception:  # hostile input must never escape as an exception
        return None, "bad_length"


def state_key(fleet: str, drone_id: int) -> str:
    """Key expression on which drone `drone_id` publishes its state."""
    return f"swarm/{fleet}/drone/{drone_id}/state"


def stats_key(fleet: str, drone_id: int) -> str:
    """Key expression on which drone `drone_id` publishes its bus counters (JSON, ~1 Hz)."""
    return f"swarm/{fleet}/drone/{drone_id}/stats"


def truth_key(fleet: str) -> str:
    """Key expression on which the simulator publishes ground truth (radio emulation only)."""
    return f"swarm/{fleet}/truth"


def parse_state_key(key: str, fleet: str) -> int | None:
    """Drone id from 'swarm/<fleet>/drone/<id>/state', or None if the key does not match."""
    parts = key.split("/")
    if len(parts) != 5 or parts[0] != "swarm" or parts[1] != fleet or parts[2] != "drone":
        return None
    if parts[4] != "state" or not parts[3].isdigit() or len(parts[3]) > 6:
        return None
    return int(parts[3])


def check_fleet_name(fleet: str) -> str:
    """Fleet names go into key expressions: letters, digits, '_' and '-' only."""
    if not fleet or not all(c.isalnum() or c in "_-" for c in fleet) or not fleet.isascii():
        raise ValueError(f"bad fleet name {fleet!r}: use [A-Za-z0-9_-]+")
    return fleet
