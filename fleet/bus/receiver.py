"""Pure receive path (no sockets): validate -> emulate the radio -> neighbour table -> counters.

`BusReceiver` is what `NeighbourBus.poll` feeds with the raw Zenoh samples; unit tests drive it
directly with bytes and sim times, which makes every statistical test socket-free and exact.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass, field

import numpy as np

from fleet.controllers.base import Neighbour

from .codec import REJECT_REASONS, StateMsg, decode_state, parse_state_key
from .link_emulation import LinkChannel, LinkParams
from .neighbours import NeighbourTable
from .truth import TRUTH_REJECT_REASONS, TruthCache, decode_truth

LINK_FIELDS: tuple[str, ...] = (
    "sent",  # valid messages from this sender seen by this receiver (before emulation)
    "delivered",  # applied to the neighbour table
    "dropped_range",  # true distance at send time >= range_m
    "dropped_loss",  # Bernoulli or Gilbert-Elliott loss
    "dropped_bandwidth",  # sender over its byte budget
    "dropped_no_truth",  # finite range but no truth snapshot to decide it
    "late",  # passed the radio but out of order or already stale on delivery: not applied
    "gaps",  # seq numbers never seen (transport loss / ring overflow), not emulated loss
)


@dataclass
class BusCounters:
    """Counters of one receiver. Link arrays are indexed by SENDER id (this drone = receiver)."""

    n: int
    drone_id: int
    published: int = 0
    links: dict[str, np.ndarray] = field(default_factory=dict)
    invalid: dict[str, int] = field(default_factory=dict)
    truth_invalid: dict[str, int] = field(default_factory=dict)
    truth_received: int = 0

    def __post_init__(self) -> None:
        for f in LINK_FIELDS:
            self.links.setdefault(f, np.zeros(self.n, dtype=np.int64))
        for r in REJECT_REASONS:
            self.invalid.setdefault(r, 0)
        for r in TRUTH_REJECT_REASONS:
            self.truth_invalid.setdefault(r, 0)

    def totals(self) -> dict[str, int]:
        """Per-drone sums over all incoming links, plus invalid total and published."""
        out = {f: int(a.sum()) for f, a in self.links.items()}
        out["dropped_invalid"] = sum(self.invalid.values())
        out["published"] = self.published
        return out

    def to_dict(self) -> dict:
        """JSON-ready dict (the stats payload body)."""
        return {
            "drone_id": self.drone_id,
            "n_drones": self.n,
            "published": self.published,
            "links": {f: a.tolist() for f, a in self.links.items()},
            "invalid": dict(self.invalid),
            "truth_received": self.truth_received,
            "truth_invalid": dict(self.truth_invalid),
            "totals": self.totals(),
        }


@dataclass(order=True)
class _Pending:
    t_deliver_s: float
    sender: int
    seq: int
    msg: StateMsg = field(compare=False)
    lost: bool = field(compare=False)
    over_bandwidth: bool = field(compare=False)


class BusReceiver:
    """Receive side of one drone: ingest raw payloads, deliver on sim time, keep counters."""

    def __init__(
        self,
        drone_id: int,
        n_drones: int,
        fleet: str,
        link: LinkParams | None = None,
        staleness_s: float = 0.5,
        future_tol_s: float = 1.0,
        truth_wait_s: float = 0.25,
        truth_capacity: int = 256,
    ) -> None:
        self.drone_id = drone_id
        self.n = n_drones
        self.fleet = fleet
        self.link = link or LinkParams()
        self.future_tol_s = future_tol_s
        self.truth_wait_s = truth_wait_s
        self.table = NeighbourTable(n_drones, drone_id, staleness_s)
        self.truth = TruthCache(n_drones, truth_capacity)
        self.counters = BusCounters(n_drones, drone_id)
        self._links = [LinkChannel(self.link, j, drone_id) for j in range(n_drones)]
        self._pending: list[_Pending] = []

    @property
    def n_pending(self) -> int:
        return len(self._pending)

    def ingest_truth(self, payload: bytes) -> bool:
        """Add a truth snapshot to the cache; invalid ones are counted by reason."""
        res, reason = decode_truth(payload, self.n)
        if res is None:
            self.counters.truth_invalid[reason] += 1
            return False
        if not self.truth.add(*res):
            self.counters.truth_invalid["not_monotonic"] += 1
            return False
        self.counters.truth_received += 1
        return True

    def _reject(self, reason: str) -> None:
        self.counters.invalid[reason] += 1

    def ingest(self, key: str | None, payload: bytes, t_now_s: float) -> str | None:
        """Validate one state payload and queue it for delivery. Returns the reject reason or None.

        key None skips the key check (tests). Own messages are ignored silently.
        """
        if key is not None:
            key_id = parse_state_key(key, self.fleet)
            if key_id is None:
                self._reject("bad_key")
                return "bad_key"
        msg, reason = decode_state(payload, self.n, t_now_s, self.future_tol_s)
        if msg is None:
            self._reject(reason)
            return reason
        if key is not None and key_id != msg.drone_id:
            self._reject("key_mismatch")
            return "key_mismatch"
        j = msg.drone_id
        if j == self.drone_id:
            return None
        ch = self._links[j]
        if ch.last_seq >= 0 and msg.seq <= ch.last_seq:
            if msg.t_s > ch.last_t_s:  # sender restarted: its seq starts again from 0
                ch.reset()
                self.table.reset(j)
            else:
                self._reject("replay")
                return "replay"
        c = self.counters.links
        if ch.last_seq >= 0:
            c["gaps"][j] += msg.seq - ch.last_seq - 1
        c["sent"][j] += 1
        d = ch.decide(msg.seq, msg.t_s, msg.size_bytes)
        heapq.heappush(self._pending, _Pending(d.t_deliver_s, j, msg.seq, msg, d.lost, d.over_bandwidth))
        return None

    def _in_range(self, p: _Pending, t_now_s: float) -> bool | None:
        """True/False, or None to wait for truth that covers the send time."""
        if math.isinf(self.link.range_m):
            return True
        waited = t_now_s >= p.msg.t_s + self.truth_wait_s
        d = self.truth.distance_m(p.msg.t_s, p.sender, self.drone_id, allow_extrapolate=waited)
        if d is None:
            return None if not waited else False
        return d < self.link.range_m

    def deliver(self, t_now_s: float) -> int:
        """Resolve every queued message due at t_now_s; returns how many were applied."""
        c = self.counters.links
        n_applied = 0
        wait: list[_Pending] = []
        while self._pending and self._pending[0].t_deliver_s <= t_now_s:
            p = heapq.heappop(self._pending)
            j = p.sender
            if p.over_bandwidth:
                c["dropped_bandwidth"][j] += 1
                continue
            ok = self._in_range(p, t_now_s)
            if ok is None:
                wait.append(p)
                continue
            if not ok:
                key = "dropped_range" if len(self.truth) else "dropped_no_truth"
                c[key][j] += 1
                continue
            if p.lost:
                c["dropped_loss"][j] += 1
                continue
            if self.table.apply(p.msg, t_now_s):
                c["delivered"][j] += 1
                n_applied += 1
            else:
                c["late"][j] += 1
        for p in wait:
            heapq.heappush(self._pending, p)
        return n_applied

    def neighbours(self, t_now_s: float) -> list[Neighbour]:
        """Fresh neighbours (staleness filter) at t_now_s."""
        return self.table.neighbours(t_now_s)
