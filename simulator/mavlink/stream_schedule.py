"""Which telemetry stream of which drone is due when, on sim time: pure arrays, no sockets.

One row per drone, one column per stream (telemetry.STREAMS, column 0 = HEARTBEAT). A stream's
interval comes from its SR_* rate (Hz, from the parameter store) unless SET_MESSAGE_INTERVAL
overrode it (> 0 us: that interval, -1: stopped, 0: back to the rate). Due times stay
phase-locked to the sim-time grid (`next_on_grid`), so a 50 Hz stream goes out at every 20 ms
lockstep tick whatever time its rate was set; a stream that fell behind resumes on the grid
instead of bursting.
"""

from __future__ import annotations

import math

import numpy as np

DUE_EPS_S = 1e-6  # a stream due within this of t_s is due at t_s (float grid)


def next_on_grid(t_s: float, interval_s: np.ndarray | np.float64) -> np.ndarray | np.float64:
    """Next multiple of the interval after t_s."""
    with np.errstate(invalid="ignore"):
        return (np.floor(t_s / interval_s + DUE_EPS_S) + 1.0) * interval_s


class StreamSchedule:
    """Rates, overrides, intervals (s; inf = off) and next due times (sim s) of n drones x k streams."""

    def __init__(self, n: int, k: int) -> None:
        self.rate_hz = np.zeros((n, k))
        self.override_us = np.zeros((n, k), dtype=np.int64)
        self.interval_s = np.full((n, k), np.inf)
        self.next_due = np.zeros((n, k))

    def recompute(self, i: int, k: int, t_s: float, initial: bool = False) -> None:
        """Interval of drone i's stream k from its override or rate; a changed interval starts on
        the grid after t_s (initial: due at once)."""
        ov = int(self.override_us[i, k])
        if ov > 0:
            iv = ov * 1e-6
        elif ov < 0:
            iv = math.inf
        else:
            hz = self.rate_hz[i, k]
            iv = 1.0 / hz if hz > 0 and math.isfinite(hz) else math.inf
        old = self.interval_s[i, k]
        if initial:
            self.interval_s[i, k] = iv
            self.next_due[i, k] = 0.0 if math.isfinite(iv) else math.inf
        elif iv != old:
            self.interval_s[i, k] = iv
            self.next_due[i, k] = float(next_on_grid(t_s, np.float64(iv))) if math.isfinite(iv) else math.inf

    def set_override(self, i: int, k: int, interval_us: int, t_s: float) -> None:
        """SET_MESSAGE_INTERVAL: -1 stop, 0 back to the rate, > 0 interval in us."""
        self.override_us[i, k] = interval_us
        self.recompute(i, k, t_s)

    def interval_us(self, i: int, k: int) -> int:
        """Current interval in us (-1 disabled)."""
        iv = self.interval_s[i, k]
        return -1 if not math.isfinite(iv) else int(round(iv * 1e6))

    def due(self, t_s: float) -> np.ndarray:
        """(n, k) bool: streams due at t_s."""
        return self.next_due <= t_s + DUE_EPS_S

    def advance(self, sent: np.ndarray, t_s: float) -> None:
        """The streams in `sent` went out at t_s: next due one interval later, or on the grid after
        t_s if that is still not in the future (a stream that fell behind)."""
        nd = self.next_due
        nd[sent] += self.interval_s[sent]
        lag = sent & (nd <= t_s + DUE_EPS_S)
        nd[lag] = next_on_grid(t_s, self.interval_s[lag])

    def enabled(self, k: int) -> np.ndarray:
        """(n,) bool: stream k has a rate and is not stopped by an override."""
        return (self.rate_hz[:, k] > 0) & (self.override_us[:, k] >= 0)
