"""NeighbourBus (one drone's view of the Zenoh neighbour bus, over HostBus), RateLimiter, and the
GCS helpers collect_stats / link_matrix.

The control loop drains the bus with the non-blocking `poll(t_now_s)`, which is where decoding,
radio emulation and delivery happen, on the caller's thread and on sim time (fleet/bus/host_bus.py).
"""

from __future__ import annotations

import json
import math
import time

import numpy as np
import zenoh

from fleet.controllers.base import Neighbour
from swarm_wire.codec import check_fleet_name
from swarm_wire.zenoh_session import ZenohConfig, drone_slot

from .host_bus import STATS_VERSION, HostBus
from .link_emulation import LinkParams
from .receiver import BusCounters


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
    """One drone's view of the bus: a HostBus hosting that drone alone, plus its publish schedule.

    Usage (a companion alone in its process; the host of many is fleet/host.py over HostBus)::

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
        self.rate = RateLimiter(rate_hz)
        if session is None and zenoh_config is None:
            zenoh_config = ZenohConfig.loopback_default(drone_slot(drone_id))
        self.host = HostBus([drone_id], n_drones, host_id=drone_id, fleet=fleet, link=link,
                            zenoh_config=zenoh_config, session=session, staleness_s=staleness_s,
                            future_tol_s=future_tol_s, truth_wait_s=truth_wait_s, ring_capacity=ring_capacity,
                            truth_ring_capacity=truth_ring_capacity, stats_period_s=stats_period_s)
        self.fleet = self.host.fleet
        self.link = self.host.link
        self.session = self.host.session

    def due(self, t_s: float) -> bool:
        """Rate limiter alone (True at most rate_hz per sim second); publish() calls it."""
        return self.rate.due(t_s)

    def publish(self, t_s: float, pos_ned_m: np.ndarray, vel_ned_mps: np.ndarray, block: np.ndarray | None = None,
                *, force: bool = False) -> bool:
        """Publish this drone's state at sim time t_s if the rate limiter allows (or force); True if sent.
        ValueError on non-finite local state (a bug in the caller, never something to put on the air)."""
        if not force and not self.rate.due(t_s):
            return False
        self.host.publish(self.drone_id, t_s, pos_ned_m, vel_ned_mps, block)
        return True

    def poll(self, t_now_s: float) -> int:
        """Non-blocking: drain, run the emulation, deliver what is due (see HostBus.poll)."""
        return self.host.poll(t_now_s)

    def neighbours(self, t_now_s: float) -> list[Neighbour]:
        """Fresh neighbours at t_now_s (delivered, not older than staleness_s)."""
        return self.host.neighbours(self.drone_id, t_now_s)

    @property
    def counters(self) -> BusCounters:
        return self.host.counters(self.drone_id)

    def stats(self) -> dict:
        """The stats payload as a dict (see docs/bus.md)."""
        return self.host.stats(self.drone_id)

    def stats_bytes(self) -> bytes:
        return self.host.stats_bytes(self.drone_id)

    def publish_stats(self) -> None:
        """Publish the counters now on swarm/<fleet>/drone/<id>/stats."""
        self.host.publish_stats(self.drone_id)

    @property
    def _closed(self) -> bool:
        return self.host.closed

    def close(self) -> None:
        """Undeclare everything and close the session if the bus opened it. Idempotent."""
        self.host.close()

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
