"""The GCS side of the simulator's clock control (`sitl run --hold`, simulator/clock_control.py).

A held clock lets the GCS issue a command sequence at one defined sim time (arm, takeoff and a
scheduled mission start all take effect while it is held), then run the clock to an exact sim
time and find it held there: `gcs demo` in lockstep gives the same truth.npz run after run.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from gcs.target import FleetTarget
from simulator import clock_control as cc


class SimClock:
    """Release/hold the simulator's clock over Zenoh and follow its status."""

    def __init__(self, target: FleetTarget, on_error: type[Exception] = RuntimeError,
                 status_timeout_s: float = 10.0) -> None:
        import zenoh

        fleet = self.fleet = target.fleet
        self.on_error = on_error
        try:
            self.session = target.open_zenoh_or_raise()
        except (RuntimeError, ValueError) as exc:
            raise on_error(str(exc)) from None
        self._status: cc.ClockStatus | None = None
        self._sub = self.session.declare_subscriber(cc.status_key(fleet), zenoh.handlers.RingChannel(64))
        self._pub = self.session.declare_publisher(cc.clock_key(fleet))
        self._wait_status(status_timeout_s)

    def _drain(self) -> None:
        while True:
            s = self._sub.try_recv()
            if s is None:
                return
            st = cc.decode_status(s.payload.to_bytes())
            if st is not None and (self._status is None or st.t_s >= self._status.t_s):
                self._status = st

    def _wait_status(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while self._status is None:
            for r in self.session.get(cc.status_key(self.fleet), timeout=1.0):
                if r.ok is not None:
                    st = cc.decode_status(r.ok.payload.to_bytes())
                    if st is not None:
                        self._status = st
            self._drain()
            if self._status is None and time.monotonic() > deadline:
                raise self.on_error(f"no clock status from the simulator on {cc.status_key(self.fleet)} after "
                                    f"{timeout_s:g} s (is it `sitl run --hold` on this base port and fleet?)")

    def status(self) -> cc.ClockStatus:
        self._drain()
        assert self._status is not None  # __init__ waited for the first status (or raised)
        return self._status

    def run_until(self, t_s: float, on_wait: Callable[[], Any] | None = None, stall_s: float = 30.0) -> float:
        """Release the clock to hold again at sim time t_s (on the tick grid); wait until it is held
        there. on_wait() is called while waiting (progress, child checks). Returns the held time."""
        target = cc.on_grid(t_s)
        self._pub.put(cc.encode_command("release", target))
        last_t, last_wall, next_put = self.status().t_s, time.monotonic(), time.monotonic() + 1.0
        while True:
            st = self.status()
            if st.held and abs(st.t_s - target) < 1e-6:
                return st.t_s
            now = time.monotonic()
            if st.held and now >= next_put:  # the release was lost (or arrived before a hold): say it again
                self._pub.put(cc.encode_command("release", target))
                next_put = now + 1.0
            if st.t_s > last_t:
                last_t, last_wall = st.t_s, now
            elif now - last_wall > stall_s:
                raise self.on_error(f"sim time stuck at {last_t:.2f} s for {stall_s:g} s "
                                    f"(waiting for t = {target:g} s)")
            if on_wait is not None:
                on_wait()
            time.sleep(0.05)

    def close(self) -> None:
        try:
            self._sub.undeclare()
            self._pub.undeclare()
        finally:
            self.session.close()
