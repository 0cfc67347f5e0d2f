"""The SITL main loop: steps the Simulation against a clock and serves the MAVLink endpoints.

Clocks:
- real time (default): sim time follows wall time times `speed`. Under overload the simulation
  slows down (the achieved real-time factor drops and is reported); physics steps and control
  ticks are never skipped.
- lockstep: the simulator advances to the next control tick (multiples of LOCKSTEP_TICK_S of sim
  time), sends that tick's telemetry, then waits until every armed drone whose companion is
  attached has answered the latest state it was sent (a SET_ATTITUDE_TARGET stamped with
  time_boot_ms >= that LOCAL_POSITION_NED's), or LOCKSTEP_TIMEOUT_S of
  wall time passes (counted). With no attached companion it paces at `speed` like real time, so a
  GCS can still arm and take off at a human pace.

Clock hold (`hold=True`, `sitl run --hold`; control over Zenoh, simulator/clock_control.py): while
held no physics step runs, the endpoints keep serving (commands take effect at the held time), the
held tick's telemetry is repeated every HELD_REPEAT_S of wall time so companions can attach, and
the lockstep barrier neither waits nor times out nor detaches anyone. Holds happen on the tick grid.

A lockstep clock also holds while the simulator's Zenoh session has lost its router (`bus_up`, a
client of `fleet router`): the companions would fly their ticks without truth or neighbours. It
runs again as soon as the router is back; each outage is kept for sim_metrics.json.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from simulator import clock_control as cc
from simulator.lockstep import LockstepBarrier
from simulator.sim import Simulation
from swarm_wire.barrier import BARRIER_PERIOD_S, encode_barrier

if TYPE_CHECKING:  # (imported where a publisher is made: simulator/cli.py)
    from simulator.view_stream import ViewPublisher

LOCKSTEP_TICK_S = 0.02
LOCKSTEP_TIMEOUT_S = 1.0
TELEMETRY_PERIOD_S = 0.004  # how often the runner offers the endpoints a chance to send (sim s)
REALTIME_PASS_STEPS = 2  # real time: physics steps per loop pass (4 ms at 500 Hz; a setpoint waits <= 2 ms more)
CLOCK_IO_PERIOD_S = 0.005  # while the clock runs: how often (wall) clock commands and status queries are served
BUS_CHECK_PERIOD_S = 0.1  # how often (wall) the Zenoh router's presence is checked (bus_up)
BUS_REJOIN_GRACE_S = 5.0  # after a router outage the barrier waits this long (wall) before it times out
RTF_WINDOW_S = 1.0
STEADY_AFTER_S = 2.0  # sim s after the mission clock starts from which setpoint ages count as steady state
COLLISION_LOG_PER_S = 20  # collision log lines per second of sim time, at most


class AgeHistogram:
    """Ages rounded to 0.01 ms bins up to 2 s (beyond: the last bin; the maximum is kept exactly):
    fixed memory however long the run. A percentile is the sample at rank ceil(q n) (numpy's
    "inverted_cdf" method) to within half a bin."""

    BIN_S = 1e-5
    BINS = 200_000

    def __init__(self) -> None:
        self.counts = np.zeros(self.BINS, np.int64)
        self.max_s = 0.0

    def add(self, ages_s: np.ndarray) -> None:
        if ages_s.size:
            np.add.at(self.counts, np.rint(np.clip(ages_s / self.BIN_S, 0, self.BINS - 1)).astype(np.int64), 1)
            self.max_s = max(self.max_s, float(ages_s.max()))

    def summary_ms(self) -> dict[str, float] | None:
        """p50/p99/max in ms; None with no sample."""
        n = int(self.counts.sum())
        if n == 0:
            return None
        cum = np.cumsum(self.counts)
        def pct(q: float) -> float:
            return round(float(np.searchsorted(cum, q / 100.0 * n) * self.BIN_S * 1e3), 2)
        return {"p50": pct(50), "p99": pct(99), "max": round(self.max_s * 1e3, 2), "samples": n}


@dataclass
class RunnerStats:
    wall_start_s: float = field(default_factory=time.monotonic)
    lockstep_timeouts: int = 0
    lockstep_waits: int = 0
    rtf: float = 0.0
    # setpoint ages of the OFFBOARD drones, sampled each 20 ms tick, over the whole run and over the
    # mission's steady state: from STEADY_AFTER_S after the mission clock started (every flying drone
    # OFFBOARD), so the entry into OFFBOARD and the GCS commands around it are not counted
    setpoint_age: AgeHistogram = field(default_factory=lambda: AgeHistogram())
    setpoint_age_mission: AgeHistogram | None = None  # None until the steady state starts
    _rtf_mark: tuple[float, float] = (0.0, 0.0)  # (wall, sim)

    def update_rtf(self, wall_s: float, sim_s: float) -> None:
        w0, s0 = self._rtf_mark
        if w0 == 0.0:
            self._rtf_mark = (wall_s, sim_s)
        elif wall_s - w0 >= RTF_WINDOW_S:
            self.rtf = (sim_s - s0) / (wall_s - w0)
            self._rtf_mark = (wall_s, sim_s)


class SitlRunner:
    """Owns the loop; `endpoints` is the MAVLink adapter (or None for a headless run)."""

    view_publisher: ViewPublisher | None = None  # full truth for `gcs view`, at the truth rate

    def __init__(self, sim: Simulation, endpoints, lockstep: bool = False, speed: float = 1.0,
                 truth_publisher=None, truth_period_s: float = 0.02, recorder=None,
                 on_tick: Callable[[SitlRunner], None] | None = None, hold: bool = False,
                 clock_link=None, log: Callable[[str], None] | None = None,
                 barrier_publisher: Callable[[bytes], None] | None = None,
                 bus_up: Callable[[], bool] | None = None) -> None:
        if not (speed > 0 and np.isfinite(speed)):
            raise ValueError(f"speed must be a positive number, got {speed}")
        self.sim = sim
        self.endpoints = endpoints
        self.lockstep = lockstep
        self.speed = speed
        self.truth_publisher = truth_publisher
        self.truth_period_s = truth_period_s
        self.on_tick = on_tick
        self.recorder = recorder
        self.stats = RunnerStats()
        self.stopped = False
        self._next_send_t = 0.0
        self._next_truth_t = 0.0
        self._next_sensor_t = 0.0
        self._next_rtf_t = 0.0
        self._mission_started = False
        self._mission_start_t_s = 0.0
        self._next_eso_t = 0.0
        self._sensors: dict = {}
        # drones whose companion missed a tick are away (not waited for) until they answer a recent
        # state: a few numpy operations per poll on the endpoint's answer/sent arrays, whatever N.
        # Its status goes out on swarm/<fleet>/sim/barrier (barrier_publisher) on every change.
        self.barrier = LockstepBarrier(sim.n)
        self.barrier_publisher = barrier_publisher
        self._barrier_next_wall = 0.0
        self._attached_sent = np.zeros(sim.n, dtype=bool)
        self.bus_up = bus_up
        self.bus_hold = False  # lockstep, and the Zenoh router is gone: held until it is back
        self.bus_outages: list[dict[str, float | None]] = []  # {"t_s", "wall_s"} per router outage
        self._bus_lost_wall = 0.0
        self._bus_next_check = 0.0
        self._grace_until_wall = 0.0  # the barrier's first waits after a router outage last until then
        # clock hold (see the module docstring); clock_link: a ZenohClockLink-like object or None
        self.held = bool(hold)
        self.hold_at_t_s: float | None = None
        self.clock_link = clock_link
        self.clock_drops = 0  # malformed clock commands, dropped
        self._log = log if log is not None else (lambda text: print(text, flush=True))
        self._status_next_wall = 0.0
        self._held_repeat_wall = 0.0
        self._held_tick_sent = False
        self._collisions_logged = 0
        self._collision_log_sec, self._collision_log_n = -1, 0

    def stop(self) -> None:
        self.stopped = True

    # ---- pieces --------------------------------------------------------------------------
    def _io(self, wait_s: float, wake_on_datagram: bool = True) -> None:
        """Wait up to wait_s, then handle every pending datagram. wake_on_datagram: the wait ends at
        the first datagram (lockstep, held clock); False: the full wait (real-time pacing, where a
        setpoint takes effect at the next physics step anyway, so waking for each of 50 arriving
        datagrams would only cost CPU)."""
        if self.endpoints is None or not wake_on_datagram:
            if wait_s > 0:
                time.sleep(wait_s)
            wait_s = 0.0
        if self.endpoints is not None:
            self.endpoints.poll(self.sim.t_s, wait_s)

    def _after_step(self) -> None:
        t = self.sim.t_s
        if len(self.sim.collisions) != self._collisions_logged:
            self._log_collisions()
        if self.recorder is not None:
            self.recorder.sample()
        if t + 1e-9 >= self._next_send_t:
            self._send_telemetry(t)
        if t + 1e-9 >= self._next_truth_t:
            self._next_truth_t = t + self.truth_period_s
            self._sample_setpoint_age()
            self._check_mission_start(t)
            if self.truth_publisher is not None:
                self.truth_publisher.publish(t, self.sim.physics.pos_ned_m)
            if self.view_publisher is not None:
                self.view_publisher.publish(self.sim)

    def _log_collisions(self) -> None:
        """Each new collision/crash as one log line at once, with its sim time (the STATUSTEXT goes
        out from the drone's endpoint with the next telemetry). At most COLLISION_LOG_PER_S lines per
        second of sim time (a drone grinding along an obstacle with CRASH_STOP 0 hits it every
        step); the rest are counted in one line."""
        events = self.sim.collisions
        new = events[self._collisions_logged:]
        self._collisions_logged = len(events)
        sec = int(self.sim.t_s)
        if sec != self._collision_log_sec:
            self._collision_log_sec, self._collision_log_n = sec, 0
        for e in new:
            self._collision_log_n += 1
            if self._collision_log_n <= COLLISION_LOG_PER_S:
                self._log(f"sitl: t = {e.t_s:.3f} s: {'CRASH' if e.stopped else 'COLLISION'} {e.describe()}")
            elif self._collision_log_n == COLLISION_LOG_PER_S + 1:
                self._log(f"sitl: t = {e.t_s:.3f} s: more collisions this second, not logged "
                          "(all in sim_metrics.json collision_events)")

    def _send_telemetry(self, t: float) -> None:
        self._next_send_t = t + TELEMETRY_PERIOD_S
        if t + 1e-9 >= self._next_sensor_t:
            self._next_sensor_t = t + 0.1
            self._sensors = self.sim.sensors()
        else:
            self._sensors = {}
        if self.endpoints is not None:
            if t + 1e-9 >= self._next_rtf_t:  # the achieved real-time factor, visible to any GCS
                self._next_rtf_t = t + 1.0
                self.endpoints.send_named_float("RTF", self.stats.rtf, t)
            if t + 1e-9 >= self._next_eso_t:
                self._next_eso_t = t + 0.1
                self._send_attitude_debug(t)
            self.endpoints.send_due(t, self._sensors)
            self.barrier.note_sent(int(round(t * 1000)), time.monotonic())

    # ---- clock hold ------------------------------------------------------------------------
    def clock_status(self) -> cc.ClockStatus:
        return cc.ClockStatus(round(self.sim.t_s, 6), self.held, self.hold_at_t_s)

    def _publish_status(self) -> None:
        self._status_next_wall = time.monotonic() + cc.STATUS_PERIOD_S
        if self.clock_link is not None:
            try:
                self.clock_link.publish(self.clock_status())
            except Exception as exc:  # the clock status is best effort
                self._log(f"sitl: clock status not published: {exc!r}")

    def _publish_barrier(self) -> None:
        """The barrier status (who is attached, who is away) on a change and every BARRIER_PERIOD_S of wall time."""
        if self.barrier_publisher is None:
            return
        now = time.monotonic()
        attached = np.zeros(self.sim.n, dtype=bool) if self.endpoints is None else self.endpoints.answer_ms() >= 0
        if not (self.barrier.changed or now >= self._barrier_next_wall or not np.array_equal(attached,
                                                                                             self._attached_sent)):
            return
        self.barrier.changed = False
        self._attached_sent = attached
        self._barrier_next_wall = now + BARRIER_PERIOD_S
        try:
            self.barrier_publisher(encode_barrier(self.sim.t_s, self.held, self.barrier.away, attached))
        except Exception as exc:  # best effort, as the clock status
            self._log(f"sitl: barrier status not published: {exc!r}")

    def hold(self) -> None:
        """Hold the clock now (at the current sim time)."""
        if not self.held:
            self.held = True
            self.hold_at_t_s = None
            self._held_repeat_wall = time.monotonic() + cc.HELD_REPEAT_S
            self._log(f"sitl: clock held at t = {self.sim.t_s:.3f} s")
        self._publish_status()

    def release(self, hold_at_t_s: float | None = None) -> None:
        """Run the clock; with hold_at_t_s, hold again when sim time reaches it (tick grid)."""
        t = self.sim.t_s
        target = None if hold_at_t_s is None else cc.on_grid(hold_at_t_s)
        if target is not None and target <= t + 1e-9:  # already there (or past it): stay held here
            self.hold_at_t_s = None
            self.hold()
            return
        self.hold_at_t_s = target
        if self.held:
            self.held = False
            self._log(f"sitl: clock released at t = {t:.3f} s"
                      + (f", to hold at t = {target:.3f} s" if target is not None else ""))
        self._publish_status()

    def apply_clock_command(self, payload: bytes) -> bool:
        """Apply one clock command payload; malformed ones are dropped and counted (False)."""
        try:
            cmd = cc.parse_command(payload)
        except cc.ClockPayloadError as exc:
            self.clock_drops += 1
            if self.clock_drops % 100 == 1:
                self._log(f"sitl: dropped malformed clock command ({exc}); {self.clock_drops} dropped so far")
            return False
        if cmd.action == "release":
            self.release(cmd.hold_at_t_s)
        else:
            nxt = cc.next_tick_at_or_after(self.sim.t_s)
            if nxt <= self.sim.t_s + 1e-9:
                self.hold()
            else:
                self.hold_at_t_s = nxt
                self._publish_status()
        return True

    def _clock_io(self) -> None:
        link = self.clock_link
        if link is None:
            return
        try:
            payloads = link.poll()
        except Exception:  # a broken link must not stop the simulator
            payloads = []
        for payload in payloads:
            self.apply_clock_command(payload)
        if time.monotonic() >= self._status_next_wall:
            self._publish_status()
        self._publish_barrier()
        try:
            link.answer_queries(self.clock_status())
        except Exception:
            pass

    def _check_bus(self) -> None:
        """Hold a lockstep clock while the Zenoh router is gone (see the module docstring)."""
        now = time.monotonic()
        if self.bus_up is None or now < self._bus_next_check:
            return
        self._bus_next_check = now + BUS_CHECK_PERIOD_S
        try:
            up = self.bus_up()
        except Exception:  # a session being torn down
            up = False
        t = self.sim.t_s
        if not up and not self.bus_hold and self._bus_lost_wall == 0.0:
            self._bus_lost_wall = now
            self.bus_outages.append({"t_s": round(t, 3), "wall_s": None})
            self.bus_hold = self.lockstep
            self._log(f"sitl: lost the Zenoh router at t = {t:.3f} s: " +
                      ("the lockstep clock waits for it (no companion flies a tick without its neighbours)"
                       if self.lockstep else "the companions fly without truth and neighbours until it is back"))
        elif up and self._bus_lost_wall:
            wall = now - self._bus_lost_wall
            self.bus_outages[-1]["wall_s"] = round(wall, 3)
            self._bus_lost_wall = 0.0
            self.bus_hold = False
            self._grace_until_wall = now + BUS_REJOIN_GRACE_S
            self._log(f"sitl: the Zenoh router is back after {wall:.1f} s: the clock runs again at t = {t:.3f} s")

    def _check_hold_at(self) -> None:
        if self.hold_at_t_s is not None and self.sim.t_s >= self.hold_at_t_s - 1e-9:
            self.hold()

    def _serve_held(self) -> None:
        """One pass while held: serve the endpoints, repeat the held tick's telemetry."""
        t = self.sim.t_s
        if not self._held_tick_sent:  # the held time's own telemetry tick, once (e.g. t = 0 at start)
            self._held_tick_sent = True
            if t + 1e-9 >= self._next_send_t:
                self._send_telemetry(t)
            self._held_repeat_wall = time.monotonic() + cc.HELD_REPEAT_S
        now = time.monotonic()
        if now >= self._held_repeat_wall:
            self._held_repeat_wall = now + cc.HELD_REPEAT_S
            if self.endpoints is not None:
                self.endpoints.resend_tick(t)  # the same bytes again: nothing random is drawn
            if self.truth_publisher is not None:
                # the held time's truth too: a companion host that attaches while the clock is held
                # (gcs demo starts held at t = 0) must hear the truth stream before it reports READY;
                # receivers ignore a repeated snapshot
                self.truth_publisher.publish(t, self.sim.physics.pos_ned_m)
        self._io(min(0.005, max(0.0, self._held_repeat_wall - time.monotonic())))

    def _send_attitude_debug(self, t: float) -> None:
        """Each attitude controller's AttitudeController.DEBUG_VECT telemetry at 10 Hz (e.g. the ESO's
        disturbance estimate, N m body FRD, as "ESO_D"), from the drones that fly that controller."""
        ap = self.sim.autopilot
        for ctrl in ap.att_ctrls.values():
            if not ctrl.DEBUG_VECT:
                continue
            tel = ctrl.telemetry()
            rows = np.flatnonzero(ap.p.per_drone("ATT_CTRL") == ctrl.param_id)
            for key, name in ctrl.DEBUG_VECT.items():
                for i in rows:
                    self.endpoints.send_debug_vect(int(i), name, tel[key][i], t)

    def _check_mission_start(self, t: float) -> None:
        """The world's mission clock (e.g. the race timer) starts when every flying drone is OFFBOARD,
        the same instant the batch runner uses."""
        if self._mission_started:
            return
        ap, ph = self.sim.autopilot, self.sim.physics
        live = ~ph.crashed
        if live.any() and np.all(ap.armed[live] & (ap.mode[live] == 5)):  # FlightMode.OFFBOARD
            self._mission_started = True
            self._mission_start_t_s = t
            self.sim.world.on_mission_start(t)

    def _sample_setpoint_age(self) -> None:
        ap = self.sim.autopilot
        st = self.stats
        if (st.setpoint_age_mission is None and self._mission_started
                and ap.t_s >= self._mission_start_t_s + STEADY_AFTER_S - 1e-9):
            st.setpoint_age_mission = AgeHistogram()
        off = (ap.mode == 5) & ap.armed  # FlightMode.OFFBOARD
        if np.any(off):
            ages_s = ap.t_s - ap.sp_rx_t_s[off]
            st.setpoint_age.add(ages_s)
            if st.setpoint_age_mission is not None:
                st.setpoint_age_mission.add(ages_s)

    def _advance(self, sim_dt_s: float) -> None:
        steps = int(round(sim_dt_s / self.sim.dt_s))
        for _ in range(max(steps, 1)):
            self.sim.step()
            self._after_step()

    def _waiting_mask(self) -> np.ndarray:
        """(n,) bool: armed drones with an attached companion that have not answered their latest state yet."""
        ep = self.endpoints
        cand = self.sim.autopilot.armed & ~self.sim.physics.crashed
        waiting = self.barrier.waiting(cand, ep.answer_ms(), ep.state_sent_ms(), self.sim.t_s, time.monotonic())
        back = self.barrier.pop_rejoined()
        if back:
            ids = [a.drone for a in back]
            self._log(f"sitl: drone(s) {ids[:10]}{' ...' if len(ids) > 10 else ''} answer in time again at "
                      f"t = {self.sim.t_s:.3f} s (away since t = {min(a.from_t_s for a in back):.3f} s): "
                      "waited for from this tick on")
        return waiting

    def _waiting_for(self) -> list[int]:
        """Armed drones with an attached companion that have not answered their latest state yet."""
        if self.endpoints is None:
            return []
        return np.flatnonzero(self._waiting_mask()).tolist()

    # ---- loops ---------------------------------------------------------------------------
    def run(self, duration_s: float | None = None) -> None:
        """Run until stop() (e.g. from a signal handler) or until duration_s of sim time."""
        end_t = np.inf if duration_s is None else self.sim.t_s + duration_s
        wall0 = time.monotonic()
        sim0 = self.sim.t_s
        tick = LOCKSTEP_TICK_S
        if self.held:
            self._log(f"sitl: clock held at t = {self.sim.t_s:.3f} s")
            self._publish_status()
        next_clock_io = -math.inf
        while not self.stopped and self.sim.t_s < end_t - 1e-9:
            if self.held or self.bus_hold or time.monotonic() >= next_clock_io:  # (a Zenoh poll per step cost ~2 %)
                next_clock_io = time.monotonic() + CLOCK_IO_PERIOD_S
                self._clock_io()
                self._check_bus()
            if self.held or self.bus_hold:
                self._serve_held()
                wall0, sim0 = time.monotonic(), self.sim.t_s  # re-anchor real-time pacing on release
                if self.on_tick is not None:
                    self.on_tick(self)
                continue
            self._held_tick_sent = False
            now = time.monotonic()
            self.stats.update_rtf(now, self.sim.t_s)
            if self.lockstep and self.barrier.away.any():
                self._waiting_mask()  # an away companion that answers in time rejoins, also while none ticks
            attached = self.lockstep and self._any_attached()
            if attached:
                # to the next multiple of the tick, so ticks and 50 Hz streams share one grid
                nxt = (np.floor(self.sim.t_s / tick + 1e-6) + 1.0) * tick
                self._advance(nxt - self.sim.t_s)
                self._lockstep_wait()
                wall0, sim0 = time.monotonic(), self.sim.t_s  # re-anchor real-time pacing
            else:
                target = sim0 + (now - wall0) * self.speed
                behind = target - self.sim.t_s
                pass_s = REALTIME_PASS_STEPS * self.sim.dt_s
                if behind >= pass_s:
                    chunk = min(behind, 0.05)  # never more than 50 ms of sim per pass: keeps I/O responsive
                    if self.hold_at_t_s is not None:  # stop exactly at a scheduled hold
                        chunk = min(chunk, self.hold_at_t_s - self.sim.t_s)
                    if chunk > 0.5 * self.sim.dt_s:
                        self._advance(chunk)
                    if behind > 0.25:  # overloaded: slow down instead of skipping ticks
                        wall0, sim0 = time.monotonic(), self.sim.t_s
                    if behind >= 2.0 * pass_s:  # catching up; on time, the wait below polls next
                        self._io(0.0)
                else:
                    self._io(max(0.0, (pass_s - behind) / self.speed), wake_on_datagram=False)
            self._check_hold_at()
            if self.on_tick is not None:
                self.on_tick(self)

    def _any_attached(self) -> bool:
        """Some armed drone has a companion that answers (has answered, and is not away): lockstep
        ticks; else the clock paces at `speed`, so away companions can answer in time and rejoin."""
        ep = self.endpoints
        if ep is None:
            return False
        return bool(np.any((ep.answer_ms() >= 0) & self.sim.autopilot.armed & ~self.barrier.away))

    def _lockstep_wait(self) -> None:
        # after a router outage the companions need a moment to hear the bus again (fleet/presence.py)
        start = time.monotonic()
        deadline = max(start + LOCKSTEP_TIMEOUT_S, self._grace_until_wall)
        self._io(0.0)
        self.stats.lockstep_waits += 1
        while not self.stopped:
            waiting = self._waiting_mask()
            if not waiting.any():
                return
            self._check_bus()
            if self.bus_hold:  # the router went while waiting: the clock holds, nobody times out
                return
            left = deadline - time.monotonic()
            if left <= 0:
                self.stats.lockstep_timeouts += 1
                self._grace_until_wall = 0.0
                ids = self.barrier.detach(waiting, self.endpoints.answer_ms(), self.sim.t_s)
                self._publish_barrier()
                more = " ..." if len(ids) > 10 else ""
                self._log(f"sitl: lockstep timeout at t = {self.sim.t_s:.3f} s: no setpoint within "
                          f"{time.monotonic() - start:.1f} s from drone(s) {ids[:10]}{more} "
                          "(away: not waited for until they answer a state in time)")
                return
            self._io(min(left, 0.005))
