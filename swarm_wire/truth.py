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
from bisect import bisect_left

import numpy as np

from swarm_wire.codec import check_fleet_name, truth_key

TRUTH_MAGIC = 0x54
TRUTH_VERSION = 1
_HEAD = struct.Struct("<BBHd")
_F8 = np.dtype("<f8")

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
    pos = np.frombuffer(buf, _F8, 3 * n, _HEAD.size).reshape(n, 3).astype(np.float64)
    if not (math.isfinite(t_s) and np.all(np.isfinite(pos))):
        return None, "non_finite"
    return (float(t_s), pos), None


def truth_size(buf: bytes) -> int | None:
    """The number of drones a truth snapshot carries (None if it is not one): what a GCS reads to learn
    the simulator's fleet size."""
    if len(buf) < _HEAD.size:
        return None
    magic, version, n, _t = _HEAD.unpack_from(buf, 0)
    if magic != TRUTH_MAGIC or version != TRUTH_VERSION or n < 1 or len(buf) != _HEAD.size + 24 * n:
        return None
    return int(n)


class TruthCache:
    """Receiver-side short history of truth snapshots, interpolated at a message's send time.

    Stored contiguously in time order (capacity samples; at a 50 Hz truth rate the default 256
    covers ~5 s). Snapshots must arrive with increasing t_s; older ones are refused.

    Per-message queries (`distance_m`) are O(1) in n: a bisect on a Python list of the sample
    times, then a linear interpolation of only the two drones' rows, read from a per-sample
    Python copy of the positions (made on the first query of that sample).
    """

    def __init__(self, n_drones: int, capacity: int = 256) -> None:
        self.n = n_drones
        self.capacity = capacity
        self._t = np.empty(2 * capacity)
        self._pos = np.empty((2 * capacity, n_drones, 3))
        self._len = 0
        self._tl: list[float] = []  # == self._t[:self._len], for bisect
        self._rows: list[list[list[float]] | None] = []  # per sample: pos.tolist(), lazily

    def __len__(self) -> int:
        return self._len

    @property
    def latest_t_s(self) -> float | None:
        return self._tl[-1] if self._len else None

    def add(self, t_s: float, pos_ned_m: np.ndarray) -> bool:
        """Append a snapshot; False (ignored) if not newer than the latest."""
        t_s = float(t_s)
        if self._len and t_s <= self._tl[-1]:
            return False
        if self._len == 2 * self.capacity:
            self._t[: self.capacity] = self._t[self.capacity :]
            self._pos[: self.capacity] = self._pos[self.capacity :]
            self._len = self.capacity
            del self._tl[: self.capacity]
            del self._rows[: self.capacity]
        self._t[self._len] = t_s
        self._pos[self._len] = pos_ned_m
        self._len += 1
        self._tl.append(t_s)
        self._rows.append(None)
        return True

    def _bracket(self, t_s: float, allow_extrapolate: bool) -> tuple[int, int, float] | None:
        """(k0, k1, w): position at t_s = (1 - w) pos[k0] + w pos[k1]; None if truth unknown."""
        tl = self._tl
        if not tl:
            return None
        if t_s > tl[-1]:
            return (len(tl) - 1, len(tl) - 1, 0.0) if allow_extrapolate else None
        k = bisect_left(tl, t_s)
        if k == 0:
            return 0, 0, 0.0
        t0 = tl[k - 1]
        return k - 1, k, (t_s - t0) / (tl[k] - t0)

    def positions_at(self, t_s: float, allow_extrapolate: bool = False) -> np.ndarray | None:
        """(n,3) true positions at t_s, linearly interpolated (a new array).

        None when t_s is after the latest snapshot (truth not known yet) unless
        allow_extrapolate, in which case the latest snapshot is returned (held, not extrapolated).
        Before the oldest snapshot the oldest is returned.
        """
        br = self._bracket(t_s, allow_extrapolate)
        if br is None:
            return None
        k0, k1, w = br
        if k0 == k1:
            return self._pos[k0].copy()
        return (1.0 - w) * self._pos[k0] + w * self._pos[k1]

    def _row(self, k: int) -> list[list[float]]:
        r = self._rows[k]
        if r is None:
            r = self._rows[k] = self._pos[k].tolist()
        return r

    def distance_m(self, t_s: float, a: int, b: int, allow_extrapolate: bool = False) -> float | None:
        """True distance between drones a and b at t_s (None if truth unknown). O(1) in n."""
        br = self._bracket(t_s, allow_extrapolate)
        if br is None:
            return None
        k0, k1, w = br
        r0 = self._row(k0)
        pa, pb = r0[a], r0[b]
        if k0 == k1:
            dx, dy, dz = pa[0] - pb[0], pa[1] - pb[1], pa[2] - pb[2]
        else:
            r1 = self._row(k1)
            qa, qb = r1[a], r1[b]
            u = 1.0 - w
            dx = (u * pa[0] + w * qa[0]) - (u * pb[0] + w * qb[0])
            dy = (u * pa[1] + w * qa[1]) - (u * pb[1] + w * qb[1])
            dz = (u * pa[2] + w * qa[2]) - (u * pb[2] + w * qb[2])
        return math.sqrt(dx * dx + dy * dy + dz * dz)

    def distances_from(self, t_s: float, a: int, allow_extrapolate: bool = False) -> np.ndarray | None:
        """(n,) true distances from drone a to every drone at t_s (vectorised; None if unknown)."""
        pos = self.positions_at(t_s, allow_extrapolate)
        if pos is None:
            return None
        return np.sqrt(((pos - pos[a]) ** 2).sum(axis=1))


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
