"""NeighbourBus: one companion's view of the Zenoh neighbour bus.

Zenoh threads only ever push samples into RingChannels (no Python callback runs on them); the
control loop drains them with the non-blocking `poll(t_now_s)`, which is where decoding, radio
emulation and delivery happen, on the caller's thread and on sim time.
"""

from __future__ import annotations

import json
import math
import time

import numpy as np
import zenoh

from fleet.controllers.base import Neighbour

from .codec import check_fleet_name, encode_state, state_key, stats_key, truth_key
from .link_emulation import LinkParams
from .receiver import BusCounters, BusReceiver
from .zenoh_session import ZenohConfig, drone_slot, open_session

STATS_VERSION = 1


class RateLimiter:
    """Sim-time rate limiter: due(t_s) is True at most rate_hz times per sim second.

    Keeps a fixed schedule (no drift) and resynchronises if time jumps (backwards or by more than
    one period).
    """

    def __init__(self, rate_hz: float) -> None:
        if not rate_hz > 0:
            raise ValueError("rate_hz must be > 0")
        self.period_s = 1.0 / rate_hz
        self._next_s = -math.inf

    def due(self, t_s: float) -> bool:
        if t_s < self._next_s - self.period_s:  # time went backwards (sim reset)
            self._next_s = -math.inf
        if t_s + 1e-12 < self._next_s:
            return False
        nxt = self._next_s + self.period_s
        self._next_s = nxt if t_s < nxt else t_s + self.period_s
        return True


