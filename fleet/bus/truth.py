"""Ground truth for the radio emulation only: the simulator publishes, receivers cache.

Controllers never see this. The bus uses it to decide whether sender and receiver were within
radio range at the SEND time (that is physics, not information the drones have).

TRUTH payload (version 1), 12 + 24 n bytes, little-endian::

    0   u8      magic 0x54 ('T')
    1   u8      version (1)
    2   u16     n drones
    4   f64     t_s, sim time of the snapshot
    12  n*3 f64 pos_ned_m, row i = drone i
"""

from __future__ import annotations

import math
import struct

import numpy as np

from .codec import check_fleet_name, truth_key

TRUTH_MAGIC = 0x54
TRUTH_VERSION = 1
_HEAD = struct.Struct("<BBHd")

TRUTH_REJECT_REASONS: tuple[str, ...] = (
    "truncated",
    "bad_magic",
    "bad_version",
    "bad_n",
    "bad_length",
    "non_finite",
    "not_monotonic",
)


def encode_truth(t_s: float, pos_ned_m: np.ndarray) -> bytes:
    """Pack a truth snapshot (n,3)."""
    pos = np.ascontiguousarray(pos_ned_m, dtype="<f8")
    if pos.ndim != 2 or pos.shape[1] != 3:
        raise ValueError(f"pos_ned_m must be (n,3), got {pos.shape}")
    return _HEAD.pack(TRUTH_MAGIC, TRUTH_VERSION, pos.shape[0], float(t_s)) + pos.tobytes()


def decode_truth(buf: bytes, n_drones: int) -> tuple[tuple[float, np.ndarray] | None, str | None]:
    """Validate and unpack: ((t_s, pos (n,3)), None) or (None, reason). Never raises."""
    if len(buf) < _HEAD.size:
        return None, "truncated"
    magic, version, n, t_s = _HEAD.unpack_from(buf, 0)
    if magic != TRUTH_MAGIC:
        return None, "bad_magic"
    if version != TRUTH_VERSION:
        return None, "bad_version"
    if n != n_drones:
        return None, "bad_n"
    if len(buf) != _HEAD.size + 24 * n:
        return None, "truncated" if len(buf) < _HEAD.size + 24 * n else "bad_length"
    pos = np.frombuffer(buf, dtype="<f8", offset=_HEAD.size).reshape(n, 3).astype(np.float64)
    if not (math.isfinite(t_s) and np.all(np.isfinite(pos))):
        return None, "non_finite"
    return (float(t_s), pos), None


class TruthCache:
    """Receiver-side short history of truth snapshots, interpolated at a message's send time.

    Stored contiguously in time order (capacity samples; at a 50 Hz truth rate the default 256
    covers ~5 s). Snapshots must arrive with increasing t_s; older ones are refused.
    """

    def __init__(self, n_drones: int, capacity: int = 256) -> None:
        self.n = n_drones
        self.capacity = capacity
        self._t = np.empty(2 * capacity)
        self._pos = np.empty((2 * capacity, n_drones, 3))
        self._len = 0

    def __len__(self) -> int:
        return self._len

    @property
    def latest_t_s(self) -> float | None:
        return float(self._t[self._len - 1]) if self._len else None

    def add(self, t_s: float, pos_ned_m: np.ndarray) -> bool:
        """Append a snapshot; False (ignored) if not newer than the latest."""
        if self._len and t_s <= self._t[self._len - 1]:
            return False
        if self._len == 2 * self.capacity:
            self._t[: self.capacity] = self._t[self.capacity :]
            self._pos[: self.capacity] = self._pos[self.capacity :]
            self._len = self.capacity
        self._t[self._len] = t_s
        self._pos[self._len] = pos_ned_m
        self._len += 1
        return True

    def positions_at(self, t_s: float, allow_extrapolate: bool = False) -> np.ndarray | None:
        """(n,3) true positions at t_s, linearly interpolated.

        None when t_s is after the latest snapshot (truth not known yet) unless
        allow_extrapolate, in which case the latest snapshot is returned (held, not extrapolated).
        Before the oldest snapshot the oldest is returned.
        """
        if self._len == 0:
            return None
        t = self._t[: self._len]
        if t_s > t[-1]:
            return self._pos[self._len - 1].copy() if allow_extrapolate else None
        k = int(np.searchsorted(t, t_s, side="left"))
        if k == 0:
            return self._pos[0].copy()
        t0, t1 = t[k - 1], t[k]
        w = (t_s - t0) / (t1 - t0)
        return (1.0 - w) * self._pos[k - 1] + w * self._pos[k]

    def distance_m(self, t_s: float, a: int, b: int, allow_extrapolate: bool = False) -> float | None:
        """True distance between drones a and b at t_s (None if truth unknown)."""
        pos = self.positions_at(t_s, allow_extrapolate)
        if pos is None:
            return None
        return float(np.linalg.norm(pos[a] - pos[b]))


class TruthPublisher:
    """Simulator side: one `publish(t_s, pos_ned_m)` call per truth tick (e.g. 50 Hz of sim time).

    Uses the simulator process's single Zenoh session (pass it in), or opens its own from a
    ZenohConfig when session is None (then close() closes it).
    """

    def __init__(self, fleet: str, n_drones: int, session=None, zenoh_config=None) -> None:
        from .zenoh_session import ZenohConfig, open_session

        self.fleet = check_fleet_name(fleet)
        self.n = n_drones
        self._own = session is None
        self.session = open_session(zenoh_config or ZenohConfig.loopback_default(0)) if self._own else session
        self._pub = self.session.declare_publisher(truth_key(self.fleet))
        self.published = 0

    def publish(self, t_s: float, pos_ned_m: np.ndarray) -> None:
        """Publish one snapshot; pos_ned_m is (n,3) world NED metres."""
        pos = np.asarray(pos_ned_m, dtype=np.float64)
        if pos.shape != (self.n, 3):
            raise ValueError(f"expected ({self.n},3) positions, got {pos.shape}")
        self._pub.put(encode_truth(t_s, pos))
        self.published += 1

    def close(self) -> None:
        """Undeclare the publisher and close the session if this object opened it."""
        if self._pub is not None:
            try:
                self._pub.undeclare()
            finally:
                self._pub = None
                if self._own:
                    self.session.close()

    def __enter__(self) -> TruthPublisher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
