"""Pure receive path (no sockets): validate -> emulate the radio -> neighbour table -> counters.

`BusReceiver` is what `NeighbourBus.poll` feeds with the raw Zenoh samples; unit tests drive it
directly with bytes and sim times, which makes every statistical test socket-free and exact.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from fleet.controllers.base import Neighbour
from swarm_wire.codec import REJECT_REASONS, StateMsg, decode_state, parse_state_key
from swarm_wire.truth import TRUTH_REJECT_REASONS, TruthCache, decode_truth

from .link_emulation import LinkChannel, LinkParams
from .neighbours import NeighbourTable

_nextafter = math.nextafter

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


# A queued message: (t_due_s, sender, seq, uid, msg, lost, over_bandwidth). Plain tuples in
# heapq; uid (a per-receiver counter) breaks exact ties so msg is never compared.
# t_due_s = t_deliver = t_send + latency + jitter draw, or the next float after t_send when that
# is not later than t_send (zero delay): `t_due <= t_now` is then exactly "t_deliver <= t_now
# AND t_send < t_now", the delivery rule (a message is never visible in the tick it was sent in).
_Pending = tuple[float, int, int, int, StateMsg, bool, bool]


class BusReceiver:
    """Receive side of one drone: ingest raw payloads, deliver on sim time, keep counters.

    Two entry points for state messages, with identical counters and decisions:
    `ingest(key, payload, t)` (a companion: one raw Zenoh sample) and `ingest_msg(msg, t)` (a
    message already decoded once by `decode_state(payload, n)` and shared by many receivers, as
    in the batch runner; see `ingest_many`).
    """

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
        self._uid = 0
        self._key_ids: dict[str, int] = {}  # valid state keys seen -> id (bounded by n)

    @property
    def n_pending(self) -> int:
        return len(self._pending)

    def ingest_truth(self, payload: bytes) -> bool:
        """Add a truth snapshot to the cache; invalid ones are counted by reason."""
        res, reason = decode_truth(payload, self.n)
        if res is None:
            assert reason is not None  # decode_truth: (None, reason) or (snapshot, None)
            self.counters.truth_invalid[reason] += 1
            return False
        return self.ingest_truth_snapshot(*res)

    def ingest_truth_snapshot(self, t_s: float, pos_ned_m: np.ndarray) -> bool:
        """Add an already decoded (`decode_truth`) snapshot; shares one decode among receivers."""
        if not self.truth.add(t_s, pos_ned_m):
            if t_s == self.truth.latest_t_s:  # the same snapshot again (a held clock repeats it): nothing new
                return True
            self.counters.truth_invalid["not_monotonic"] += 1
            return False
        self.counters.truth_received += 1
        return True

    def _reject(self, reason: str) -> None:
        self.counters.invalid[reason] += 1

    def reject(self, reason: str) -> str:
        """Count one invalid message (e.g. a shared decode that failed); returns reason."""
        self.counters.invalid[reason] += 1
        return reason

    def ingest(self, key: str | None, payload: bytes, t_now_s: float) -> str | None:
        """Validate one state payload and queue it for delivery. Returns the reject reason or None.

        key None skips the key check (tests). Own messages are ignored silently.
        """
        key_id = None
        if key is not None:
            key_id = self._key_ids.get(key)
            if key_id is None:
                key_id = parse_state_key(key, self.fleet)
                if key_id is None:
                    self._reject("bad_key")
                    return "bad_key"
                if key_id < self.n:
                    self._key_ids[key] = key_id
        msg, reason = decode_state(payload, self.n, t_now_s, self.future_tol_s)
        if msg is None:
            assert reason is not None  # decode_state: (None, reason) or (msg, None)
            self._reject(reason)
            return reason
        if key_id is not None and key_id != msg.drone_id:
            self._reject("key_mismatch")
            return "key_mismatch"
        return self._accept(msg)

    def ingest_msg(self, msg: StateMsg, t_now_s: float) -> str | None:
        """Queue a message decoded once elsewhere (`decode_state(payload, n)`, t_now_s=None).

        Does the receiver-dependent checks that decode_state left out (unknown_id against this
        receiver's n, future against t_now_s + future_tol_s), so the counters are exactly those
        of `ingest(None, payload, t_now_s)`. The msg is not modified and may be shared.
        """
        if msg.drone_id < 0 or msg.drone_id >= self.n:
            self._reject("unknown_id")
            return "unknown_id"
        if msg.t_s > t_now_s + self.future_tol_s:
            self._reject("future")
            return "future"
        return self._accept(msg)

    def _accept(self, msg: StateMsg) -> str | None:
        """Replay/restart check, counters, random draws, queue (msg fully validated)."""
        j = msg.drone_id
        if j == self.drone_id:
            return None
        ch = self._links[j]
        seq = msg.seq
        last = ch.last_seq
        if last >= 0:
            if seq <= last:
                if msg.t_s > ch.last_t_s:  # sender restarted: its seq starts again from 0
                    ch.reset()
                    self.table.reset(j)
                    last = -1
                else:
                    self._reject("replay")
                    return "replay"
            elif seq - last > 1:
                self.counters.links["gaps"][j] += seq - last - 1
        self.counters.links["sent"][j] += 1
        lost, over, t_deliver = ch.decide_tuple(seq, msg.t_s, msg.size_bytes)
        if not t_deliver > msg.t_s:
            t_deliver = _nextafter(msg.t_s, math.inf)  # never visible in the tick it was sent in
        self._uid += 1
        heapq.heappush(self._pending, (t_deliver, j, seq, self._uid, msg, lost, over))
        return None

    def deliver(self, t_now_s: float) -> int:
        """Resolve every queued message due at t_now_s; returns how many were applied.

        Due: t_deliver <= t_now_s AND t_send < t_now_s (strictly), so a message published in the
        current control tick is never visible in that tick, whatever the order in which the
        companions of a tick run or how they are grouped into processes.
        """
        pending = self._pending
        if not pending or pending[0][0] > t_now_s:
            return 0
        c = self.counters.links
        finite_range = not math.isinf(self.link.range_m)
        range_m = self.link.range_m
        truth = self.truth
        wait_s = self.truth_wait_s
        me = self.drone_id
        apply = self.table.apply
        n_applied = 0
        wait: list[_Pending] = []
        pop = heapq.heappop
        while pending and pending[0][0] <= t_now_s:
            p = pop(pending)
            _, j, _, _, msg, lost, over = p
            if over:
                c["dropped_bandwidth"][j] += 1
                continue
            if finite_range:
                t_send = msg.t_s
                waited = t_now_s >= t_send + wait_s
                d = truth.distance_m(t_send, j, me, waited)
                if d is None and not waited:
                    wait.append(p)  # truth does not cover the send time yet
                    continue
                if d is None or not d < range_m:
                    c["dropped_range" if len(truth) else "dropped_no_truth"][j] += 1
                    continue
            if lost:
                c["dropped_loss"][j] += 1
                continue
            if apply(msg, t_now_s):
                c["delivered"][j] += 1
                n_applied += 1
            else:
                c["late"][j] += 1
        for p in wait:
            heapq.heappush(pending, p)
        return n_applied

    def neighbours(self, t_now_s: float) -> list[Neighbour]:
        """Fresh neighbours (staleness filter) at t_now_s; arrays are read-only, see NeighbourTable."""
        return self.table.neighbours(t_now_s)


def ingest_many(receivers: Iterable[BusReceiver], payload: bytes, t_now_s: float) -> StateMsg | None:
    """Decode one state payload ONCE and queue it on every receiver (batch runner fan-out).

    Same counters as `rx.ingest(None, payload, t_now_s)` on each receiver (a payload that fails
    decoding is counted on every receiver; own messages are ignored). Returns the decoded message
    or None if it was invalid for all.
    """
    receivers = list(receivers)
    if not receivers:
        return None
    msg, reason = decode_state(payload, max(rx.n for rx in receivers))
    if msg is None:
        assert reason is not None  # decode_state: (None, reason) or (msg, None)
        for rx in receivers:
            rx.reject(reason)
        return None
    for rx in receivers:
        rx.ingest_msg(msg, t_now_s)
    return msg
