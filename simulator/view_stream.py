"""The simulator's view stream: full ground truth for a viewer (`gcs view`), never for controllers.

The radio emulation's truth stream (swarm_wire/truth.py) carries positions only; a 3-D view also
needs each drone's attitude, mode and crash flag and the world's truth (leader state, ring
progress, obstacle clearance). This stream carries them on `swarm/<fleet>/sim/view` at the truth
rate, and only while a subscriber is attached (Zenoh matching status): with no viewer the
simulator pays one boolean check per truth tick. Publishing reads the simulation and changes
nothing, so lockstep results do not depend on a viewer.

Frames: world NED metres, m/s; quaternions wxyz body FRD -> world NED (as truth.npz).

VIEW payload (version 1), little-endian::

    0   u8      magic 0x56 ('V')
    1   u8      version (1)
    2   u16     n drones
    4   f64     t_s, sim time
    12  u16     w, number of world arrays
    14  n*3 f4  pos_ned_m
        n*3 f4  vel_ned_mps
        n*4 f4  quat_wxyz
        n u1    mode (FlightMode value), n u1 armed, n u1 crashed
    then w times: u8 name length L, L bytes name (ASCII), u8 ndim, ndim x u16 shape, f8 data
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field
from typing import Any

import numpy as np

VIEW_MAGIC = 0x56
VIEW_VERSION = 1
_HEAD = struct.Struct("<BBHdH")
MAX_WORLD_ARRAYS = 32
MAX_WORLD_ELEMENTS = 1 << 16

VIEW_REJECT_REASONS: tuple[str, ...] = ("truncated", "bad_magic", "bad_version", "bad_length", "non_finite",
                                        "bad_world")


def view_key(fleet: str) -> str:
    """Key expression of the view stream (beside the clock's swarm/<fleet>/sim/clock)."""
    return f"swarm/{fleet}/sim/view"


@dataclass
class ViewFrame:
    """One instant of the simulation as a viewer draws it (the same fields truth.npz records)."""

    t_s: float
    pos_ned_m: np.ndarray  # (n, 3)
    vel_ned_mps: np.ndarray  # (n, 3)
    quat_wxyz: np.ndarray  # (n, 4)
    mode: np.ndarray  # (n,) FlightMode values
    armed: np.ndarray  # (n,) bool
    crashed: np.ndarray  # (n,) bool
    world: dict[str, np.ndarray] = field(default_factory=dict)  # World.truth()


def encode_view(f: ViewFrame) -> bytes:
    """Pack one frame (float32 state; world arrays float64 as recorded)."""
    n = int(np.shape(f.pos_ned_m)[0])
    world = [(k, np.asarray(v, dtype="<f8")) for k, v in f.world.items()]
    parts = [_HEAD.pack(VIEW_MAGIC, VIEW_VERSION, n, float(f.t_s), len(world)),
             np.asarray(f.pos_ned_m, dtype="<f4").tobytes(), np.asarray(f.vel_ned_mps, dtype="<f4").tobytes(),
             np.asarray(f.quat_wxyz, dtype="<f4").tobytes(), np.asarray(f.mode, dtype=np.uint8).tobytes(),
             np.asarray(f.armed, dtype=np.uint8).tobytes(), np.asarray(f.crashed, dtype=np.uint8).tobytes()]
    for name, arr in world:
        nb = name.encode("ascii")
        parts.append(struct.pack(f"<B{len(nb)}sB{arr.ndim}H", len(nb), nb, arr.ndim, *arr.shape))
        parts.append(arr.tobytes())
    return b"".join(parts)


def decode_view(buf: bytes) -> tuple[ViewFrame | None, str | None]:
    """Validate and unpack: (frame, None) or (None, reason in VIEW_REJECT_REASONS). Never raises."""
    try:
        if len(buf) < _HEAD.size:
            return None, "truncated"
        magic, version, n, t_s, w = _HEAD.unpack_from(buf, 0)
        if magic != VIEW_MAGIC:
            return None, "bad_magic"
        if version != VIEW_VERSION:
            return None, "bad_version"
        if w > MAX_WORLD_ARRAYS:
            return None, "bad_world"
        off = _HEAD.size
        need = off + n * (12 + 12 + 16 + 3)
        if len(buf) < need:
            return None, "truncated"

        def take(dtype: str, count: int) -> np.ndarray:
            nonlocal off
            a = np.frombuffer(buf, dtype, count, off)
            off += a.nbytes
            return a

        pos = take("<f4", 3 * n).reshape(n, 3).astype(float)
        vel = take("<f4", 3 * n).reshape(n, 3).astype(float)
        quat = take("<f4", 4 * n).reshape(n, 4).astype(float)
        mode = take("u1", n).copy()
        armed = take("u1", n).astype(bool)
        crashed = take("u1", n).astype(bool)
        if not (math.isfinite(t_s) and np.isfinite(pos).all() and np.isfinite(vel).all() and np.isfinite(quat).all()):
            return None, "non_finite"
        world: dict[str, np.ndarray] = {}
        for _ in range(w):
            ln = buf[off]
            name = bytes(buf[off + 1: off + 1 + ln]).decode("ascii")
            off += 1 + ln
            ndim = buf[off]
            shape = struct.unpack_from(f"<{ndim}H", buf, off + 1)
            off += 1 + 2 * ndim
            count = int(np.prod(shape)) if ndim else 1
            if count > MAX_WORLD_ELEMENTS or off + 8 * count > len(buf):
                return None, "bad_world"
            world[name] = take("<f8", count).reshape(shape).copy()
        if off != len(buf):
            return None, "bad_length"
        return ViewFrame(float(t_s), pos, vel, quat, mode, armed, crashed, world), None
    except (IndexError, ValueError, UnicodeDecodeError, struct.error):
        return None, "bad_world"


def frame_of(sim: Any) -> ViewFrame:
    """The current state of a simulator.sim.Simulation as a ViewFrame (copies)."""
    ph, ap = sim.physics, sim.autopilot
    return ViewFrame(float(sim.t_s), ph.pos_ned_m.copy(), ph.vel_ned_mps.copy(), ph.quat_wxyz.copy(),
                     np.asarray(ap.mode).copy(), np.asarray(ap.armed).copy(), ph.crashed.copy(),
                     {k: np.asarray(v, dtype=float) for k, v in sim.world.truth().items()})


class ViewPublisher:
    """Publishes `frame_of(sim)` on the view key, only while a subscriber matches (Zenoh session passed in)."""

    def __init__(self, fleet: str, session: Any) -> None:
        self._pub = session.declare_publisher(view_key(fleet))
        self.matching = False
        self.published = 0
        try:
            self._listener = self._pub.declare_matching_listener(self._on_matching)
            self.matching = bool(self._pub.matching_status.matching)
        except Exception:  # a Zenoh without matching status: always publish
            self._listener = None
            self.matching = True

    def _on_matching(self, status: Any) -> None:
        self.matching = bool(status.matching)

    def publish(self, sim: Any) -> None:
        """One frame of sim, if a viewer listens."""
        if not self.matching:
            return
        self._pub.put(encode_view(frame_of(sim)))
        self.published += 1

    def close(self) -> None:
        """Undeclare (the session belongs to the caller)."""
        for obj in (self._listener, self._pub):
            if obj is not None:
                try:
                    obj.undeclare()
                except Exception:  # closing a closed session
                    pass
        self._listener = self._pub = None
