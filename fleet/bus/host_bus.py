"""HostBus: the Zenoh neighbour bus of one companion HOST (a process hosting several drones).

One Zenoh session and one receive path per host: a single subscription to the fleet's state
keys and one to the simulator's truth, each sample decoded once and the radio emulation decided
for every hosted receiver at once (`HostReceiver`). Every hosted drone still has its own state
key, its own stats key and queryable, and its own counters, exactly as a single companion had.

Zenoh threads only push samples into RingChannels, except for the rare control keys (mission
commands, peer tick marks) whose callbacks append to a deque and write one byte to a wake pipe:
the host's event loop selects on its MAVLink sockets plus `wake_fd`, so it wakes on a datagram or
a control sample, never on a timer.

Before its first tick a host waits until every host of the fleet hears every other
(`swarm/<fleet>/host/<host_id>/hello`: its drones and the peers it hears, JSON, every 0.5 s).

Peer tick marks (`swarm/<fleet>/host/<host_id>/tick`, 12 bytes: u8 'K', u8 version, u16 host id,
f64 t_s): each host puts one after it has put every state message of a control tick. Zenoh
keeps a session's puts in order on a link, so a host that has seen peer P's mark for tick t has
also received P's states of tick t. Waiting for the previous tick's marks of every live peer
before a tick makes what each receiver sees independent of process timing and of how the
drones are grouped into hosts (see docs/architecture.md, "Companion hosts").
"""

from __future__ import annotations

import json
import math
import os
import struct
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import zenoh

from fleet.badinput import BadInput
from fleet.controllers.base import Neighbour
from swarm_wire.codec import STATUS_FLYING, check_fleet_name, encode_state, state_key, stats_key, truth_key
from swarm_wire.truth import decode_truth
from swarm_wire.zenoh_session import ZenohConfig, open_session

from .host_receiver import HostReceiver
from .link_emulation import LinkParams
from .receiver import BusCounters

STATS_VERSION = 1
TICK_MAGIC = 0x4B
TICK_VERSION = 1
_TICK = struct.Struct("<BBHd")


def tick_key(fleet: str, host_id: int | str = "*") -> str:
    return f"swarm/{fleet}/host/{host_id}/tick"


def hello_key(fleet: str, host_id: int | str = "*") -> str:
    return f"swarm/{fleet}/host/{host_id}/hello"


def encode_tick(host_id: int, t_s: float) -> bytes:
    return _TICK.pack(TICK_MAGIC, TICK_VERSION, host_id, t_s)


def decode_tick(buf: bytes) -> tuple[int, float] | None:
    """(host_id, t_s) or None for anything malformed."""
    if len(buf) != _TICK.size:
        return None
    magic, version, host_id, t_s = _TICK.unpack(buf)
    if magic != TICK_MAGIC or version != TICK_VERSION or not math.isfinite(t_s):
        return None
    return host_id, t_s


