"""The simulator's barrier status: which drones have a companion attached, which it no longer waits for.

The simulator puts one on `swarm/<fleet>/sim/barrier` whenever either set changes and every
BARRIER_PERIOD_S of wall time (so a host that reconnects learns it, and so that its arrival tells
a host that its Zenoh path to the simulator works). Companion hosts read it to stop waiting for
a peer host whose drones the simulator no longer waits for either: one absent host then costs
the fleet one timeout (the simulator's), not one per layer that waits for it. A GCS on another
host reads `attached` to know every companion is in (it cannot read `fleet up`'s state file).

BARRIER payload (version 1), 16 + 2 ceil(n / 8) bytes, little-endian::

    0   u8      magic 0x42 ('B')
    1   u8      version (1)
    2   u16     flags (bit 0: the clock is held)
    4   u32     n drones
    8   f64     t_s, sim time of the status
    16  bytes   absent mask, bit i (little bit order) = drone i is not waited for
    ..  bytes   attached mask, bit i = drone i's companion has answered (a setpoint accepted)
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

import numpy as np

from swarm_wire.codec import check_fleet_name

BARRIER_MAGIC = 0x42
BARRIER_VERSION = 1
BARRIER_PERIOD_S = 0.5
FLAG_HELD = 1
_HEAD = struct.Struct("<BBHId")
MAX_DRONES = 1 << 20


def barrier_key(fleet: str) -> str:
    return f"swarm/{check_fleet_name(fleet)}/sim/barrier"


@dataclass(frozen=True)
class BarrierStatus:
    t_s: float
    held: bool
    absent: frozenset[int]
    attached: frozenset[int]


def encode_barrier(t_s: float, held: bool, absent_mask: np.ndarray, attached_mask: np.ndarray) -> bytes:
    absent = np.asarray(absent_mask, dtype=bool).ravel()
    attached = np.asarray(attached_mask, dtype=bool).ravel()
    if absent.size != attached.size:
        raise ValueError(f"absent ({absent.size}) and attached ({attached.size}) masks differ in length")
    bits = np.packbits(absent, bitorder="little").tobytes() + np.packbits(attached, bitorder="little").tobytes()
    return _HEAD.pack(BARRIER_MAGIC, BARRIER_VERSION, FLAG_HELD if held else 0, absent.size, float(t_s)) + bits


def decode_barrier(buf: bytes) -> BarrierStatus | None:
    """The status, or None for anything malformed (never raises)."""
    if len(buf) < _HEAD.size:
        return None
    magic, version, flags, n, t_s = _HEAD.unpack_from(buf, 0)
    nb = (n + 7) // 8
    if (magic != BARRIER_MAGIC or version != BARRIER_VERSION or not 0 < n <= MAX_DRONES
            or len(buf) != _HEAD.size + 2 * nb or not math.isfinite(t_s)):
        return None
    raw = np.frombuffer(buf, np.uint8, offset=_HEAD.size)
    absent = np.unpackbits(raw[:nb], count=n, bitorder="little")
    attached = np.unpackbits(raw[nb:], count=n, bitorder="little")
    return BarrierStatus(float(t_s), bool(flags & FLAG_HELD), frozenset(np.flatnonzero(absent).tolist()),
                         frozenset(np.flatnonzero(attached).tolist()))
