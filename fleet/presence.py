"""Whether a companion host is with its fleet: how it notices it was away, and how it rejoins.

A host can fall out of the fleet in three ways that look alike from inside: its process was
stopped or starved (a closed laptop lid, SIGSTOP, a long pause), its Zenoh link broke (a cut
cable, a router restart, a session the far side expired), or both. Coming back it must adopt the
simulator's current tick, never resume from its own stale one:

- `AwayWatch`: the host's loop beats it at every pass and inside every wait (at least every
  0.5 s of wall time); a gap of AWAY_GAP_S or more between two beats means the process did not
  run. Its UDP sockets then hold telemetry queued while it was stopped (the newest of it
  possibly many seconds old); the host drains them and waits for a datagram that arrives after
  the drain (the simulator's current tick) before it ticks or answers again. After a gap of
  REOPEN_AFTER_GAP_S or more it also reopens its Zenoh session: the far side may have expired it
  (the lease), and a transport that one side expired and the other kept can stay split.
- `BusWatch`: the simulator's barrier status arrives every 0.5 s of wall time, its truth at
  the truth rate. Once heard, BUS_SILENT_S without either while the simulator's MAVLink
  telemetry still arrives means the host's Zenoh path is down: it stops answering (its drones
  meet the offboard-loss failsafe, as a killed companion's do; nothing flies on stale
  neighbours), reopens its session every BUS_REOPEN_S, resumes when the simulator is heard again,
  and gives up after `loss_s` (exit EXIT_BUS_LOST).

Both are pure state machines on a wall clock passed in (unit-tested with made-up times).
"""

from __future__ import annotations

from dataclasses import dataclass

AWAY_GAP_S = 2.0  # wall s between two beats of a running host's loop: it waits at most 0.5 s at a time
REOPEN_AFTER_GAP_S = 2.5  # half the Zenoh lease (swarm_wire/zenoh_session.py LEASE_MS)
BUS_SILENT_S = 2.0  # four periods of the simulator's barrier status
BUS_REOPEN_S = 3.0  # between reopen attempts of a lost Zenoh session
BUS_LOSS_S = 30.0  # a lost bus that has not come back by then: the host exits
UDP_FRESH_S = 0.5  # the simulator counts as alive on MAVLink when a datagram came this recently
EXIT_BUS_LOST = 6


class AwayWatch:
    """Detects gaps in a loop's beats (the process did not run); see the module docstring."""

    def __init__(self, gap_s: float = AWAY_GAP_S) -> None:
        self.gap_s = gap_s
        self._last: float | None = None

    def beat(self, now: float) -> float | None:
        """Record a beat at wall time now; the gap since the previous beat if it is gap_s or more."""
        last, self._last = self._last, now
        if last is not None and now - last >= self.gap_s:
            return now - last
        return None

    def reset(self, now: float) -> None:
        """A deliberate long wait (a reopen of the session) is not an absence."""
        self._last = now


@dataclass
class BusEvent:
    kind: str  # "lost", "reopen", "back", "give_up"
    silent_s: float


class BusWatch:
    """The Zenoh path's liveness from the simulator's samples (see the module docstring)."""

    def __init__(self, silent_s: float = BUS_SILENT_S, reopen_s: float = BUS_REOPEN_S,
                 loss_s: float = BUS_LOSS_S) -> None:
        self.silent_s = silent_s
        self.reopen_s = reopen_s
        self.loss_s = loss_s
        self.lost_since: float | None = None
        self._next_reopen = 0.0
        self.losses = 0

    @property
    def lost(self) -> bool:
        return self.lost_since is not None

    def check(self, now: float, heard_wall: float | None, udp_wall: float) -> BusEvent | None:
        """One check at wall time now. heard_wall: when the simulator was last heard on Zenoh (None:
        never, so nothing to miss); udp_wall: when its MAVLink telemetry last arrived."""
        if heard_wall is None:
            return None
        silent = now - heard_wall
        if self.lost_since is None:
            if silent >= self.silent_s and now - udp_wall <= UDP_FRESH_S:
                self.lost_since = now - silent
                self._next_reopen = now + self.reopen_s  # Zenoh's own reconnect first (a router back)
                self.losses += 1
                return BusEvent("lost", silent)
            return None
        if silent < self.silent_s:
            lost_for = now - self.lost_since
            self.lost_since = None
            return BusEvent("back", lost_for)
        if now - self.lost_since >= self.loss_s:
            return BusEvent("give_up", now - self.lost_since)
        if now >= self._next_reopen:
            self._next_reopen = now + self.reopen_s
            return BusEvent("reopen", silent)
        return None