class NeighbourBus:
    """Publish this drone's state, receive the fleet's through the radio emulation.

    Usage (one per companion process; the session is the process's only Zenoh session)::

        with NeighbourBus(drone_id=i, n_drones=n, fleet="f1", link=LinkParams(range_m=50)) as bus:
            while running:
                t = obs.t_s
                bus.poll(t)                                   # drain, emulate, deliver
                sp = controller.update(obs, bus.neighbours(t))
                bus.publish(t, obs.pos_ned_m, obs.vel_ned_mps, controller.block())  # rate-limited

    session: pass an already open zenoh.Session to share it (the bus then does not close it);
    otherwise one is opened from `zenoh_config` (default: loopback peer, slot 1 + drone_id,
    base port from $SWARM_ZENOH_BASE_PORT or 7450).
    """

    def __init__(
        self,
        drone_id: int,
        n_drones: int,
        *,
        fleet: str = "default",
        link: LinkParams | None = None,
        zenoh_config: ZenohConfig | None = None,
        session: zenoh.Session | None = None,
        rate_hz: float = 20.0,
        staleness_s: float = 0.5,
        future_tol_s: float = 1.0,
        truth_wait_s: float = 0.25,
        ring_capacity: int | None = None,
        truth_ring_capacity: int = 64,
        stats_period_s: float = 1.0,
    ) -> None:
        if not (0 <= drone_id < n_drones):
            raise ValueError(f"drone_id {drone_id} not in [0, {n_drones})")
        self.drone_id = drone_id
        self.n = n_drones
        self.fleet = check_fleet_name(fleet)
        self.link = link or LinkParams()
        self.receiver = BusReceiver(drone_id, n_drones, self.fleet, self.link, staleness_s, future_tol_s, truth_wait_s)
        self.rate = RateLimiter(rate_hz)
        self.stats_period_s = stats_period_s
        self.ring_capacity = ring_capacity or max(64, 8 * n_drones)
        self.truth_ring_capacity = truth_ring_capacity
        self._seq = 0
        self._t_last_s = 0.0
        self._stats_next_wall = time.monotonic() + stats_period_s
        self._own_session = session is None
        self.session = (
            open_session(zenoh_config or ZenohConfig.loopback_default(drone_slot(drone_id)))
            if session is None
            else session
        )
        self._closed = False
        prefix = f"swarm/{self.fleet}"
        self._pub_state = self.session.declare_publisher(state_key(self.fleet, drone_id))
        self._pub_stats = self.session.declare_publisher(stats_key(self.fleet, drone_id))
        self._sub_state = self.session.declare_subscriber(
            f"{prefix}/drone/*/state", zenoh.handlers.RingChannel(self.ring_capacity)
        )
        self._sub_truth = self.session.declare_subscriber(
            truth_key(self.fleet), zenoh.handlers.RingChannel(truth_ring_capacity)
        )
        # GCS queries for the stats are queued here and answered from poll(), not on Zenoh's thread
        self._queryable = self.session.declare_queryable(
            stats_key(self.fleet, drone_id), zenoh.handlers.RingChannel(16)
        )

    # --- publish -----------------------------------------------------------------------------
    def due(self, t_s: float) -> bool:
        """Rate limiter alone (True at most rate_hz per sim second); publish() calls it."""
        return self.rate.due(t_s)

    def publish(
        self,
        t_s: float,
        pos_ned_m: np.ndarray,
        vel_ned_mps: np.ndarray,
        block: np.ndarray | None = None,
        *,
        force: bool = False,
    ) -> bool:
        """Publish this drone's state at sim time t_s if the rate limiter allows (or force).

        Returns True if a message was sent. Raises ValueError on non-finite local state (a bug
        in the caller, never something to put on the air).
        """
        if not force and not self.rate.due(t_s):
            return False
        payload = encode_state(self.drone_id, self._seq, t_s, pos_ned_m, vel_ned_mps, block)
        self._pub_state.put(payload)
        self._seq = (self._seq + 1) % (2**32)
        self.receiver.counters.published += 1
        return True

    # --- receive -----------------------------------------------------------------------------
    def poll(self, t_now_s: float) -> int:
        """Non-blocking: drain the ring channels, run the emulation, deliver what is due.

        Returns the number of messages applied to the neighbour table. Also publishes the stats
        every stats_period_s of WALL time (they are for humans at a GCS).
        """
        self._t_last_s = t_now_s
        rx = self.receiver
        for _ in range(self.truth_ring_capacity):
            s = self._sub_truth.try_recv()
            if s is None:
                break
            rx.ingest_truth(s.payload.to_bytes())
        for _ in range(self.ring_capacity):
            s = self._sub_state.try_recv()
            if s is None:
                break
            rx.ingest(str(s.key_expr), s.payload.to_bytes(), t_now_s)
        n = rx.deliver(t_now_s)
        self._answer_queries()
        now = time.monotonic()
        if now >= self._stats_next_wall:
            self._stats_next_wall = now + self.stats_period_s
            self.publish_stats()
        return n

    def neighbours(self, t_now_s: float) -> list[Neighbour]:
        """Fresh neighbours at t_now_s (delivered, not older than staleness_s)."""
        return self.receiver.neighbours(t_now_s)

    @property
    def counters(self) -> BusCounters:
        return self.receiver.counters

    def stats(self) -> dict:
        """The stats payload as a dict (see docs/bus.md)."""
        d = {"v": STATS_VERSION, "fleet": self.fleet, "t_s": self._t_last_s, "wall_time_s": time.time()}
        d.update(self.counters.to_dict())
        return d

    def stats_bytes(self) -> bytes:
        """The stats payload: compact JSON, UTF-8."""
        return json.dumps(self.stats(), separators=(",", ":")).encode()

    def publish_stats(self) -> None:
        """Publish the counters now on swarm/<fleet>/drone/<id>/stats."""
        self._pub_stats.put(self.stats_bytes())

    def _answer_queries(self) -> None:
        q = self._queryable.try_recv()
        if q is None:
            return
        payload, key = self.stats_bytes(), stats_key(self.fleet, self.drone_id)
        while q is not None:
            try:
                q.reply(key, payload)
            except zenoh.ZError:
                pass
            finally:
                q.drop()
            q = self._queryable.try_recv()

    # --- lifecycle -----------------------------------------------------------------------------
    def close(self) -> None:
        """Undeclare everything and close the session if the bus opened it. Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            ents = (self._queryable, self._sub_state, self._sub_truth, self._pub_state, self._pub_stats)
            for ent in ents:
                try:
                    ent.undeclare()
                except zenoh.ZError:
                    pass
        finally:
            if self._own_session:
                self.session.close()

    def __enter__(self) -> NeighbourBus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def collect_stats(session: zenoh.Session, fleet: str, n_drones: int, timeout_s: float = 2.0) -> dict[int, dict]:
    """GCS helper: query every drone's bus counters; returns {drone_id: stats} within timeout_s.

    Sends one Zenoh query on swarm/<fleet>/drone/*/stats; each companion answers from its next
    poll() (so within one control period). Malformed replies are ignored; drones that did not
    answer in time are simply absent (compare len() with n_drones).
    """
    fleet = check_fleet_name(fleet)
    replies = session.get(f"swarm/{fleet}/drone/*/stats", timeout=timeout_s)
    out: dict[int, dict] = {}
    deadline = time.monotonic() + timeout_s + 0.5
    while len(out) < n_drones and time.monotonic() < deadline:
        try:
            r = replies.try_recv()
        except zenoh.ZError:  # channel closed: every queryable answered or the query timed out
            break
        if r is None:
            time.sleep(0.005)
            continue
        if r.ok is None:
            continue
        try:
            d = json.loads(r.ok.payload.to_bytes())
            i = int(d["drone_id"])
        except (ValueError, KeyError, TypeError):
            continue
        if d.get("v") == STATS_VERSION and 0 <= i < n_drones and d.get("fleet") == fleet:
            out[i] = d
    return out


def link_matrix(stats: dict[int, dict], field: str, n_drones: int) -> np.ndarray:
    """(n,n) matrix M[sender, receiver] of one link counter from collect_stats() output."""
    m = np.zeros((n_drones, n_drones), dtype=np.int64)
    for i, d in stats.items():
        m[:, i] = np.asarray(d["links"][field], dtype=np.int64)[:n_drones]
    return m
