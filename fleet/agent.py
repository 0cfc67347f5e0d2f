"""One drone's companion logic without I/O, shared by the companion host and the batch runner.

An `Agent` holds what a companion decides on sim time, apart from sockets: when the control tick
is due (the 20 ms sim-time grid the lockstep barrier also uses), how a controller's setpoint is
validated and clipped into what SET_ATTITUDE_TARGET carries (float32 fields), when the bus
publish is due (a sim-time rate limiter), when a mission starts (at once or at a scheduled sim
time) and PX4's OFFBOARD entry rule (request OFFBOARD only after setpoints have streamed for
COM_OF_STRM_T, retry every MODE_RETRY_S of sim time). The host (fleet/host.py) turns its
decisions into MAVLink and Zenoh; the batch runner (fleet/batch.py) into autopilot calls.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fleet.bus.bus import RateLimiter
from fleet.controllers.base import Controller, Observation, Setpoint

MODE_RETRY_S = 0.5  # sim seconds between OFFBOARD requests while a mission waits for it
_EPS = 1e-6
TYPE_MASK_IGNORE_RATES = 1 | 2 | 4  # SET_ATTITUDE_TARGET: body roll/pitch/yaw rates ignored


@dataclass(frozen=True)
class AttitudeCommand:
    """A validated setpoint exactly as SET_ATTITUDE_TARGET carries it (float32-rounded fields)."""

    type_mask: int
    q_wxyz: np.ndarray  # (4,)
    rates_body_radps: np.ndarray  # (3,)
    thrust_01: float


def _f32(a: np.ndarray) -> np.ndarray:
    return np.asarray(a, dtype=float).astype(np.float32).astype(float)


def wire_setpoint(sp: Setpoint) -> AttitudeCommand | None:
    """The setpoint as it goes on the wire: thrust clipped to [0, 1], float32 fields; None if not finite
    (a controller bug is never sent: the previous setpoint keeps streaming)."""
    q = np.asarray(sp.quat_wxyz, dtype=float)
    if q.shape != (4,) or not (np.all(np.isfinite(q)) and math.isfinite(sp.thrust_01)):
        return None
    thr = float(np.float32(min(max(float(sp.thrust_01), 0.0), 1.0)))
    if sp.body_rates_radps is None:
        return AttitudeCommand(TYPE_MASK_IGNORE_RATES, _f32(q), np.zeros(3), thr)
    rates = np.asarray(sp.body_rates_radps, dtype=float)
    if rates.shape != (3,) or not np.all(np.isfinite(rates)):
        return None
    return AttitudeCommand(0, _f32(q), _f32(rates), thr)


def next_tick_after(t_s: float, period_s: float) -> float:
    """The next control tick strictly after t_s on the sim-time grid k * period_s."""
    return (math.floor(t_s / period_s + _EPS) + 1) * period_s


class Agent:
    """One drone's decisions on sim time (no sockets). See the module docstring."""

    def __init__(self, drone_id: int, controller: Controller, control_rate_hz: float = 50.0,
                 bus_rate_hz: float = 20.0, offboard_stream_s: float = 0.3) -> None:
        self.drone_id = drone_id
        self.controller = controller
        self.period_s = 1.0 / control_rate_hz
        self.bus_rate = RateLimiter(bus_rate_hz)
        self.offboard_stream_s = offboard_stream_s
        self.next_tick_t_s = -1.0
        self.ticks = 0
        self.late_ticks = 0
        self.last_command: AttitudeCommand | None = None
        self.first_setpoint_t_s = math.inf
        self.mission_active = False
        self.mission_id = ""
        self.mission_start_t_s: float | None = None  # scheduled start (sim time), pending until reached
        self._pending_mission: str | None = None
        self._last_offboard_req_t_s = -math.inf

    # ---- control tick ---------------------------------------------------------------------
    def tick_due(self, t_s: float) -> bool:
        """True when a state at t_s reaches the next control tick (then call `control`)."""
        return t_s + _EPS >= self.next_tick_t_s

    def begin_tick(self, t_s: float) -> None:
        """Advance the tick grid past t_s (counts a late tick when one or more were missed)."""
        if self.next_tick_t_s >= 0 and t_s - self.next_tick_t_s > self.period_s + _EPS:
            self.late_ticks += 1
        self.next_tick_t_s = next_tick_after(t_s, self.period_s)
        self.ticks += 1

    def accept(self, t_s: float, sp: Setpoint) -> AttitudeCommand | None:
        """Validate the controller's output; the latest valid command keeps streaming."""
        cmd = wire_setpoint(sp)
        if cmd is not None:
            self.last_command = cmd
            self.first_setpoint_t_s = min(self.first_setpoint_t_s, t_s)
        return cmd

    def publish_due(self, t_s: float) -> bool:
        """The bus publish schedule (rate-limited on sim time)."""
        return self.bus_rate.due(t_s)

    # ---- mission --------------------------------------------------------------------------
    def schedule_mission(self, mission_id: str, start_t_s: float | None) -> None:
        """Start the mission at sim time start_t_s (None: at the next tick)."""
        self._pending_mission = mission_id
        self.mission_start_t_s = start_t_s

    def mission_due(self, t_s: float) -> bool:
        """True once, at the first tick at or after the scheduled start (then call `start_mission`)."""
        if self._pending_mission is None:
            return False
        return self.mission_start_t_s is None or t_s + _EPS >= self.mission_start_t_s

    def start_mission(self, obs: Observation) -> None:
        """The mission-start hook: the controller's on_mission_start, then OFFBOARD is requested."""
        self.mission_id = self._pending_mission or self.mission_id
        self._pending_mission = None
        self.mission_active = True
        hook = getattr(self.controller, "on_mission_start", None)
        if hook is not None:
            hook(obs)

    def stop_mission(self) -> None:
        self.mission_active = False
        self._pending_mission = None

    def offboard_request_due(self, t_s: float, armed: bool, offboard: bool) -> bool:
        """PX4's entry rule: OFFBOARD is asked for only after setpoints streamed for COM_OF_STRM_T,
        and again every MODE_RETRY_S of sim time until the drone is in it."""
        if not (self.mission_active and armed and not offboard):
            return False
        if t_s - self.first_setpoint_t_s < self.offboard_stream_s - _EPS:
            return False
        if t_s - self._last_offboard_req_t_s < MODE_RETRY_S - _EPS:
            return False
        self._last_offboard_req_t_s = t_s
        return True
