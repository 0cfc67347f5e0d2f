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
drones are grouped into hosts (see docs/architecture.md, "Companion hosts"). A peer that does
not mark in time, or whose drones the simulator itself no longer waits for (its barrier status,
swarm_wire/barrier.py), is not waited for until it marks a recent tick again (`late_peers`).

`sim_heard_wall` is when the simulator was last heard (its truth or its barrier status): what a
host watches to notice that its Zenoh path is down (fleet/presence.py), and `reconnect()` reopens
the session with every declaration (the host's own publishers and queryables included).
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
from swarm_wire.barrier import BarrierStatus, barrier_key, decode_barrier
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


def late_peers(peer_ticks: dict[int, float], detached: dict[int, float], t_s: float, rejoin_s: float,
               absent: Callable[[int], bool]) -> list[int]:
    """The peer hosts still to wait for before a tick that needs every peer's mark of t_s.

    detached: peers not waited for (host -> its mark when it was detached); updated in place. A
    detached peer is waited for again once it marks a new tick no older than t_s - rejoin_s: a
    new mark of a stale tick (a host working off its backlog, or stuck in its own waits) does not
    bring it back, or this host would wait the full timeout for it at every tick. absent(host):
    the simulator does not wait for that host's drones either; a peer that is absent and behind
    is detached at once.
    """
    late = []
    for host, t_mark in list(peer_ticks.items()):
        if host in detached:
            if t_mark <= detached[host] or t_mark < t_s - rejoin_s - 1e-9:
                continue
            del detached[host]  # caught up: waited for from now on
        if t_mark >= t_s - 1e-9:
            continue
        if absent(host):
            detached[host] = t_mark
            continue
        late.append(host)
    return late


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
        self._extra_pub_keys: list[str] = []  # publisher(): re-declared by reconnect
        self._extra_pubs: dict[str, zenoh.Publisher] = {}
        self._extra_queryable_keys: list[tuple[str, Callable[[zenoh.Query], None]]] = []  # queryable()
        self._extra_queryables: list[zenoh.Queryable[None]] = []
        self.sim_heard_wall: float | None = None  # wall time the simulator was last heard on Zenoh
        self.sim_barrier: BarrierStatus | None = None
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
                              s.declare_subscriber(barrier_key(self.fleet), self._on_barrier),
                              *(s.declare_subscriber(key, cb) for key, cb in self._control_keys)]
        self._extra_pubs = {key: s.declare_publisher(key) for key in self._extra_pub_keys}
        self._extra_queryables = [s.declare_queryable(key, cb) for key, cb in self._extra_queryable_keys]

    def reconnect(self) -> None:
        """Reopen the Zenoh link: open a new session from the same config, then undeclare everything
        on the old one, close it and declare everything on the new one (what a host does before READY
        when it hears neither the simulator's truth nor any neighbour, and in flight when its Zenoh
        path went quiet). Counters, sequence numbers, peer marks and control queues are kept. Raises
        (zenoh's error) when no new session opens: a client (its router down) keeps its old session,
        which goes on trying by itself; a peer that listens must free its port first, so it is left
        with an in-process session until a later call succeeds. Only for a bus that opened its own
        session."""
        if not self._own_session:
            raise RuntimeError("reconnect() needs a bus that owns its Zenoh session")
        if not self._zenoh_config.listen:
            new = open_session(self._zenoh_config)
            self._close_session()
        else:
            self._close_session()
            try:
                new = self._open_retrying()
            except Exception:
                self.session = open_session(ZenohConfig.isolated())
                self._declare()
                raise
        self.session = new
        self.reconnects += 1
        self._declare()

    def _close_session(self) -> None:
        self._undeclare()
        try:
            self.session.close()
        except zenoh.ZError:
            pass

    def _open_retrying(self, attempts: int = 10, pause_s: float = 0.1) -> zenoh.Session:
        """Open from the bus's config, retrying while the closed session's port is released."""
        for k in range(attempts):
            try:
                return open_session(self._zenoh_config)
            except zenoh.ZError:
                if k + 1 == attempts:
                    raise
                time.sleep(pause_s)
        raise AssertionError("unreachable")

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

    def _on_barrier(self, sample: zenoh.Sample) -> None:  # Zenoh thread
        st = decode_barrier(sample.payload.to_bytes())
        if st is None:
            self._count_async("barrier", "malformed")
            return
        self.sim_heard_wall = time.monotonic()
        prev, self.sim_barrier = self.sim_barrier, st
        if prev is None or prev.absent != st.absent:
            self._wake()

    def host_absent(self, host: int) -> bool:
        """True when the simulator's barrier waits for none of that peer host's drones (known from its hello)."""
        st = self.sim_barrier
        hello = self.peer_hello.get(host)
        return st is not None and hello is not None and bool(hello[0]) and hello[0] <= st.absent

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

    def publisher(self, key: str) -> Callable[[bytes], None]:
        """A put function for key on the bus's current session (kept across reconnect)."""
        if key not in self._extra_pubs:
            self._extra_pub_keys.append(key)
            self._extra_pubs[key] = self.session.declare_publisher(key)
        return lambda payload: self._extra_pubs[key].put(payload)

    def queryable(self, key: str, callback: Callable[[zenoh.Query], None]) -> None:
        """Declare a queryable answered by callback (on a Zenoh thread), kept across reconnect."""
        self._extra_queryable_keys.append((key, callback))
        self._extra_queryables.append(self.session.declare_queryable(key, callback))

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
                   on_wait: Callable[[float], None] | None = None, rejoin_s: float = 0.04) -> list[int]:
        """Block until every live peer host's tick mark is >= t_s, or timeout_s of wall time.

        Peers that missed the deadline are put in `detached` (with their last mark) and not waited
        for again until they mark a tick no older than t_s - rejoin_s (`late_peers`); returns them.
        on_wait(wait_s) may do other I/O (and may raise to abandon the wait).
        """
        deadline = time.monotonic() + timeout_s
        import select

        while True:
            late = late_peers(self.peer_ticks, detached, t_s, rejoin_s, self.host_absent)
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

    def drain_truth(self) -> None:
        """Take in the truth samples that arrived (decoded, for the radio emulation; sim_heard_wall)."""
        rx = self.receiver
        for k in range(self.truth_ring_capacity):
            s = self._sub_truth.try_recv()
            if s is None:
                if k:
                    self.sim_heard_wall = time.monotonic()
                return
            payload = s.payload.to_bytes()
            if not rx.ingest_truth(payload):
                self.bad_input.note("truth", decode_truth(payload, self.n)[1] or "not_monotonic")

    def wait_truth(self, t_s: float, timeout_s: float, on_wait: Callable[[], None] | None = None) -> bool:
        """Block (briefly) until the simulator's truth covers sim time t_s; False after timeout_s.

        The range decision for a message sent at t_s needs the truth at t_s. The simulator puts that
        snapshot before it sends the next tick's telemetry, but Zenoh and UDP race, so a host that
        delivered without it would decide some messages a tick later than another run would.
        on_wait() is called every 50 ms of waiting (it may raise to abandon the wait)."""
        now = time.monotonic()
        deadline, next_cb = now + timeout_s, now + 0.05
        truth = self.receiver.truth
        while True:
            self.drain_truth()
            latest = truth.latest_t_s
            if latest is not None and latest >= t_s - 1e-9:
                return True
            now = time.monotonic()
            if now >= deadline:
                return False
            if on_wait is not None and now >= next_cb:
                next_cb = now + 0.05
                on_wait()
            time.sleep(0.0002)

    # --- receive -------------------------------------------------------------------------------
    def poll(self, t_now_s: float) -> int:
        """Drain truth and states (decoded once), run the emulation for every hosted receiver,
        deliver what is due at t_now_s. Answers stats queries; publishes stats every
        stats_period_s of wall time. Returns the number of (message, receiver) deliveries."""
        self._t_last_s = t_now_s
        rx = self.receiver
        self.drain_truth()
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
            self._pub_hello, *self._pub_state.values(), *self._pub_stats.values(), *self._extra_pubs.values(),
            *self._extra_queryables]
        for ent in ents:
            try:
                ent.undeclare()
            except zenoh.ZError:
                pass

    def __enter__(self) -> HostBus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