class HostBus:
    """Publish the hosted drones' states, receive the fleet's through the radio emulation.

    host_id: this host's id on the tick-mark key (the launcher uses the first hosted drone id).
    session: an open zenoh.Session to share (not closed here), else one is opened from zenoh_config.
    log: where bad-input summaries go (`bad_input`, at most one line per second per reason;
    default: print with a `[host <id>]` prefix).
    """

    def __init__(self, drone_ids: Sequence[int], n_drones: int, *, host_id: int, fleet: str = "default",
                 link: LinkParams | None = None, zenoh_config: ZenohConfig | None = None,
                 session: zenoh.Session | None = None, staleness_s: float = 0.5, future_tol_s: float = 1.0,
                 truth_wait_s: float = 0.25, stats_period_s: float = 1.0, ring_capacity: int | None = None,
                 truth_ring_capacity: int = 64, log: Callable[[str], None] | None = None) -> None:
        self.drone_ids = tuple(int(i) for i in drone_ids)
        if not self.drone_ids or any(not 0 <= i < n_drones for i in self.drone_ids):
            raise ValueError(f"drone ids {self.drone_ids} not in [0, {n_drones})")
        self.n = n_drones
        self.host_id = host_id
        self.fleet = check_fleet_name(fleet)
        self.link = link or LinkParams()
        self.receiver = HostReceiver(self.drone_ids, n_drones, self.fleet, self.link, staleness_s, future_tol_s,
                                     truth_wait_s)
        self.stats_period_s = stats_period_s
        self.ring_capacity = ring_capacity or max(256, 16 * n_drones)
        self.truth_ring_capacity = truth_ring_capacity
        self._seq = dict.fromkeys(self.drone_ids, 0)
        self._published = dict.fromkeys(self.drone_ids, 0)
        self._t_last_s = 0.0
        self._stats_next_wall = time.monotonic() + stats_period_s
        self._stats_rr = 0
        self._own_session = session is None
        self._zenoh_config = zenoh_config or ZenohConfig.isolated()
        self.session = open_session(self._zenoh_config) if session is None else session
        self._closed = False
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        self.bad_input = BadInput(log or (lambda text: print(f"[host {host_id}] {text}", flush=True)))
        # per-drone bad input outside the bus (e.g. the companion's own MAVLink socket), merged into stats:
        # drone id -> {source: {reason: count}}
        self.drone_rejected: Callable[[int], dict[str, dict[str, int]]] | None = None
        self._bad_lock = threading.Lock()
        self._bad_async: dict[tuple[str, str], int] = {}  # counted on Zenoh threads, logged by service()
        self.peer_ticks: dict[int, float] = {}  # host id -> latest tick mark (sim s)
        self.bad_ticks = 0
        self.peer_hello: dict[int, tuple[frozenset[int], frozenset[int]]] = {}  # host -> (its drones, hosts it hears)
        self._hello_next_wall = 0.0
        self._control_keys: list[tuple[str, Callable[[zenoh.Sample], None]]] = []  # control_queue() subscriptions
        self.reconnects = 0
        self._declare()

    def _declare(self) -> None:
        """Declare every publisher, subscriber and queryable on self.session."""
        s = self.session
        self._pub_state = {i: s.declare_publisher(state_key(self.fleet, i)) for i in self.drone_ids}
        self._pub_stats = {i: s.declare_publisher(stats_key(self.fleet, i)) for i in self.drone_ids}
        self._queryables = {i: s.declare_queryable(stats_key(self.fleet, i), zenoh.handlers.RingChannel(16))
                            for i in self.drone_ids}
        self._sub_state = s.declare_subscriber(f"swarm/{self.fleet}/drone/*/state",
                                               zenoh.handlers.RingChannel(self.ring_capacity))
        self._sub_truth = s.declare_subscriber(truth_key(self.fleet),
                                               zenoh.handlers.RingChannel(self.truth_ring_capacity))
        self._pub_tick = s.declare_publisher(tick_key(self.fleet, self.host_id))
        self._pub_hello = s.declare_publisher(hello_key(self.fleet, self.host_id))
        self._control_subs = [s.declare_subscriber(tick_key(self.fleet), self._on_tick),
                              s.declare_subscriber(hello_key(self.fleet), self._on_hello),
                              *(s.declare_subscriber(key, cb) for key, cb in self._control_keys)]

    def reconnect(self) -> None:
        """Retry the Zenoh link: undeclare everything, close the session and open a new one from the
        same config (what a host does before READY when it hears neither the simulator's truth nor
        any neighbour). Counters, sequence numbers and control queues are kept. Only for a bus that
        opened its own session."""
        if not self._own_session:
            raise RuntimeError("reconnect() needs a bus that owns its Zenoh session")
        self._undeclare()
        try:
            self.session.close()
        except zenoh.ZError:
            pass
        self.session = open_session(self._zenoh_config)
        self.reconnects += 1
        self._declare()

    def _count_async(self, source: str, reason: str) -> None:  # Zenoh threads
        with self._bad_lock:
            self._bad_async[(source, reason)] = self._bad_async.get((source, reason), 0) + 1

    # --- wake-ups ------------------------------------------------------------------------------
    @property
    def wake_fd(self) -> int:
        """Readable when a control sample (mission command, peer tick mark) arrived."""
        return self._wake_r

    def _wake(self) -> None:
        try:
            os.write(self._wake_w, b"x")
        except (BlockingIOError, OSError):
            pass  # the pipe is full: the loop is awake anyway

    def drain_wake(self) -> None:
        try:
            while os.read(self._wake_r, 4096):
                pass
        except (BlockingIOError, OSError):
            pass

    def _on_tick(self, sample: zenoh.Sample) -> None:  # Zenoh thread: parse, store, wake
        res = decode_tick(sample.payload.to_bytes())
        if res is None:
            self.bad_ticks += 1
            self._count_async("tick", "malformed")
            return
        host, t_s = res
        if host != self.host_id and t_s > self.peer_ticks.get(host, -math.inf):
            self.peer_ticks[host] = t_s
            self._wake()

    def _on_hello(self, sample: zenoh.Sample) -> None:  # Zenoh thread
        try:
            d = json.loads(sample.payload.to_bytes())
            host, drones, heard = int(d["host"]), frozenset(map(int, d["drones"])), frozenset(map(int, d["heard"]))
        except (ValueError, KeyError, TypeError, RecursionError, AttributeError):
            self.bad_ticks += 1
            self._count_async("hello", "malformed")
            return
        if host == self.host_id or d.get("v") != 1:
            return
        self.peer_hello[host] = (drones, heard)
        self.peer_ticks.setdefault(host, -math.inf)  # a known peer is waited for from its first tick on
        self._wake()

    def say_hello(self) -> None:
        """Announce this host (its drones, and the peers it hears); repeated every 0.5 s by service()."""
        self._hello_next_wall = time.monotonic() + 0.5
        self._pub_hello.put(json.dumps({"v": 1, "host": self.host_id, "drones": list(self.drone_ids),
                                        "heard": sorted(self.peer_hello)}).encode())

    def fleet_complete(self) -> bool:
        """Every drone of the fleet is hosted by this host or a peer it hears, and every such peer hears it."""
        peers = dict(self.peer_hello)
        covered = set(self.drone_ids).union(*(d for d, _ in peers.values()))
        return len(covered) >= self.n and all(self.host_id in heard for _, heard in peers.values())

    def wait_fleet(self, timeout_s: float) -> bool:
        """Before the first tick: wait until every host of the fleet hears every other (so no state is
        put before all its subscribers exist: such a message would reach some receivers and not
        others, and a run's result would depend on start-up timing). False after timeout_s."""
        import select

        deadline = time.monotonic() + timeout_s
        while not self.fleet_complete():
            if time.monotonic() > deadline:
                return False
            self.say_hello()
            try:
                select.select([self._wake_r], [], [], 0.1)
            except (InterruptedError, ValueError):
                pass
            self.drain_wake()
        self.say_hello()
        return True

    def control_queue(self, key: str, maxlen: int = 256, name: str | None = None) -> deque:
        """Subscribe to a low-rate control key: samples' payload bytes land in the returned deque
        (oldest dropped past maxlen, counted as bad input `name`/queue_full: a flood) and wake the loop."""
        q: deque = deque(maxlen=maxlen)
        source = name or key.rsplit("/", 1)[-1]

        def on_sample(sample: zenoh.Sample) -> None:
            if len(q) == maxlen:
                self._count_async(source, "queue_full")
            q.append(sample.payload.to_bytes())
            self._wake()

        self._control_keys.append((key, on_sample))
        self._control_subs.append(self.session.declare_subscriber(key, on_sample))
        return q

    def publisher(self, key: str) -> zenoh.Publisher:
        return self.session.declare_publisher(key)

    # --- publish ---------------------------------------------------------------------------------
    def publish(self, drone_id: int, t_s: float, pos_ned_m: np.ndarray, vel_ned_mps: np.ndarray,
                block: np.ndarray | None = None, status: int = STATUS_FLYING) -> None:
        """Put one hosted drone's state (the caller keeps the schedule). ValueError on non-finite state."""
        payload = encode_state(drone_id, self._seq[drone_id], t_s, pos_ned_m, vel_ned_mps, block, status)
        self._pub_state[drone_id].put(payload)
        self._seq[drone_id] = (self._seq[drone_id] + 1) % (2**32)
        self._published[drone_id] += 1

    def publish_tick(self, t_s: float) -> None:
        """This host has put every state of the control tick at t_s."""
        self._pub_tick.put(encode_tick(self.host_id, t_s))

    def wait_peers(self, t_s: float, timeout_s: float, detached: dict[int, float],
                   on_wait: Callable[[float], None] | None = None) -> list[int]:
        """Block until every live peer host's tick mark is >= t_s, or timeout_s of wall time.

        Peers that missed the deadline are put in `detached` (with their last mark) and not waited
        for again until they mark a newer tick; returns them. on_wait(wait_s) may do other I/O.
        """
        deadline = time.monotonic() + timeout_s
        import select

        while True:
            late = []
            for host, t_mark in list(self.peer_ticks.items()):
                if host in detached:
                    if t_mark == detached[host]:
                        continue
                    del detached[host]  # it marked again: wait for it from now on
                if t_mark < t_s - 1e-9:
                    late.append(host)
            if not late:
                return []
            left = deadline - time.monotonic()
            if left <= 0:
                for host in late:
                    detached[host] = self.peer_ticks[host]
                return late
            try:
                select.select([self._wake_r], [], [], min(left, 0.05))
            except (InterruptedError, ValueError):
                pass
            self.drain_wake()
            if on_wait is not None:
                on_wait(left)

    def _drain_truth(self) -> None:
        rx = self.receiver
        for _ in range(self.truth_ring_capacity):
            s = self._sub_truth.try_recv()
            if s is None:
                return
            payload = s.payload.to_bytes()
            if not rx.ingest_truth(payload):
                self.bad_input.note("truth", decode_truth(payload, self.n)[1] or "not_monotonic")

    def wait_truth(self, t_s: float, timeout_s: float) -> bool:
        """Block (briefly) until the simulator's truth covers sim time t_s; False after timeout_s.

        The range decision for a message sent at t_s needs the truth at t_s. The simulator puts that
        snapshot before it sends the next tick's telemetry, but Zenoh and UDP race, so a host that
        delivered without it would decide some messages a tick later than another run would."""
        deadline = time.monotonic() + timeout_s
        truth = self.receiver.truth
        while True:
            self._drain_truth()
            latest = truth.latest_t_s
            if latest is not None and latest >= t_s - 1e-9:
                return True
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.0002)

    # --- receive -------------------------------------------------------------------------------
    def poll(self, t_now_s: float) -> int:
        """Drain truth and states (decoded once), run the emulation for every hosted receiver,
        deliver what is due at t_now_s. Answers stats queries; publishes stats every
        stats_period_s of wall time. Returns the number of (message, receiver) deliveries."""
        self._t_last_s = t_now_s
        rx = self.receiver
        self._drain_truth()
        for _ in range(self.ring_capacity):
            s = self._sub_state.try_recv()
            if s is None:
                break
            reason = rx.ingest(str(s.key_expr), s.payload.to_bytes(), t_now_s)
            if reason is not None:
                self.bad_input.note("state", reason)
        n = rx.deliver(t_now_s)
        self.service()
        return n

    def service(self) -> None:
        """Stats queries, the periodic stats puts (round robin) and hellos (cheap; call from any wake-up)."""
        for i, q in self._queryables.items():
            self._answer_queries(i, q)
        if self._bad_async:
            with self._bad_lock:
                pending, self._bad_async = self._bad_async, {}
            for (source, reason), n in pending.items():
                self.bad_input.note(source, reason, n=n)
        self.bad_input.flush()
        now = time.monotonic()
        if now >= self._hello_next_wall:
            self.say_hello()
        if now >= self._stats_next_wall:
            # one hosted drone's stats per wake-up, so each goes out every stats_period_s without a
            # burst of K JSON encodings in one control tick (a latency spike for every hosted drone)
            self._stats_next_wall = now + self.stats_period_s / len(self.drone_ids)
            self.publish_stats(self.drone_ids[self._stats_rr % len(self.drone_ids)])
            self._stats_rr += 1

    def neighbours(self, drone_id: int, t_now_s: float) -> list[Neighbour]:
        return self.receiver.neighbours(drone_id, t_now_s)

    def neighbour_lists(self, drone_ids: Sequence[int], t_now_s: float | Sequence[float]) -> Sequence[list[Neighbour]]:
        """``[self.neighbours(i, t_i) ...]`` for update_batch, lazily, with the array fast path
        (`HostReceiver.neighbour_lists`)."""
        return self.receiver.neighbour_lists(drone_ids, t_now_s)

    def counters(self, drone_id: int) -> BusCounters:
        c = self.receiver.counters(drone_id)
        c.published = self._published[drone_id]
        return c

    def stats(self, drone_id: int) -> dict[str, Any]:
        """One hosted drone's stats payload as a dict (see docs/bus.md)."""
        d: dict[str, Any] = {"v": STATS_VERSION, "fleet": self.fleet, "t_s": self._t_last_s, "wall_time_s": time.time()}
        d.update(self.counters(drone_id).to_dict())
        # every bad input this drone's host dropped, by source (state, truth, mission, tick, hello) and reason
        d["rejected"] = {src: dict(r) for src, r in self.bad_input.counts.items()}
        d["rejected_total"] = self.bad_input.total()
        if self.drone_rejected is not None:
            for src, by_reason in self.drone_rejected(drone_id).items():
                if any(by_reason.values()):
                    d["rejected"][src] = dict(by_reason)
                    d["rejected_total"] += sum(by_reason.values())
        return d

    def stats_bytes(self, drone_id: int) -> bytes:
        return json.dumps(self.stats(drone_id), separators=(",", ":")).encode()

    def publish_stats(self, drone_id: int) -> None:
        """Put one hosted drone's counters now on swarm/<fleet>/drone/<id>/stats."""
        self._pub_stats[drone_id].put(self.stats_bytes(drone_id))

    @property
    def closed(self) -> bool:
        return self._closed

    def _answer_queries(self, drone_id: int, queryable: zenoh.Queryable) -> None:
        q = queryable.try_recv()
        if q is None:
            return
        payload, key = self.stats_bytes(drone_id), stats_key(self.fleet, drone_id)
        while q is not None:
            try:
                q.reply(key, payload)
            except zenoh.ZError:
                pass
            finally:
                q.drop()
            q = queryable.try_recv()

    # --- lifecycle -----------------------------------------------------------------------------
    def close(self) -> None:
        """Undeclare everything, close the session if the bus opened it. Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            self._undeclare()
        finally:
            if self._own_session:
                self.session.close()
            for fd in (self._wake_r, self._wake_w):
                try:
                    os.close(fd)
                except OSError:
                    pass

    def _undeclare(self) -> None:
        ents: list[zenoh.Subscriber[Any] | zenoh.Queryable[Any] | zenoh.Publisher] = [
            *self._control_subs, *self._queryables.values(), self._sub_state, self._sub_truth, self._pub_tick,
            self._pub_hello,
            *self._pub_state.values(), *self._pub_stats.values()]
        for ent in ents:
            try:
                ent.undeclare()
            except zenoh.ZError:
                pass

    def __enter__(self) -> HostBus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
