"""Neighbour table with staleness: the latest delivered message per neighbour."""

from __future__ import annotations

import numpy as np

from fleet.controllers.base import Neighbour

from .codec import StateMsg


class NeighbourTable:
    """Latest delivered state per sender, numpy-backed (n drones).

    Age is measured from the SEND time (age of information): an entry is fresh while
    t_now_s - t_send_s <= staleness_s.
    """

    def __init__(self, n_drones: int, self_id: int, staleness_s: float = 0.5) -> None:
        if not staleness_s > 0:
            raise ValueError("staleness_s must be > 0")
        self.n = n_drones
        self.self_id = self_id
        self.staleness_s = staleness_s
        self.have = np.zeros(n_drones, dtype=bool)
        self.seq = np.full(n_drones, -1, dtype=np.int64)
        self.t_s = np.full(n_drones, -np.inf)
        self.pos_ned_m = np.zeros((n_drones, 3))
        self.vel_ned_mps = np.zeros((n_drones, 3))
        self.blocks: list[np.ndarray] = [np.zeros(0)] * n_drones

    def apply(self, msg: StateMsg, t_now_s: float) -> bool:
        """Store msg if it is newer than what is held and not already stale; False means "late"."""
        j = msg.drone_id
        if self.have[j] and (msg.t_s < self.t_s[j] or (msg.t_s == self.t_s[j] and msg.seq <= self.seq[j])):
            return False  # out of order (jitter reordering)
        if t_now_s - msg.t_s > self.staleness_s:
            return False  # arrived already stale
        self.have[j] = True
        self.seq[j] = msg.seq
        self.t_s[j] = msg.t_s
        self.pos_ned_m[j] = msg.pos_ned_m
        self.vel_ned_mps[j] = msg.vel_ned_mps
        self.blocks[j] = msg.block
        return True

    def reset(self, j: int) -> None:
        """Forget sender j (e.g. it restarted)."""
        self.have[j] = False
        self.seq[j] = -1
        self.t_s[j] = -np.inf

    def fresh_mask(self, t_now_s: float) -> np.ndarray:
        """(n,) bool: entries that are held, fresh at t_now_s, and not this drone."""
        m = self.have & ((t_now_s - self.t_s) <= self.staleness_s)
        m[self.self_id] = False
        return m

    def neighbours(self, t_now_s: float) -> list[Neighbour]:
        """Fresh entries only, as controller Neighbour objects (copies, safe to keep)."""
        return [
            Neighbour(
                drone_id=int(j),
                t_s=float(self.t_s[j]),
                pos_ned_m=self.pos_ned_m[j].copy(),
                vel_ned_mps=self.vel_ned_mps[j].copy(),
                block=self.blocks[j].copy(),
            )
            for j in np.flatnonzero(self.fresh_mask(t_now_s))
        ]
