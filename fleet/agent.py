"""One drone's companion logic without I/O, shared by the companion host and the batch runner.

An `Agent` holds what a companion decides on sim time, apart from sockets: when the control tick
is due (the 20 ms sim-time grid the lockstep barrier also uses), how a controller's setpoint is
validated and clipped into what SET_ATTITUDE_TARGET carries (float32 fields), when the bus
publish is due (a sim-time rate limiter), when a mission starts (at once or at a scheduled sim
time) and the OFFBOARD entry rule (request OFFBOARD only after setpoints have streamed for
max(COM_OF_STRM_T, OFFBOARD_STREAM_MIN_S), retry every MODE_RETRY_S of sim time; once the drone has
flown OFFBOARD in this mission, ask again only while it is in the offboard-loss failsafe's HOLD:
a drone the failsafe or the operator put into LAND, RTL or another mode stays there). The host (fleet/host.py) turns its
decisions into MAVLink and Zenoh; the batch runner (fleet/batch.py) into autopilot calls.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from itertools import repeat
from operator import is_not
from typing import ClassVar, Literal, cast

import numpy as np

from fleet.bus.bus import RateLimiter
from fleet.controllers.base import Controller, Observation, Setpoint, SetpointBatch, TrajectorySetpoint

MODE_RETRY_S = 0.5  # sim seconds between OFFBOARD requests while a mission waits for it
OFFBOARD_STREAM_MIN_S = 0.3  # a companion streams setpoints this long before it asks for OFFBOARD
_EPS = 1e-6
TYPE_MASK_IGNORE_RATES = 1 | 2 | 4  # SET_ATTITUDE_TARGET: body roll/pitch/yaw rates ignored


@dataclass(frozen=True)
class AttitudeCommand:
    """A validated setpoint exactly as SET_ATTITUDE_TARGET carries it (float32-rounded fields)."""

    kind: ClassVar[Literal["att"]] = "att"
    type_mask: int
    q_wxyz: np.ndarray  # (4,)
    rates_body_radps: np.ndarray  # (3,)
    thrust_01: float


# SET_POSITION_TARGET_LOCAL_NED type_mask ignore bits (POSITION_TARGET_TYPEMASK), per component
_TRAJ_BITS = (1, 2, 4, 8, 16, 32, 64, 128, 256)
TYPE_MASK_IGNORE_YAW, TYPE_MASK_IGNORE_YAW_RATE = 1024, 2048


@dataclass(frozen=True)
class TrajectoryCommand:
    """A validated trajectory setpoint as SET_POSITION_TARGET_LOCAL_NED (MAV_FRAME_LOCAL_NED) carries it:
    float32-rounded fields, NaN where not controlled, and the type_mask that ignores exactly those."""

    kind: ClassVar[Literal["traj"]] = "traj"
    type_mask: int
    pos_ned_m: np.ndarray  # (3,)
    vel_ned_mps: np.ndarray  # (3,)
    acc_ned_mps2: np.ndarray  # (3,)
    yaw_rad: float
    yaw_rate_radps: float


def _f32(a: np.ndarray) -> np.ndarray:
    return np.asarray(a, dtype=float).astype(np.float32).astype(float)


def wire_trajectory(sp: TrajectorySetpoint) -> TrajectoryCommand | None:
    """A TrajectorySetpoint as it goes on the wire (float32 fields, NaN = ignored, type_mask from the
    NaNs); None for wrong shapes, an infinity, or nothing controlled (never sent)."""
    try:
        v = np.concatenate([np.asarray(sp.pos_ned_m, dtype=float).reshape(3),
                            np.asarray(sp.vel_ned_mps, dtype=float).reshape(3),
                            np.asarray(sp.acc_ned_mps2, dtype=float).reshape(3)])
        yaw, yaw_rate = float(sp.yaw_rad), float(sp.yaw_rate_radps)
    except (TypeError, ValueError, AttributeError):
        return None
    if np.isinf(v).any() or math.isinf(yaw) or math.isinf(yaw_rate) or np.isnan(v).all():
        return None
    nan = np.isnan(v)
    mask = sum(b for b, n in zip(_TRAJ_BITS, nan.tolist(), strict=True) if n)
    if math.isnan(yaw):
        mask |= TYPE_MASK_IGNORE_YAW
    if math.isnan(yaw_rate):
        mask |= TYPE_MASK_IGNORE_YAW_RATE
    v = v.astype(np.float32).astype(float)
    return TrajectoryCommand(int(mask), v[0:3], v[3:6], v[6:9], float(np.float32(yaw)), float(np.float32(yaw_rate)))


def wire_setpoint(sp: Setpoint | TrajectorySetpoint) -> AttitudeCommand | TrajectoryCommand | None:
    """The setpoint as it goes on the wire: thrust clipped to [0, 1], float32 fields; None if not finite
    (a controller bug is never sent: the previous setpoint keeps streaming). A TrajectorySetpoint goes
    through `wire_trajectory`."""
    if type(sp) is TrajectorySetpoint:
        return wire_trajectory(sp)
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
        # the companion's own rule: stream OFFBOARD_STREAM_MIN_S before asking (PX4's guidance; PX4 itself,
        # and our default COM_OF_STRM_T = 0, accept one setpoint), longer if the vehicle asks for more
        self.offboard_stream_s = max(float(offboard_stream_s), OFFBOARD_STREAM_MIN_S)
        self.next_tick_t_s = -1.0
        self.ticks = 0
        self.late_ticks = 0
        self._cmd_table: CommandTable | None = None  # set by CommandTable (batch runner): commands live there
        self._cmd_row = 0
        self.last_command = None
        self.first_setpoint_t_s = math.inf
        self.mission_active = False
        self.mission_id = ""
        self.mission_start_t_s: float | None = None  # scheduled start (sim time), pending until reached
        self._pending_mission: str | None = None
        self._last_offboard_req_t_s = -math.inf
        self.offboard_flown = False  # the drone has been in OFFBOARD during the current mission

    @property
    def last_command(self) -> AttitudeCommand | TrajectoryCommand | None:
        """The latest valid command (what keeps streaming); None before the first valid setpoint."""
        if self._cmd_table is not None:
            return self._cmd_table.command(self._cmd_row)
        return self._last_command

    @last_command.setter
    def last_command(self, cmd: AttitudeCommand | TrajectoryCommand | None) -> None:
        if self._cmd_table is not None:
            self._cmd_table.set_command(self._cmd_row, cmd)
        else:
            self._last_command = cmd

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

    def accept(self, t_s: float, sp: Setpoint | TrajectorySetpoint) -> AttitudeCommand | TrajectoryCommand | None:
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

    @property
    def mission_pending(self) -> bool:
        """A mission is scheduled and has not started yet."""
        return self._pending_mission is not None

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
        self.offboard_flown = False
        hook = getattr(self.controller, "on_mission_start", None)
        if hook is not None:
            hook(obs)

    def stop_mission(self) -> None:
        self.mission_active = False
        self._pending_mission = None

    def offboard_request_due(self, t_s: float, armed: bool, offboard: bool, holding: bool = True) -> bool:
        """OFFBOARD is asked for only after setpoints streamed for max(COM_OF_STRM_T, OFFBOARD_STREAM_MIN_S),
        and again every MODE_RETRY_S of sim time until the drone is in it. Once the drone has flown
        OFFBOARD in this mission, only while `holding` (in the offboard-loss failsafe's HOLD, not yet
        moved on to LAND): a drone that landed, or that the operator took over, is left alone."""
        if offboard and self.mission_active:
            self.offboard_flown = True
        if not (self.mission_active and armed and not offboard):
            return False
        if self.offboard_flown and not holding:
            return False
        if t_s - self.first_setpoint_t_s < self.offboard_stream_s - _EPS:
            return False
        if t_s - self._last_offboard_req_t_s < MODE_RETRY_S - _EPS:
            return False
        self._last_offboard_req_t_s = t_s
        return True


class CommandTable:
    """The latest valid commands of many agents as arrays, and `accept` for all of them at once.

    `CommandTable(agents)` attaches each agent (row = its position): its `last_command` then reads
    and writes the table's row, so `Agent.accept` and `CommandTable.accept` can be mixed.
    `accept(t_s, sps)` is exactly `[a.accept(t_s, sp) for a, sp in zip(agents, sps)]` (same
    validation, clipping and float32 rounding as `wire_setpoint`, same `last_command` and
    `first_setpoint_t_s`), vectorised: the batch runner's per-tick cost at N = 1000 drones would
    otherwise be ~5 us of Python per drone. Rows: `has` (a valid command exists), `type_mask`,
    `q_wxyz` (n, 4), `rates_body_radps` (n, 3), `thrust_01` (n,). Rows whose latest command is a
    TrajectoryCommand have `traj` set and their fields in `traj_type_mask`, `pos_ned_m`, `vel_ned_mps`,
    `acc_ned_mps2`, `yaw_rad`, `yaw_rate_radps` (`any_traj`: some row has; trajectory setpoints take
    the scalar path of `accept`, the attitude fast path is unchanged).
    """

    def __init__(self, agents: list[Agent]) -> None:
        n = len(agents)
        self.agents = agents
        self.has = np.zeros(n, dtype=bool)
        self.type_mask = np.zeros(n, dtype=np.int64)
        self.q_wxyz = np.zeros((n, 4))
        self.rates_body_radps = np.zeros((n, 3))
        self.thrust_01 = np.zeros(n)
        self.traj = np.zeros(n, dtype=bool)
        self.any_traj = False
        self.traj_type_mask = np.zeros(n, dtype=np.int64)
        self.pos_ned_m = np.full((n, 3), np.nan)
        self.vel_ned_mps = np.full((n, 3), np.nan)
        self.acc_ned_mps2 = np.full((n, 3), np.nan)
        self.yaw_rad = np.full(n, np.nan)
        self.yaw_rate_radps = np.full(n, np.nan)
        self._started = np.array([math.isfinite(a.first_setpoint_t_s) for a in agents], dtype=bool)
        self._all_started = bool(self._started.all())
        for r, a in enumerate(agents):
            cmd = a.last_command
            a._cmd_table, a._cmd_row = self, r
            a.last_command = cmd

    def command(self, r: int) -> AttitudeCommand | TrajectoryCommand | None:
        if not self.has[r]:
            return None
        if self.traj[r]:
            return TrajectoryCommand(int(self.traj_type_mask[r]), self.pos_ned_m[r].copy(), self.vel_ned_mps[r].copy(),
                                     self.acc_ned_mps2[r].copy(), float(self.yaw_rad[r]),
                                     float(self.yaw_rate_radps[r]))
        return AttitudeCommand(int(self.type_mask[r]), self.q_wxyz[r].copy(), self.rates_body_radps[r].copy(),
                               float(self.thrust_01[r]))

    def set_command(self, r: int, cmd: AttitudeCommand | TrajectoryCommand | None) -> None:
        if cmd is None:
            self.has[r] = False
            return
        self.has[r] = True
        if cmd.kind == "traj":
            self.traj[r] = self.any_traj = True
            self.traj_type_mask[r] = cmd.type_mask
            self.pos_ned_m[r] = cmd.pos_ned_m
            self.vel_ned_mps[r] = cmd.vel_ned_mps
            self.acc_ned_mps2[r] = cmd.acc_ned_mps2
            self.yaw_rad[r] = cmd.yaw_rad
            self.yaw_rate_radps[r] = cmd.yaw_rate_radps
            return
        if self.any_traj:
            self.traj[r] = False
            self.any_traj = bool(self.traj.any())
        self.type_mask[r] = cmd.type_mask
        self.q_wxyz[r] = cmd.q_wxyz
        self.rates_body_radps[r] = cmd.rates_body_radps
        self.thrust_01[r] = cmd.thrust_01

    def accept(self, t_s: float, sps: Sequence[Setpoint | TrajectorySetpoint]) -> np.ndarray:
        """Validate every agent's setpoint (== Agent.accept each); returns the rows accepted."""
        n = len(self.agents)
        ok = self._wire(sps) if len(sps) == n else None
        if ok is None:  # not the usual shapes: the scalar path, one agent at a time
            ok = np.array([a.accept(t_s, sp) is not None for a, sp in zip(self.agents, sps, strict=True)],
                          dtype=bool).reshape(n)
            self._started |= ok
            self._all_started = bool(self._started.all())
            return np.flatnonzero(ok)
        idx = np.flatnonzero(ok)
        if not self._all_started:
            new = idx[~self._started[idx]]
            for r in new.tolist():
                a = self.agents[r]
                a.first_setpoint_t_s = min(a.first_setpoint_t_s, t_s)
            self._started[new] = True
            self._all_started = bool(self._started.all())
        return idx

    def _wire(self, sps: Sequence[Setpoint | TrajectorySetpoint]) -> np.ndarray | None:
        """`wire_setpoint` for all rows at once, written into the table where valid; returns the valid
        mask, or None (nothing written) when the inputs are not all of the usual shapes."""
        n = len(sps)
        att = cast("Sequence[Setpoint]", sps)  # a TrajectorySetpoint has no quaternion: AttributeError, None
        arrays = type(sps) is SetpointBatch and sps.untouched  # no item made: the batch's arrays are its items
        try:
            if arrays:  # the same floats as the rows' quat_wxyz and float(thrust[b])
                batch = cast(SetpointBatch, sps)
                q = np.array(batch.quat, dtype=float)
                thr = np.array(batch.thrust, dtype=float)
            else:
                q = np.array([sp.quat_wxyz for sp in att], dtype=float)
                thr = np.array([sp.thrust_01 for sp in att], dtype=float)
        except (TypeError, ValueError, AttributeError):
            return None
        if q.shape != (n, 4) or thr.shape != (n,):
            return None
        ok = np.isfinite(q).all(axis=1) & np.isfinite(thr)
        mask = np.full(n, TYPE_MASK_IGNORE_RATES, dtype=np.int64)
        rates = np.zeros((n, 3))
        body = [] if arrays else [sp.body_rates_radps for sp in att]  # a SetpointBatch has no body rates
        if any(map(is_not, body, repeat(None))):
            for r, br in enumerate(body):
                if br is not None:
                    b = np.asarray(br, dtype=float)
                    if b.shape != (3,) or not np.all(np.isfinite(b)):
                        ok[r] = False
                    else:
                        mask[r] = 0
                        rates[r] = _f32(b)
        # min(max(x, 0.0), 1.0) as wire_setpoint writes it (Python's max/min keep x on ties, e.g. -0.0)
        thr = np.where(thr < 0.0, 0.0, thr)
        thr = np.where(thr > 1.0, 1.0, thr).astype(np.float32).astype(float)
        q = q.astype(np.float32).astype(float)
        if ok.all():  # the usual case: the new arrays are the table
            self.has[:] = True
            self.type_mask, self.q_wxyz, self.rates_body_radps, self.thrust_01 = mask, q, rates, thr
            if self.any_traj:  # every row is an attitude command again
                self.traj[:] = False
                self.any_traj = False
            return ok
        idx = np.flatnonzero(ok)
        if self.any_traj:
            self.traj[idx] = False
            self.any_traj = bool(self.traj.any())
        self.has[idx] = True
        self.type_mask[idx] = mask[idx]
        self.q_wxyz[idx] = q[idx]
        self.rates_body_radps[idx] = rates[idx]
        self.thrust_01[idx] = thr[idx]
        return ok
