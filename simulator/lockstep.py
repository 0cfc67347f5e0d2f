"""The lockstep barrier: whom the clock waits for at a control tick, who is away, when they rejoin.

Times are sim milliseconds as int64: a companion answers a LOCAL_POSITION_NED stamped
time_boot_ms with a setpoint carrying the same stamp (the endpoint keeps both per drone).

- A drone is waited for when it is a candidate (armed, not crashed), its companion has attached
  (answered at least once) and its last answer is older than the last state it was sent.
- A drone the clock timed out on is away: not waited for, so an absent companion costs the
  fleet one timeout, not one per tick.
- It rejoins when it answers a state within REJOIN_LATENCY_S of wall time of that state's
  sending (`note_sent` keeps when each tick's telemetry went out): a companion that answers that
  fast can be waited for without a timeout. A late answer to a stale tick (a companion host
  working off what queued while it was stopped, or answering after its own long waits) does not
  count: taken as a return, it would put the drone back into the barrier, the next tick would
  wait the full timeout for it again, and the fleet would advance one tick per timeout. Wall
  time, not ticks, is the measure: a host that answers every state a few ticks late because the
  clock runs ahead of it without waiting must still get back in.

Every absence is kept as an interval of sim time (from the tick that timed out to the tick at
which it rejoined) for sim_metrics.json and the report's timeline. Pure arrays, no sockets.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

NOT_AWAY = np.iinfo(np.int64).min
REJOIN_LATENCY_S = 0.5  # half the runner's LOCKSTEP_TIMEOUT_S
HISTORY_MS = 1 << 15  # sim ms of telemetry whose send time is kept (32.8 s)


@dataclass
class Absence:
    drone: int
    from_t_s: float
    to_t_s: float | None = None  # None while away

    def as_dict(self) -> dict[str, float | int | None]:
        return {"drone": self.drone, "from_t_s": round(self.from_t_s, 3),
                "to_t_s": None if self.to_t_s is None else round(self.to_t_s, 3)}


class LockstepBarrier:
    """Per-drone barrier membership for n drones (see the module docstring)."""

    def __init__(self, n: int, rejoin_latency_s: float = REJOIN_LATENCY_S) -> None:
        self.n = n
        self.rejoin_latency_s = rejoin_latency_s
        self._away_ms = np.full(n, NOT_AWAY, dtype=np.int64)  # the answer a drone was detached at
        self._sent_ms = np.full(HISTORY_MS, -1, dtype=np.int64)  # ring by sim ms: the stamp sent ...
        self._sent_wall = np.zeros(HISTORY_MS)  # ... and the wall time it went out
        self._open: dict[int, Absence] = {}
        self.absences: list[Absence] = []
        self.changed = False  # the away set changed since the caller last cleared this
        self._rejoined: list[Absence] = []  # closed since pop_rejoined

    @property
    def away(self) -> np.ndarray:
        """(n,) bool: drones the clock does not wait for now."""
        return self._away_ms != NOT_AWAY

    def note_sent(self, t_ms: int, wall_s: float) -> None:
        """Telemetry stamped t_ms (time_boot_ms) went out at wall time wall_s."""
        self._sent_ms[t_ms % HISTORY_MS] = t_ms
        self._sent_wall[t_ms % HISTORY_MS] = wall_s

    def _answered_in_time(self, answer_ms: np.ndarray, now_wall_s: float) -> np.ndarray:
        slot = answer_ms % HISTORY_MS
        known = self._sent_ms[slot] == answer_ms
        return known & (now_wall_s - self._sent_wall[slot] <= self.rejoin_latency_s)

    def waiting(self, candidate: np.ndarray, answer_ms: np.ndarray, sent_ms: np.ndarray, t_s: float,
                now_wall_s: float) -> np.ndarray:
        """(n,) bool: the drones to wait for at sim time t_s (rejoining those that answered in time)."""
        away = self._away_ms != NOT_AWAY
        if away.any():
            new = away & (answer_ms != self._away_ms) & (answer_ms >= 0)
            if new.any():
                idx = np.flatnonzero(new)
                back = idx[self._answered_in_time(answer_ms[idx], now_wall_s)]
                if back.size:
                    self._rejoin(back, t_s)
                    away = self._away_ms != NOT_AWAY
                self._away_ms[np.setdiff1d(idx, back)] = answer_ms[np.setdiff1d(idx, back)]  # judged: stale
        return candidate & ~away & (answer_ms >= 0) & (answer_ms < sent_ms)

    def detach(self, mask: np.ndarray, answer_ms: np.ndarray, t_s: float) -> list[int]:
        """The clock timed out on these drones at sim time t_s: away until they answer in time."""
        ids = np.flatnonzero(mask).tolist()
        self._away_ms[ids] = answer_ms[ids]
        for i in ids:
            if i not in self._open:
                self._open[i] = a = Absence(i, t_s)
                self.absences.append(a)
        self.changed = self.changed or bool(ids)
        return ids

    def _rejoin(self, ids: np.ndarray, t_s: float) -> None:
        self._away_ms[ids] = NOT_AWAY
        for i in ids.tolist():
            a = self._open.pop(i, None)
            if a is not None:
                a.to_t_s = t_s
                self._rejoined.append(a)
        self.changed = True

    def pop_rejoined(self) -> list[Absence]:
        """The absences that ended since the last call (for log lines)."""
        out, self._rejoined = self._rejoined, []
        return out
