"""Neighbour table with staleness: the latest delivered message per neighbour."""

from __future__ import annotations

import math

import numpy as np

from fleet.controllers.base import Neighbour
from swarm_wire.codec import StateMsg


def _readonly(a: np.ndarray) -> np.ndarray:
    """a itself if already read-only (decoded messages), else a read-only copy."""
    if not a.flags.writeable:
        return a
    c = np.array(a, dtype=np.float64)
    c.flags.writeable = False
    return c


class NeighbourTable:
    """Latest delivered state per sender (n drones).

    Age is measured from the SEND time (age of information): an entry is fresh while
    t_now_s - t_send_s <= staleness_s.

    Hot path: `apply` only stores the message and its (t_s, seq) in per-sender slots. The numpy
    views `have`, `seq`, `t_s`, `pos_ned_m` (n,3), `vel_ned_mps` (n,3) and `blocks` are refreshed
    into preallocated arrays on access, only when the table changed (treat them as read-only).
    `neighbours(t)` is cached until the table changes or an entry goes stale.
    """

    def __init__(self, n_drones: int, self_id: int, staleness_s: float = 0.5) -> None:
        if not staleness_s > 0:
            raise ValueError("staleness_s must be > 0")
        self.n = n_drones
        self.self_id = self_id
        self.staleness_s = staleness_s
        self.version = 0  # bumped by every change (apply accepted, reset)
        self._t: list[float] = [-math.inf] * n_drones  # send time of the entry, -inf = none
        self._seq: list[int] = [-1] * n_drones
        self._msg: list[StateMsg | None] = [None] * n_drones
        self._nb: list[Neighbour | None] = [None] * n_drones  # Neighbour of _msg[j], built lazily
        # neighbours() cache: valid for this version, t_now in [_c_t_from, ...) while the oldest
        # fresh entry (send time _c_t_min) is still fresh
        self._c_version = -1
        self._c_t_from = math.inf
        self._c_t_min = math.inf
        self._c_list: list[Neighbour] = []
        # array views
        self._a_version = -1
        self._have = np.zeros(n_drones, dtype=bool)
        self._seq_a = np.full(n_drones, -1, dtype=np.int64)
        self._t_a = np.full(n_drones, -np.inf)
        self._pos = np.zeros((n_drones, 3))
        self._vel = np.zeros((n_drones, 3))
        self._blocks: list[np.ndarray] = [np.zeros(0)] * n_drones

    # --- hot path ------------------------------------------------------------------------------
    def apply(self, msg: StateMsg, t_now_s: float) -> bool:
        """Store msg if it is newer than what is held and not already stale; False means "late"."""
        j = msg.drone_id
        t_s = msg.t_s
        t_held = self._t[j]
        if self._msg[j] is not None and (t_s < t_held or (t_s == t_held and msg.seq <= self._seq[j])):
            return False  # out of order (jitter reordering)
        if t_now_s - t_s > self.staleness_s:
            return False  # arrived already stale
        self._t[j] = t_s
        self._seq[j] = msg.seq
        self._msg[j] = msg
        self._nb[j] = None
        self.version += 1
        return True

    def reset(self, j: int) -> None:
        """Forget sender j (e.g. it restarted)."""
        self._t[j] = -math.inf
        self._seq[j] = -1
        self._msg[j] = None
        self._nb[j] = None
        self.version += 1

    def neighbours(self, t_now_s: float) -> list[Neighbour]:
        """Fresh entries only, as controller Neighbour objects, in drone-id order.

        The list is new on every call (the caller may modify it), but the Neighbour objects are
        shared between calls until their sender's entry changes, and their arrays are READ-ONLY
        (views of the received payload, possibly shared with other receivers in a batch run):
        controllers must not mutate them in place (numpy raises if they try); copy first.
        """
        if (
            self._c_version == self.version
            and t_now_s >= self._c_t_from
            and (not self._c_list or t_now_s - self._c_t_min <= self.staleness_s)
        ):
            return list(self._c_list)
        st = self.staleness_s
        me = self.self_id
        out: list[Neighbour] = []
        t_min = math.inf
        nbs = self._nb
        for j, t in enumerate(self._t):
            if t_now_s - t <= st and j != me:
                nb = nbs[j]
                if nb is None:
                    m = self._msg[j]
                    assert m is not None  # a held entry (finite send time) keeps its message
                    nb = nbs[j] = Neighbour(
                        drone_id=j,
                        t_s=t,
                        pos_ned_m=_readonly(m.pos_ned_m),
                        vel_ned_mps=_readonly(m.vel_ned_mps),
                        block=_readonly(m.block),
                        status=m.status,
                    )
                out.append(nb)
                if t < t_min:
                    t_min = t
        self._c_version, self._c_t_from, self._c_t_min, self._c_list = self.version, t_now_s, t_min, out
        return list(out)

    # --- vectorised views -----------------------------------------------------------------------
    def _sync(self) -> None:
        if self._a_version == self.version:
            return
        for j in range(self.n):
            m = self._msg[j]
            self._have[j] = m is not None
            self._seq_a[j] = self._seq[j]
            self._t_a[j] = self._t[j]
            if m is not None:
                self._pos[j] = m.pos_ned_m
                self._vel[j] = m.vel_ned_mps
                self._blocks[j] = m.block
        self._a_version = self.version

    @property
    def have(self) -> np.ndarray:
        """(n,) bool: an entry is held."""
        self._sync()
        return self._have

    @property
    def seq(self) -> np.ndarray:
        """(n,) int64: seq of the held entry (-1 none)."""
        self._sync()
        return self._seq_a

    @property
    def t_s(self) -> np.ndarray:
        """(n,) send time of the held entry (-inf none)."""
        self._sync()
        return self._t_a

    @property
    def pos_ned_m(self) -> np.ndarray:
        """(n,3) position of the last held entry per sender (rows of senders never heard: 0)."""
        self._sync()
        return self._pos

    @property
    def vel_ned_mps(self) -> np.ndarray:
        """(n,3) velocity of the last held entry per sender."""
        self._sync()
        return self._vel

    @property
    def blocks(self) -> list[np.ndarray]:
        """Block of the last held entry per sender (read-only arrays)."""
        self._sync()
        return self._blocks

    def fresh_mask(self, t_now_s: float) -> np.ndarray:
        """(n,) bool: entries that are held, fresh at t_now_s, and not this drone."""
        m = (t_now_s - np.asarray(self._t)) <= self.staleness_s
        m[self.self_id] = False
        return m
