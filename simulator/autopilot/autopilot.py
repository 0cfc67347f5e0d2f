"""Per-drone flight firmware, vectorised over N drones: modes, arming, failsafes, control cascade.

The autopilot sees the physics state (it plays the part of the flight controller's own state
estimator) and produces rotor-speed commands each physics step. The outside world talks to it only
through the methods below (the MAVLink adapter and the batch runner call them).
World NED, body FRD, quaternions wxyz body->world, simulation seconds.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from typing import cast

import numpy as np

from simulator.autopilot import battery as battery_mod
from simulator.autopilot import geofence as geofence_mod
from simulator.autopilot import mission as mission_mod
from simulator.autopilot import modes
from simulator.autopilot import position as position_mod
from simulator.autopilot.api import (
    ACCEPTED,
    IGNORE_ATTITUDE,
    IGNORE_PITCH_RATE,
    IGNORE_ROLL_RATE,
    IGNORE_THRUST,
    IGNORE_YAW_RATE,
    CommandResult,
    LandedState,
    MavResult,
    SnapshotRows,
    VehicleSnapshot,
    denied,
    temporarily_rejected,
)
from simulator.autopilot.attitude import REGISTRY as ATT_REGISTRY
from simulator.autopilot.attitude import AttitudeController, make
from simulator.autopilot.modes import FlightMode
from simulator.autopilot.params import FleetParams, ParamDef, ParamError, ParamStore
from simulator.physics import quaternion as quat
from simulator.physics._numba import jit
from simulator.physics.airframe import Airframe
from simulator.physics.mixer import Mixer

SEV_CRITICAL, SEV_WARNING, SEV_NOTICE, SEV_INFO = 2, 4, 5, 6

PARAM_DEFS = [
    ParamDef("ATT_CTRL", 0, 0, 9, is_int=True, doc="attitude controller: 0 pid, 1 belbic, 2 eso"),
    ParamDef("COM_OF_LOSS_T", 0.5, 0.05, 60.0, doc="offboard setpoint loss timeout (s)"),
    ParamDef("COM_OF_STRM_T", 0.0, 0.0, 10.0,
             doc="setpoints must stream this long before OFFBOARD (s); 0: one within COM_OF_LOSS_T, as PX4"),
    ParamDef("COM_OBL_HOLD_T", 3.0, 0.0, 600.0, doc="after offboard loss: hold this long, then land (s)"),
    ParamDef("COM_DISARM_LAND", 2.0, 0.0, 60.0, doc="auto-disarm this long after landing (s)"),
    ParamDef("COM_DISARM_PRFLT", 10.0, 0.0, 600.0, doc="auto-disarm if armed on ground without takeoff (s)"),
    ParamDef("MIS_TAKEOFF_ALT", 2.5, 0.5, 500.0, doc="default takeoff altitude above home (m)"),
    ParamDef("RTL_RETURN_ALT", 10.0, 1.0, 500.0, doc="RTL cruise altitude above home (m)"),
    ParamDef("OFFB_TILT_MAX", 60.0, 5.0, 89.0, doc="offboard attitude setpoints beyond this tilt are clamped (deg)"),
    ParamDef("CRASH_STOP", 1, 0, 1, is_int=True, doc="a collided drone is marked crashed and stops"),
]
# Read-only vehicle constants (min == max, so a set to another value is refused).
_INFO_DEFS = ("VEH_MASS_KG", "THR_MAX_N", "HOVER_THR")
_MAX_RATE_SP_RADPS = 20.0
# trajectory setpoints (set_position_target): sane ranges, per component
_MAX_TRAJ_POS_M = 1.0e5
_MAX_TRAJ_VEL_MPS = 30.0  # MPC_XY_VEL_MAX's upper bound
_MAX_TRAJ_ACC_MPS2 = 50.0
_MAX_TRAJ_YAW_RAD = 4.0 * math.pi
_TRAJ_LIMITS = (_MAX_TRAJ_POS_M,) * 3 + (_MAX_TRAJ_VEL_MPS,) * 3 + (_MAX_TRAJ_ACC_MPS2,) * 3 + (
    _MAX_TRAJ_YAW_RAD, _MAX_RATE_SP_RADPS)
_TRAJ_FIELDS = ("position",) * 3 + ("velocity",) * 3 + ("acceleration",) * 3 + ("yaw", "yaw rate")
SP_KIND_ATTITUDE, SP_KIND_TRAJECTORY = 0, 1  # Autopilot.sp_kind: the last accepted offboard setpoint's kind
_CUSTOM_MODE = np.array([modes.encode(m) for m in sorted(FlightMode)], dtype=np.int64)  # by FlightMode value
_TILT_PREARM_RAD = float(np.radians(30))
# flight modes as plain ints for array comparisons (an IntEnum operand costs numpy ~4 us a compare)
_MODE_HOLD = int(FlightMode.HOLD)
_MODE_LAND = int(FlightMode.LAND)
_MODE_MISSION = int(FlightMode.MISSION)
_MODE_OFFBOARD = int(FlightMode.OFFBOARD)
_MODE_RTL = int(FlightMode.RTL)
_MODE_TAKEOFF = int(FlightMode.TAKEOFF)
_RATE_BITS = np.array([IGNORE_ROLL_RATE, IGNORE_PITCH_RATE, IGNORE_YAW_RATE], dtype=np.int64)


class Autopilot:
    """Firmware for n drones over one QuadPhysics. See docs/architecture.md (Autopilot API)."""

    def __init__(self, physics, airframe: Airframe, extra_param_defs: Sequence[ParamDef] = (),
                 home_ned_m: np.ndarray | None = None, pos_rate_div: int = 10) -> None:
        self.physics = physics
        self.airframe = airframe
        n = self.n = physics.pos_ned_m.shape[0]
        info = [
            ParamDef("VEH_MASS_KG", airframe.mass_kg, airframe.mass_kg, airframe.mass_kg, doc="vehicle mass (kg)"),
            ParamDef("THR_MAX_N", airframe.max_thrust_N, airframe.max_thrust_N, airframe.max_thrust_N,
                     doc="thrust at normalised thrust 1 (N); thrust_N = thrust_01 * THR_MAX_N"),
            ParamDef("HOVER_THR", airframe.hover_thrust_01, airframe.hover_thrust_01, airframe.hover_thrust_01,
                     doc="normalised hover thrust"),
        ]
        defs = list(PARAM_DEFS) + info + position_mod.PARAM_DEFS + battery_mod.PARAM_DEFS
        defs += mission_mod.PARAM_DEFS + geofence_mod.PARAM_DEFS
        for cls in ATT_REGISTRY.values():
            defs += cls.PARAM_DEFS
        defs += list(extra_param_defs)
        self.params: list[ParamStore] = [ParamStore(defs) for _ in range(n)]
        self.p = FleetParams(self.params)
        self.events: deque[tuple[int, int, str]] = deque(maxlen=1000)
        self.mixer = Mixer(airframe)
        self.battery = battery_mod.Battery(n, self.p)
        self.mission = mission_mod.MissionExecutor(n)  # AUTO.MISSION (mission.py)
        self.geofence = geofence_mod.Geofence(n)
        self.pos_ctrl = position_mod.PositionController(n, airframe.mass_kg, airframe.gravity_mps2,
                                                        airframe.max_thrust_N, self.p)
        self.att_ctrls: dict[int, AttitudeController] = {}
        self.pos_rate_div = pos_rate_div
        self._step_count = 0
        self.t_s = 0.0

        self.armed = np.zeros(n, dtype=bool)
        self.mode = np.full(n, int(FlightMode.HOLD))
        self.home_ned_m = physics.pos_ned_m.copy() if home_ned_m is None else np.array(home_ned_m, float)
        self.pos_sp = physics.pos_ned_m.copy()
        self.yaw_sp = quat.yaw(physics.quat_wxyz)
        self.rtl_phase = np.zeros(n, dtype=int)  # 0 climb, 1 transit, 2 land
        self.cruise_speed_mps = np.full(n, np.nan)  # horizontal speed limit (DO_CHANGE_SPEED); NaN: MPC_XY_VEL_MAX
        self.has_flown = np.zeros(n, dtype=bool)
        self.landed_time_s = np.zeros(n)
        self.in_air_hold_failsafe = np.zeros(n, dtype=bool)
        self.failsafe_t_s = np.full(n, np.nan)
        self.low_batt_stage = np.zeros(n, dtype=int)
        self.crash_reported = np.zeros(n, dtype=bool)  # the crash has been handled (disarmed)
        self.crash_announced = np.zeros(n, dtype=bool)  # its CRITICAL STATUSTEXT has gone out (crash_event)
        # offboard setpoint state
        self.sp_q = quat.identity(n)
        self.sp_rates = np.zeros((n, 3))
        self.sp_thrust_01 = np.zeros(n)
        self.sp_mask = np.zeros(n, dtype=int)
        self.sp_rx_t_s = np.full(n, -np.inf)
        self.sp_stream_start_t_s = np.full(n, np.inf)
        self.rejected_setpoints = np.zeros(n, dtype=int)
        # offboard trajectory setpoints (set_position_target; world NED, NaN = not controlled)
        self.sp_kind = np.zeros(n, dtype=np.int8)  # SP_KIND_ATTITUDE / SP_KIND_TRAJECTORY
        self.sp_pos = np.full((n, 3), np.nan)
        self.sp_vel = np.full((n, 3), np.nan)
        self.sp_acc = np.full((n, 3), np.nan)
        self.sp_yaw = np.full(n, np.nan)
        self.sp_yaw_rate = np.full(n, np.nan)
        self.traj_active = np.zeros(n, dtype=bool)  # the cascade flew drone i's trajectory setpoint last tick
        self.skip_idle_cascade = True  # False: run the position cascade even when no drone flies it (tests)
        # outputs of the cascade
        self.q_sp = physics.quat_wxyz.copy()
        self.rate_sp = np.zeros((n, 3))
        self.rate_only = np.zeros((n, 3), dtype=bool)
        self.thrust_sp_N = np.zeros(n)
        self.rotor_cmd = np.zeros((n, 4))

    # ---- parameters ------------------------------------------------------------------------
    def set_param(self, i: int, name: str, value: float) -> float:
        """Validated set with side effects (ATT_CTRL must name a registered controller)."""
        if name == "ATT_CTRL" and int(round(value)) not in ATT_REGISTRY:
            self.params[i].rejected_sets += 1
            known = ", ".join(f"{k}={c.name}" for k, c in sorted(ATT_REGISTRY.items()))
            raise ParamError(f"ATT_CTRL {value}: unknown controller (known: {known})")
        v = self.params[i].set(name, value)
        self.p.invalidate(name)
        if name == "ATT_CTRL":  # switching in flight is allowed (air starts need it); the new loop starts clean
            for c in self.att_ctrls.values():
                c.reset(np.arange(self.n) == i)
        return v

    def _event(self, i: int, sev: int, text: str) -> None:
        self.events.append((i, sev, text[:50]))

    def crash_event(self, i: int, text: str) -> None:
        """Announce drone i's crash once (CRITICAL), with what it hit and how fast (the simulation
        knows; e.g. "CRASH: collision with drone 4 at 3.1 m/s"). A crash nobody announced gets the
        generic "CRASH: vehicle stopped" when the autopilot notices it."""
        if not self.crash_announced[i]:
            self.crash_announced[i] = True
            self._event(i, SEV_CRITICAL, text)

    # ---- commands --------------------------------------------------------------------------
    def _prearm_failures(self, i: int) -> list[str]:
        reasons = []
        if self.physics.crashed[i]:
            reasons.append("vehicle crashed")
        if self.battery.remaining()[i] <= self.params[i]["BAT_CRIT_THR"]:
            reasons.append("battery critical")
        if float(quat.tilt_rad(self.physics.quat_wxyz[i])) > np.radians(30):
            reasons.append("attitude not level")
        if not self.physics.landed[i]:
            reasons.append("not on ground")
        return reasons

    def prearm_ok(self, i: int) -> bool:
        return not self._prearm_failures(i)

    def arm(self, i: int, force: bool = False) -> CommandResult:
        if self.armed[i]:
            return ACCEPTED
        if self.physics.crashed[i]:
            return denied("vehicle crashed")
        fails = self._prearm_failures(i)
        if fails and not force:
            return denied("pre-arm: " + ", ".join(fails))
        if self.mode[i] == FlightMode.OFFBOARD and not self._stream_ok(i):
            return denied("offboard setpoints not streaming")
        self.armed[i] = True
        self.has_flown[i] = False
        self.landed_time_s[i] = 0.0
        self.pos_sp[i] = self.physics.pos_ned_m[i]
        self.yaw_sp[i] = float(quat.yaw(self.physics.quat_wxyz[i]))
        self._reset_controllers(i)
        self._event(i, SEV_INFO, "Armed")
        if self.mode[i] == FlightMode.MISSION:
            self.mission.activate(i, bool(self.physics.landed[i]))
        return ACCEPTED

    def disarm(self, i: int, force: bool = False) -> CommandResult:
        if not self.armed[i]:
            return ACCEPTED
        if not self.physics.landed[i] and not force:
            return denied("in air: land first or force-disarm")
        self._disarm(i, "Disarmed")
        return ACCEPTED

    def _disarm(self, i: int, text: str) -> None:
        self.armed[i] = False
        self._event(i, SEV_INFO, text)

    def set_mode(self, i: int, main: int, sub: int) -> CommandResult:
        mode = modes.decode(main, sub)
        if mode is None:
            return CommandResult(MavResult.UNSUPPORTED, f"mode main={main} sub={sub} not supported")
        if self.physics.crashed[i]:
            return denied("vehicle crashed")
        return self._enter(i, mode)

    def _enter(self, i: int, mode: FlightMode) -> CommandResult:
        if mode == FlightMode.TAKEOFF:
            return self.takeoff(i)
        if mode == FlightMode.OFFBOARD and not self._stream_ok(i):
            return temporarily_rejected("offboard setpoints not streaming")
        if mode == FlightMode.MISSION and not self.mission.count(i):
            return denied("no valid mission")
        self._set_mode(i, mode)
        return ACCEPTED

    def _set_mode(self, i: int, mode: FlightMode) -> None:
        if self.mode[i] == mode:
            return
        self.mode[i] = int(mode)
        self.in_air_hold_failsafe[i] = False
        if mode in (FlightMode.HOLD, FlightMode.POSCTL, FlightMode.MISSION):
            self.pos_sp[i] = self.physics.pos_ned_m[i] + 0.3 * self.physics.vel_ned_mps[i]
            self.yaw_sp[i] = float(quat.yaw(self.physics.quat_wxyz[i]))
        if mode == FlightMode.RTL:
            self.rtl_phase[i] = 0
            self.pos_sp[i] = self.physics.pos_ned_m[i]
        if mode == FlightMode.MISSION:  # (re)enter: resume the current item (PX4 resume after HOLD)
            self.mission.yaw_sp[i] = self.yaw_sp[i]
            self.mission.activate(i, bool(self.physics.landed[i]))
        self._event(i, SEV_INFO, f"Mode {mode.name}")

    def takeoff(self, i: int, alt_m: float | None = None) -> CommandResult:
        if alt_m is None or not np.isfinite(alt_m):
            alt_m = self.params[i]["MIS_TAKEOFF_ALT"]
        if not 0.5 <= alt_m <= 500.0:
            return denied(f"takeoff altitude {alt_m:g} m outside 0.5..500")
        if not self.armed[i]:
            return denied("not armed")
        if self.physics.crashed[i]:
            return denied("vehicle crashed")
        self.pos_sp[i] = self.physics.pos_ned_m[i].copy()
        # in the air already (e.g. an air start): climb to alt_m if lower, never descend
        self.pos_sp[i, 2] = min(self.home_ned_m[i, 2] - alt_m, self.physics.pos_ned_m[i, 2])
        self.yaw_sp[i] = float(quat.yaw(self.physics.quat_wxyz[i]))
        self.mode[i] = int(FlightMode.TAKEOFF)
        self._event(i, SEV_INFO, f"Takeoff to {alt_m:.1f} m")
        return ACCEPTED

    def land(self, i: int) -> CommandResult:
        if not self.armed[i]:
            return denied("not armed")
        self._set_mode(i, FlightMode.LAND)
        self.pos_sp[i, :2] = self.physics.pos_ned_m[i, :2]
        return ACCEPTED

    def rtl(self, i: int) -> CommandResult:
        if not self.armed[i]:
            return denied("not armed")
        self._set_mode(i, FlightMode.RTL)
        return ACCEPTED

    def set_cruise_speed(self, i: int, speed_mps: float) -> CommandResult:
        """Horizontal speed limit of the position modes (DO_CHANGE_SPEED, mission speed items);
        -1 or NaN restores MPC_XY_VEL_MAX (as PX4's -1 = default)."""
        if speed_mps is None or not math.isfinite(speed_mps) or speed_mps == -1:
            self.cruise_speed_mps[i] = np.nan
            return ACCEPTED
        if not 0.0 < speed_mps <= 30.0:
            return denied(f"speed {speed_mps:g} m/s outside 0..30")
        self.cruise_speed_mps[i] = float(speed_mps)
        return ACCEPTED

    def reposition(self, i: int, pos_ned_m: Sequence[float], yaw_rad: float = math.nan) -> CommandResult:
        """DO_REPOSITION: hold (AUTO.LOITER) at a new world-NED position, as PX4's navigator does;
        a NaN component keeps the current one, a NaN yaw the current heading. In the air only."""
        if not self.armed[i]:
            return denied("not armed")
        if self.physics.crashed[i]:
            return denied("vehicle crashed")
        if self.physics.landed[i] or self.mode[i] in (FlightMode.TAKEOFF, FlightMode.LAND):
            return temporarily_rejected("reposition needs a flying vehicle (not taking off or landing)")
        try:
            target = [float(v) for v in pos_ned_m]
            yaw = float(yaw_rad)
        except (TypeError, ValueError):
            return denied("reposition target is not numbers")
        if len(target) != 3 or any(math.isinf(v) or abs(v) > _MAX_TRAJ_POS_M for v in target) or math.isinf(yaw):
            return denied("reposition target out of range")
        if target[2] == target[2] and target[2] > self.home_ned_m[i, 2] - 0.5:
            return denied("reposition altitude below 0.5 m above home")
        self._set_mode(i, FlightMode.HOLD)
        now = self.physics.pos_ned_m[i]
        self.pos_sp[i] = [v if v == v else float(c) for v, c in zip(target, now, strict=True)]
        if yaw == yaw:
            self.yaw_sp[i] = (yaw + math.pi) % (2.0 * math.pi) - math.pi
        self._event(i, SEV_INFO, "Reposition")
        return ACCEPTED

    def set_attitude_target(self, i: int, t_s: float, type_mask: int, q_wxyz: Sequence[float],
                            body_rates_radps: Sequence[float], thrust_01: float) -> CommandResult:
        """Validate and store an offboard setpoint; rejected ones are counted, never applied.

        Plain float math: this runs for every setpoint of every drone (50 x 50 Hz).
        """
        reason = ""
        q = None
        try:
            if type(body_rates_radps) is np.ndarray and body_rates_radps.dtype == np.float64 \
                    and body_rates_radps.ndim == 1:
                rates = body_rates_radps.tolist()  # the same Python floats as float(r), faster
            else:
                rates = [float(r) for r in body_rates_radps]
            if not type_mask & IGNORE_ATTITUDE:
                if type(q_wxyz) is np.ndarray and q_wxyz.dtype == np.float64 and q_wxyz.ndim == 1:
                    q = q_wxyz.tolist()
                else:
                    q = [float(x) for x in q_wxyz]
        except (TypeError, ValueError):
            rates, reason = [], "setpoint fields are not numbers"
        if not reason and q is not None:
            if len(q) == 4:
                q0, q1, q2, q3 = q
                norm = math.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)  # = sum(x * x for x in q)
            else:
                norm = math.nan
            if not math.isfinite(norm):
                reason = "attitude quaternion not finite"
            elif abs(norm - 1.0) > 0.05:
                reason = f"quaternion norm {norm:.3f} is not 1"
            else:
                q = [q0 / norm, q1 / norm, q2 / norm, q3 / norm]
        if not reason and not type_mask & IGNORE_THRUST:
            if not math.isfinite(thrust_01) or not 0.0 <= thrust_01 <= 1.0:
                reason = f"thrust {thrust_01} outside 0..1"
        if not reason:
            if len(rates) != 3:
                reason = "body rates not finite"
            else:
                for bit, r in zip((IGNORE_ROLL_RATE, IGNORE_PITCH_RATE, IGNORE_YAW_RATE), rates, strict=True):
                    if type_mask & bit:
                        continue
                    if not math.isfinite(r):
                        reason = "body rates not finite"
                    elif abs(r) > _MAX_RATE_SP_RADPS:
                        reason = f"body rate above {_MAX_RATE_SP_RADPS} rad/s"
        if reason:
            self.rejected_setpoints[i] += 1
            return denied(reason)
        self._note_setpoint(i, SP_KIND_ATTITUDE)
        self.sp_mask[i] = type_mask
        if q is not None:
            row = self.sp_q[i]
            row[0], row[1], row[2], row[3] = q
        r0, r1, r2 = rates
        row = self.sp_rates[i]
        row[0] = r0 if math.isfinite(r0) else 0.0
        row[1] = r1 if math.isfinite(r1) else 0.0
        row[2] = r2 if math.isfinite(r2) else 0.0
        if not type_mask & IGNORE_THRUST:
            self.sp_thrust_01[i] = thrust_01
        return ACCEPTED

    def set_attitude_targets(self, idx: Sequence[int] | np.ndarray, t_s: float, type_mask: int | np.ndarray,
                             q_wxyz: np.ndarray, body_rates_radps: np.ndarray,
                             thrust_01: float | np.ndarray) -> np.ndarray:
        """`set_attitude_target` for several distinct drones at once (the batch runner's path).

        idx (k,) distinct drone indices; type_mask scalar or (k,); q_wxyz (k, 4); body_rates (k, 3);
        thrust_01 scalar or (k,). Same validation, same stored state and counters as k scalar calls
        (tests/unit/test_autopilot.py keeps them equal). Returns (k,) MAV_RESULT values.
        """
        idx = np.asarray(idx, dtype=np.intp).reshape(-1)
        k = idx.size
        if k == 0:
            return np.zeros(0, dtype=np.int64)
        if k > 1 and not (idx[1:] > idx[:-1]).all() and np.unique(idx).size != k:  # ascending: distinct
            raise ValueError("set_attitude_targets: drone indices must be distinct")
        mask = np.broadcast_to(np.asarray(type_mask, dtype=np.int64), (k,))
        q = np.asarray(q_wxyz, dtype=float).reshape(k, 4)
        rates = np.asarray(body_rates_radps, dtype=float).reshape(k, 3)
        thr = np.broadcast_to(np.asarray(thrust_01, dtype=float), (k,))
        use_att = (mask & IGNORE_ATTITUDE) == 0
        use_thr = (mask & IGNORE_THRUST) == 0
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            norm = np.sqrt(((q[:, 0] * q[:, 0] + q[:, 1] * q[:, 1]) + q[:, 2] * q[:, 2]) + q[:, 3] * q[:, 3])
            bad = use_att & ~(np.isfinite(norm) & ~(np.abs(norm - 1.0) > 0.05))
            bad |= use_thr & ~(np.isfinite(thr) & (thr >= 0.0) & (thr <= 1.0))
            for col, bit in enumerate((IGNORE_ROLL_RATE, IGNORE_PITCH_RATE, IGNORE_YAW_RATE)):
                r = rates[:, col]
                bad |= ((mask & bit) == 0) & ~(np.isfinite(r) & ~(np.abs(r) > _MAX_RATE_SP_RADPS))
            qn = q / norm[:, None]
        ok = ~bad
        if bad.any():
            np.add.at(self.rejected_setpoints, idx[bad], 1)
        i_ok = idx[ok]
        self._note_setpoints(i_ok, SP_KIND_ATTITUDE)
        self.sp_mask[i_ok] = mask[ok]
        sel = ok & use_att
        self.sp_q[idx[sel]] = qn[sel]
        self.sp_rates[i_ok] = np.where(np.isfinite(rates[ok]), rates[ok], 0.0)
        sel = ok & use_thr
        self.sp_thrust_01[idx[sel]] = thr[sel]
        return np.where(ok, int(MavResult.ACCEPTED), int(MavResult.DENIED)).astype(np.int64)

    def set_position_target(self, i: int, t_s: float, pos_ned_m: Sequence[float], vel_ned_mps: Sequence[float],
                            acc_ned_mps2: Sequence[float], yaw_rad: float, yaw_rate_radps: float) -> CommandResult:
        """Validate and store an offboard trajectory setpoint (PX4 trajectory_setpoint semantics).

        World NED. NaN in a component = not controlled: position (+ velocity feed-forward),
        velocity only, acceleration alone or as feed-forward; yaw, else yaw rate, else the heading
        is kept. As PX4's PositionControl requires, every axis needs a position, velocity or
        acceleration and x, y come in pairs. Infinities, all-NaN setpoints and values out of range
        are rejected and counted, never applied. Streaming bookkeeping as set_attitude_target
        (both kinds feed the same OFFBOARD entry and loss rules); the accepted setpoint's kind
        becomes drone i's `sp_kind`.
        """
        try:
            vals = [float(x) for x in pos_ned_m] + [float(x) for x in vel_ned_mps] + \
                [float(x) for x in acc_ned_mps2] + [float(yaw_rad), float(yaw_rate_radps)]
            reason = "" if len(vals) == 11 else "position, velocity and acceleration need 3 components"
        except (TypeError, ValueError):
            vals, reason = [], "setpoint fields are not numbers"
        if not reason:
            reason = _trajectory_reason(vals)
        if reason:
            self.rejected_setpoints[i] += 1
            return denied(reason)
        self._note_setpoint(i, SP_KIND_TRAJECTORY)
        self.sp_pos[i] = vals[0:3]
        self.sp_vel[i] = vals[3:6]
        self.sp_acc[i] = vals[6:9]
        self.sp_yaw[i] = vals[9]
        self.sp_yaw_rate[i] = vals[10]
        return ACCEPTED

    def set_position_targets(self, idx: Sequence[int] | np.ndarray, t_s: float, pos_ned_m: np.ndarray,
                             vel_ned_mps: np.ndarray, acc_ned_mps2: np.ndarray, yaw_rad: float | np.ndarray,
                             yaw_rate_radps: float | np.ndarray) -> np.ndarray:
        """`set_position_target` for several distinct drones at once (the batch runner's path).

        idx (k,) distinct drone indices; pos/vel/acc (k, 3); yaw and yaw rate scalar or (k,).
        Same validation, stored state and counters as k scalar calls (tested equal). Returns (k,)
        MAV_RESULT values.
        """
        idx = np.asarray(idx, dtype=np.intp).reshape(-1)
        k = idx.size
        if k == 0:
            return np.zeros(0, dtype=np.int64)
        if np.unique(idx).size != k:
            raise ValueError("set_position_targets: drone indices must be distinct")
        vals = np.concatenate([np.asarray(pos_ned_m, dtype=float).reshape(k, 3),
                               np.asarray(vel_ned_mps, dtype=float).reshape(k, 3),
                               np.asarray(acc_ned_mps2, dtype=float).reshape(k, 3),
                               np.broadcast_to(np.asarray(yaw_rad, dtype=float), (k,))[:, None],
                               np.broadcast_to(np.asarray(yaw_rate_radps, dtype=float), (k,))[:, None]], axis=1)
        ok = _trajectory_ok_rows(vals)
        np.add.at(self.rejected_setpoints, idx[~ok], 1)
        i_ok = idx[ok]
        self._note_setpoints(i_ok, SP_KIND_TRAJECTORY)
        v = vals[ok]
        self.sp_pos[i_ok] = v[:, 0:3]
        self.sp_vel[i_ok] = v[:, 3:6]
        self.sp_acc[i_ok] = v[:, 6:9]
        self.sp_yaw[i_ok] = v[:, 9]
        self.sp_yaw_rate[i_ok] = v[:, 10]
        return np.where(ok, int(MavResult.ACCEPTED), int(MavResult.DENIED)).astype(np.int64)

    def _note_setpoint(self, i: int, kind: int) -> None:
        """Streaming bookkeeping of an accepted setpoint of either kind (one OFFBOARD entry and loss
        rule for both): a stream (re)starts after a gap > COM_OF_LOSS_T; the kind becomes sp_kind[i]."""
        t = self.t_s
        if t - self.sp_rx_t_s[i] > self.params[i]["COM_OF_LOSS_T"]:
            self.sp_stream_start_t_s[i] = t
        self.sp_rx_t_s[i] = t
        self.sp_kind[i] = kind

    def _note_setpoints(self, idx: np.ndarray, kind: int) -> None:
        """`_note_setpoint` for distinct drones idx at once (the batch runner's paths)."""
        restart = self.t_s - self.sp_rx_t_s[idx] > self.p.per_drone("COM_OF_LOSS_T")[idx]
        self.sp_stream_start_t_s[idx[restart]] = self.t_s
        self.sp_rx_t_s[idx] = self.t_s
        self.sp_kind[idx] = kind

    def _stream_ok(self, i: int) -> bool:
        p = self.params[i]
        age = self.t_s - self.sp_rx_t_s[i]
        return age <= p["COM_OF_LOSS_T"] and self.t_s - self.sp_stream_start_t_s[i] >= p["COM_OF_STRM_T"]

    # ---- control cascade -------------------------------------------------------------------
    def _reset_controllers(self, i: int) -> None:
        mask = np.arange(self.n) == i
        self.pos_ctrl.reset(mask)
        for c in self.att_ctrls.values():
            c.reset(mask)

    def _attitude_controller(self, pid: int) -> AttitudeController:
        c = self.att_ctrls.get(pid)
        if c is None:
            c = self.att_ctrls[pid] = make(pid, self.n, self.airframe, self.p)
        return c

    def control(self, dt_s: float) -> np.ndarray:
        """One physics step of firmware: returns rotor commands (n, 4) in rad/s."""
        self.t_s = self.physics.t_s
        if self._step_count % self.pos_rate_div == 0:
            self._mode_logic(dt_s * self.pos_rate_div)
        self._step_count += 1
        ph = self.physics
        att = self.p["ATT_CTRL"]
        if isinstance(att, float):  # every drone runs the same controller (the usual case)
            torque = self._attitude_controller(int(att)).update(
                dt_s, self.q_sp, self.rate_sp, self.rate_only, ph.quat_wxyz, ph.omega_body_radps)
        else:
            att_ids = att.astype(int)
            torque = np.zeros((self.n, 3))
            for pid in np.unique(att_ids):
                ctrl = self._attitude_controller(int(pid))
                tq = ctrl.update(dt_s, self.q_sp, self.rate_sp, self.rate_only, ph.quat_wxyz, ph.omega_body_radps)
                sel = att_ids == pid
                torque[sel] = tq[sel]
        cmd = self.mixer.wrench_to_rotor_cmd_fast(self.thrust_sp_N, torque)
        # idle on the ground, off when disarmed or crashed (one compiled pass, as the masks did)
        _gate_kernel(cmd, self.armed, ph.landed, ph.crashed, self.thrust_sp_N, 0.5 * self.airframe.weight_N,
                     float(self.airframe.omega_min_radps))
        self.rotor_cmd = cmd
        return cmd

    def _mode_logic(self, dt_s: float) -> None:
        ph = self.physics
        n = self.n
        t = self.t_s
        p = self.p
        self.battery.update(dt_s, self.thrust_sp_N, self.armed)
        self._failsafes(t)
        self._auto_disarm(dt_s)

        mode = self.mode
        pos = ph.pos_ned_m
        vz_override = np.full(n, np.nan)
        climb_limit = np.full(n, np.inf)

        to = mode == _MODE_TAKEOFF
        climb_limit[to] = p.per_drone("MPC_TKO_SPEED")[to]
        for i in (to & self.armed & (np.abs(pos[:, 2] - self.pos_sp[:, 2]) < 0.3)).nonzero()[0]:
            target_z = self.pos_sp[i, 2]
            self._set_mode(int(i), FlightMode.HOLD)
            self.pos_sp[i, 2] = target_z

        rtl = mode == _MODE_RTL
        for i in (rtl & self.armed).nonzero()[0]:
            self._rtl_step(int(i))
        mission_fly = self._mission_step(t, climb_limit)
        landing = (mode == _MODE_LAND) | (rtl & (self.rtl_phase == 2)) | self._mission_landing
        vz_override[landing] = p.per_drone("MPC_LAND_SPEED")[landing]
        self._geofence_step()

        off = (mode == _MODE_OFFBOARD) & self.armed
        traj = off & (self.sp_kind == SP_KIND_TRAJECTORY)
        q_sp: np.ndarray | None
        thrust: np.ndarray | None
        if traj.any() or self.traj_active.any():
            q_sp, thrust = self._trajectory_cascade(dt_s, traj, vz_override, climb_limit)
        elif self.skip_idle_cascade and off.all():
            # every drone flies OFFBOARD attitude setpoints (a swarm mission): none flies the
            # cascade's output and its only state, the velocity integrators, is reset below, so
            # it is not run (the same setpoints and state as running it)
            q_sp = thrust = None
        else:  # no trajectory setpoints flown: the cascade exactly as before they existed
            q_sp, thrust = self.pos_ctrl.update(dt_s, pos, ph.vel_ned_mps, self.pos_sp, vz_override,
                                                climb_limit, self.yaw_sp, self.cruise_speed_mps)
        off_att = off & ~traj  # attitude setpoints bypass the position cascade
        if q_sp is None:
            self.q_sp = self._offboard_q()
            self.thrust_sp_N = self.sp_thrust_01 * self.airframe.max_thrust_N
        else:
            assert thrust is not None  # the cascades return both or neither
            self.q_sp = np.where(off_att[:, None], self._offboard_q(), q_sp)
            self.thrust_sp_N = np.where(off_att, self.sp_thrust_01 * self.airframe.max_thrust_N, thrust)
        rates_used = (self.sp_mask[:, None] & _RATE_BITS) == 0  # (n, 3): roll, pitch, yaw rate used
        att_ignored = (self.sp_mask & IGNORE_ATTITUDE) != 0
        self.rate_sp = np.where(off_att[:, None] & rates_used, self.sp_rates, 0.0)
        self.rate_only = off_att[:, None] & rates_used & att_ignored[:, None]
        # on the ground in a position mode: stay down at idle until a takeoff is commanded
        grounded = ph.landed & ~off & (mode != _MODE_TAKEOFF) & ~mission_fly
        self.thrust_sp_N[grounded | ~self.armed] = 0.0
        # the cascade's output is not flown on the ground, disarmed or under OFFBOARD attitude
        # setpoints: its velocity integrator must not wind up against a stale pos_sp meanwhile (a
        # HOLD after a long OFFBOARD flight would start with that stored push)
        self.pos_ctrl.reset(grounded | ~self.armed | off_att)
        self.has_flown |= self.armed & ~ph.landed

    # ---- missions and geofence (mission.py, geofence.py; the MAVLink side: mission_protocol.py) ----
    def set_mission(self, i: int, items: Sequence[mission_mod.MissionItem]) -> CommandResult:
        """Replace drone i's mission (a new upload; starts at item 0). An empty list clears it."""
        reason = self.mission.load(i, items)
        if reason:
            return denied(reason)
        if self.mode[i] == FlightMode.MISSION:  # a new mission while flying one: fly it from item 0
            self.mission.activate(i, bool(self.physics.landed[i]))
        return ACCEPTED

    def set_geofence(self, i: int, fence: geofence_mod.Fence) -> CommandResult:
        self.geofence.set_fence(i, fence)
        return ACCEPTED

    def mission_start(self, i: int, first: int = -1, last: int = -1) -> CommandResult:
        """MAV_CMD_MISSION_START: switch to MISSION and arm, as PX4 (arming runs the pre-arm checks)."""
        if self.physics.crashed[i]:
            return denied("vehicle crashed")
        reason = self.mission.start(i, first, last)
        if reason:
            return denied(reason)
        if not self.armed[i]:
            r = self.arm(i)
            if not r.ok:
                return temporarily_rejected(f"mission start: {r.reason}")
        if self.mode[i] == FlightMode.MISSION:
            self.mission.activate(i, bool(self.physics.landed[i]))
        else:
            self._set_mode(i, FlightMode.MISSION)
        return ACCEPTED

    def set_mission_current(self, i: int, seq: int) -> CommandResult:
        """MISSION_SET_CURRENT / DO_SET_MISSION_CURRENT: item seq is next (flown at once in MISSION)."""
        reason = self.mission.set_current(i, seq)
        return denied(reason) if reason else ACCEPTED

    def mission_status_rows(self) -> np.ndarray:
        """`mission_status` of every drone: (n, 3) int64 [current seq, total, MISSION_STATE]."""
        return self.mission.status_rows((self.mode == _MODE_MISSION) & self.armed)

    def mission_status(self, i: int) -> tuple[int, int, int]:
        """(current seq, total items, MAV MISSION_STATE) of drone i (MISSION_CURRENT)."""
        seq, total, state = self.mission.status(i, bool(self.mode[i] == FlightMode.MISSION and self.armed[i]))
        return seq, total, int(state)

    def _mission_step(self, t: float, climb_limit: np.ndarray) -> np.ndarray:
        """Step the MISSION drones; writes pos_sp/yaw_sp/climb_limit, applies the executor's
        actions. Returns the drones that fly even from the ground (their mission climbs)."""
        n = self.n
        active = (self.mode == _MODE_MISSION) & self.armed & ~self.physics.crashed
        self._mission_landing = np.zeros(n, dtype=bool)
        if not active.any():
            return self._mission_landing
        p = self.p
        params = {k: p.per_drone(k) for k in ("NAV_ACC_RAD", "NAV_MC_ALT_RAD", "MIS_END_ACT", "MIS_TAKEOFF_ALT")}
        out = self.mission.step(t, active, self.physics.pos_ned_m, self.physics.landed, self.home_ned_m, params)
        sel = active & np.all(np.isfinite(out.pos_sp_ned_m), axis=1)
        self.pos_sp[sel] = out.pos_sp_ned_m[sel]
        ysel = active & np.isfinite(out.yaw_sp_rad)
        self.yaw_sp[ysel] = out.yaw_sp_rad[ysel]
        climb_limit[out.climbing] = p.per_drone("MPC_TKO_SPEED")[out.climbing]
        self._mission_landing = out.landing
        for i, kind, value in out.actions:
            if kind == "speed":
                self.set_cruise_speed(i, float(cast(float, value)))
            elif kind == "rtl":
                self.rtl(i)
            elif kind == "land":
                self.land(i)
            elif kind == "text":
                sev, text = cast("tuple[int, str]", value)
                self._event(i, int(sev), str(text))
        return out.fly & (self.mode == _MODE_MISSION)

    def _geofence_step(self) -> None:
        """Check the geofence of the armed drones in the air; GF_ACTION on each new breach, once."""
        ph = self.physics
        p = self.p
        max_hor, max_ver = p.per_drone("GF_MAX_HOR_DIST"), p.per_drone("GF_MAX_VER_DIST")
        if self.geofence.idle(max_hor, max_ver):
            return
        active = self.armed & ~ph.landed & ~ph.crashed
        if not active.any() and not self.geofence.breached.any():
            return
        new = self.geofence.check(ph.pos_ned_m, self.home_ned_m, active, max_hor, max_ver)
        for i, why in new:
            action = int(self.params[i]["GF_ACTION"])
            if action == geofence_mod.GF_NONE:
                continue
            text = f"Geofence breach {int(self.geofence.breaches[i])}: {why}, {geofence_mod.ACTION_NAMES[action]}"
            self._event(i, SEV_CRITICAL if action == geofence_mod.GF_TERMINATE else SEV_WARNING, text)
            if action == geofence_mod.GF_HOLD:
                self._set_mode(i, FlightMode.HOLD)
            elif action == geofence_mod.GF_RTL:
                self.rtl(i)
            elif action == geofence_mod.GF_LAND:
                self.land(i)
            elif action == geofence_mod.GF_TERMINATE:  # flight termination: motors off, the drone falls
                self._disarm(i, "Flight termination (geofence)")

    def _trajectory_cascade(self, dt_s: float, traj: np.ndarray, vz_override: np.ndarray,
                            climb_limit: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The position cascade with drones in `traj` flying their offboard trajectory setpoint.

        A drone that starts flying one (OFFBOARD entry, or a switch from attitude setpoints)
        starts with clean velocity integrators and its current heading, as PX4 resets the
        position controller when it is enabled. Yaw: the setpoint's yaw, else its yaw rate
        integrated, else the heading held. The cruise speed (DO_CHANGE_SPEED) does not limit
        offboard setpoints (PX4 limits them by MPC_XY_VEL_MAX only).
        """
        ph = self.physics
        started = traj & ~self.traj_active
        if started.any():
            self.pos_ctrl.reset(started)
            self.yaw_sp[started] = quat.yaw(ph.quat_wxyz[started])
        self.traj_active = traj
        has_yaw = traj & np.isfinite(self.sp_yaw)
        self.yaw_sp[has_yaw] = self.sp_yaw[has_yaw]
        has_rate = traj & ~has_yaw & np.isfinite(self.sp_yaw_rate)
        if has_rate.any():
            y = self.yaw_sp[has_rate] + self.sp_yaw_rate[has_rate] * dt_s
            self.yaw_sp[has_rate] = (y + math.pi) % (2.0 * math.pi) - math.pi
        t2 = traj[:, None]
        pos_sp = np.where(t2, self.sp_pos, self.pos_sp)
        cruise = np.where(traj, np.nan, self.cruise_speed_mps)
        return self.pos_ctrl.update(dt_s, ph.pos_ned_m, ph.vel_ned_mps, pos_sp, vz_override, climb_limit,
                                    self.yaw_sp, cruise, traj, np.where(t2, self.sp_vel, np.nan),
                                    np.where(t2, self.sp_acc, np.nan))

    def _offboard_q(self) -> np.ndarray:
        """Offboard attitude setpoints, tilt-clamped (OFFB_TILT_MAX); ignored attitude -> hold current."""
        q = np.where(((self.sp_mask & IGNORE_ATTITUDE) != 0)[:, None], self.physics.quat_wxyz, self.sp_q)
        tilt = quat.tilt_rad(q)
        tmax = np.radians(self.p.per_drone("OFFB_TILT_MAX"))
        over = tilt > tmax
        if over.any():  # keep yaw, scale roll and pitch down to the tilt limit
            eul = quat.to_euler(q[over])
            s = tmax[over] / tilt[over]
            q[over] = quat.from_euler(eul[:, 0] * s, eul[:, 1] * s, eul[:, 2])
        return q

    def _rtl_step(self, i: int) -> None:
        ph = self.physics
        home = self.home_ned_m[i]
        rtl_z = home[2] - self.params[i]["RTL_RETURN_ALT"]
        pos = ph.pos_ned_m[i]
        if self.rtl_phase[i] == 0:
            self.pos_sp[i] = [pos[0], pos[1], min(rtl_z, self.pos_sp[i, 2], pos[2])]
            if pos[2] <= self.pos_sp[i, 2] + 0.5:
                self.rtl_phase[i] = 1
                self.pos_sp[i] = [home[0], home[1], self.pos_sp[i, 2]]
        elif self.rtl_phase[i] == 1:
            if np.linalg.norm(pos[:2] - home[:2]) < 1.0 and np.linalg.norm(ph.vel_ned_mps[i]) < 1.0:
                self.rtl_phase[i] = 2
                self.pos_sp[i, :2] = home[:2]
                self._event(i, SEV_INFO, "RTL: landing at home")

    def _failsafes(self, t: float) -> None:
        i: int | np.integer  # a drone: numpy from nonzero, int where it is passed on
        ph = self.physics
        for i in (ph.crashed & ~self.crash_reported).nonzero()[0]:
            self.crash_reported[i] = True
            self.armed[i] = False
            self.crash_event(int(i), "CRASH: vehicle stopped")
        p = self.p
        loss_t = p.per_drone("COM_OF_LOSS_T")
        off = (self.mode == _MODE_OFFBOARD) & self.armed
        lost = off & (t - self.sp_rx_t_s > loss_t)
        for i in lost.nonzero()[0]:
            i = int(i)
            self._set_mode(i, FlightMode.HOLD)
            self.in_air_hold_failsafe[i] = True
            self.failsafe_t_s[i] = t
            self._event(i, SEV_WARNING, "Failsafe: offboard lost, holding")
        hold_t = p.per_drone("COM_OBL_HOLD_T")
        expire = self.in_air_hold_failsafe & (self.mode == _MODE_HOLD) & (t - self.failsafe_t_s > hold_t)
        for i in (expire & self.armed).nonzero()[0]:
            i = int(i)
            self._set_mode(i, FlightMode.LAND)
            self.pos_sp[i, :2] = ph.pos_ned_m[i, :2]
            self._event(i, SEV_WARNING, "Failsafe: landing")
        soc = self.battery.remaining()
        flying = self.armed & ~ph.landed
        low = flying & (soc < p.per_drone("BAT_LOW_THR")) & (self.low_batt_stage < 1)
        for i in low.nonzero()[0]:
            self.low_batt_stage[i] = 1
            self._set_mode(int(i), FlightMode.RTL)
            self._event(int(i), SEV_WARNING, "Low battery: returning")
        crit = flying & (soc < p.per_drone("BAT_CRIT_THR")) & (self.low_batt_stage < 2)
        for i in crit.nonzero()[0]:
            self.low_batt_stage[i] = 2
            self._set_mode(int(i), FlightMode.LAND)
            self.pos_sp[i, :2] = ph.pos_ned_m[i, :2]
            self._event(int(i), SEV_CRITICAL, "Battery critical: landing")

    def _auto_disarm(self, dt_s: float) -> None:
        ph = self.physics
        on_ground = self.armed & ph.landed & (self.thrust_sp_N < self.airframe.weight_N)
        self.landed_time_s = np.where(on_ground, self.landed_time_s + dt_s, 0.0)
        limit = np.where(self.has_flown, self.p.per_drone("COM_DISARM_LAND"), self.p.per_drone("COM_DISARM_PRFLT"))
        for i in (on_ground & (self.landed_time_s > limit) & (limit > 0)).nonzero()[0]:
            self._disarm(int(i), "Landed: auto-disarmed" if self.has_flown[i] else "Auto-disarmed (no takeoff)")

    # ---- telemetry ---------------------------------------------------------------------------
    def landed_state(self, i: int) -> LandedState:
        ph = self.physics
        if ph.landed[i] or not self.armed[i]:
            return LandedState.ON_GROUND
        if self.mode[i] == FlightMode.TAKEOFF:
            return LandedState.TAKEOFF
        if self.mode[i] == FlightMode.LAND or (self.mode[i] == FlightMode.RTL and self.rtl_phase[i] == 2):
            return LandedState.LANDING
        return LandedState.IN_AIR

    def landed_states(self, rows: np.ndarray) -> np.ndarray:
        """`landed_state(i)` for each drone in rows, vectorised (int MAV_LANDED_STATE values)."""
        mode = self.mode[rows]
        out = np.full(len(rows), int(LandedState.IN_AIR), dtype=np.int64)
        landing = (mode == _MODE_LAND) | ((mode == _MODE_RTL) & (self.rtl_phase[rows] == 2))
        out[landing] = int(LandedState.LANDING)
        out[mode == _MODE_TAKEOFF] = int(LandedState.TAKEOFF)
        out[self.physics.landed[rows] | ~self.armed[rows]] = int(LandedState.ON_GROUND)
        return out

    def prearm_ok_rows(self, rows: np.ndarray, soc: np.ndarray | None = None) -> np.ndarray:
        """`prearm_ok(i)` for each drone in rows, vectorised (bool)."""
        ph = self.physics
        soc = self.battery.remaining()[rows] if soc is None else soc
        crit = self.p.per_drone("BAT_CRIT_THR")[rows]
        tilt = quat.tilt_rad(ph.quat_wxyz[rows])
        return ~ph.crashed[rows] & ~(soc <= crit) & ~(tilt > _TILT_PREARM_RAD) & ph.landed[rows]

    def snapshot_rows(self, rows: np.ndarray) -> SnapshotRows:
        """The telemetry fields of `snapshot(i)` for all drones in rows at once (no `extra`)."""
        ph = self.physics
        rows = np.asarray(rows, dtype=np.intp)
        soc = self.battery.remaining()[rows]
        mode = self.mode[rows]
        return SnapshotRows(
            rows=rows.tolist(),
            armed=self.armed[rows].tolist(),
            mode=mode.tolist(),
            custom_mode=_CUSTOM_MODE[mode].tolist(),
            landed_state=self.landed_states(rows).tolist(),
            crashed=ph.crashed[rows].tolist(),
            pos_ned_m=ph.pos_ned_m[rows],
            vel_ned_mps=ph.vel_ned_mps[rows],
            quat_wxyz=ph.quat_wxyz[rows],
            omega_body_radps=ph.omega_body_radps[rows],
            specific_force_body_mps2=ph.specific_force_body_mps2[rows],
            home_ned_m=self.home_ned_m[rows],
            thrust_01=(self.thrust_sp_N[rows] / self.airframe.max_thrust_N).tolist(),
            battery_voltage_v=self.battery.voltage_v[rows].tolist(),
            battery_current_a=self.battery.current_a[rows].tolist(),
            battery_remaining_pct=(100.0 * soc).tolist(),
            battery_consumed_mah=self.battery.consumed_mah[rows].tolist(),
            prearm_ok=self.prearm_ok_rows(rows, soc).tolist(),
            targets=lambda: self.target_rows(rows),
            fence=lambda: self.fence_status_rows(rows),
        )

    def fence_status_rows(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(present, enabled, healthy) geofence of drones `rows` for SYS_STATUS (geofence.py's rule)."""
        rows = np.asarray(rows, dtype=np.intp)
        p = self.p
        return self.geofence.sensor_status(rows, p.per_drone("GF_MAX_HOR_DIST")[rows],
                                           p.per_drone("GF_MAX_VER_DIST")[rows], p.per_drone("GF_ACTION")[rows])

    def target_rows(self, rows: np.ndarray) -> dict[str, np.ndarray]:
        """What drones `rows` are commanded, for the setpoint echoes (POSITION_TARGET_*, ATTITUDE_TARGET).

        pos_ctl (k,) bool: the position cascade flies the drone (armed, not on attitude setpoints);
        pos/vel/acc (k,3) world NED and yaw/yaw_rate (k,): its trajectory setpoint, or the position
        mode's position and yaw setpoint; NaN = not controlled. q_wxyz (k,4), rates_radps (k,3),
        thrust_01 (k,), att_type_mask (k,): the attitude setpoint the attitude loop tracks.
        """
        rows = np.asarray(rows, dtype=np.intp)
        armed = self.armed[rows]
        traj = self.traj_active[rows] & armed
        att = (self.mode[rows] == _MODE_OFFBOARD) & armed & ~traj & (self.sp_kind[rows] == SP_KIND_ATTITUDE)
        t2 = traj[:, None]
        mask = self.sp_mask[rows]
        rate_cmd = att[:, None] & np.stack([(mask & b) == 0 for b in
                                            (IGNORE_ROLL_RATE, IGNORE_PITCH_RATE, IGNORE_YAW_RATE)], axis=1)
        att_mask = (~rate_cmd * np.array([IGNORE_ROLL_RATE, IGNORE_PITCH_RATE, IGNORE_YAW_RATE])).sum(axis=1)
        att_mask += np.where(att & ((mask & IGNORE_ATTITUDE) != 0), IGNORE_ATTITUDE, 0)
        return {
            "pos_ctl": armed & ~att,
            "pos": np.where(t2, self.sp_pos[rows], self.pos_sp[rows]),
            "vel": np.where(t2, self.sp_vel[rows], np.nan),
            "acc": np.where(t2, self.sp_acc[rows], np.nan),
            "yaw": np.where(traj, self.sp_yaw[rows], self.yaw_sp[rows]),
            "yaw_rate": np.where(traj, self.sp_yaw_rate[rows], np.nan),
            "q_wxyz": self.q_sp[rows], "rates_radps": self.rate_sp[rows],
            "thrust_01": self.thrust_sp_N[rows] / self.airframe.max_thrust_N, "att_type_mask": att_mask,
        }

    def heartbeat_fields(self, i: int) -> tuple[int, bool, bool]:
        """(custom_mode, armed, crashed) of drone i: all a HEARTBEAT needs."""
        return int(_CUSTOM_MODE[self.mode[i]]), bool(self.armed[i]), bool(self.physics.crashed[i])

    def snapshot(self, i: int) -> VehicleSnapshot:
        ph = self.physics
        extra: dict[str, tuple[float, ...]] = {}
        pid = int(self.params[i]["ATT_CTRL"])
        ctrl = self.att_ctrls.get(pid)
        if ctrl is not None:
            for k, arr in ctrl.telemetry().items():
                extra[k] = tuple(float(x) for x in np.atleast_1d(arr[i]))
        return VehicleSnapshot(
            index=i,
            t_s=self.t_s,
            armed=bool(self.armed[i]),
            mode=int(self.mode[i]),
            custom_mode=modes.encode(FlightMode(int(self.mode[i]))),
            landed_state=self.landed_state(i),
            crashed=bool(ph.crashed[i]),
            pos_ned_m=tuple(ph.pos_ned_m[i].tolist()),
            vel_ned_mps=tuple(ph.vel_ned_mps[i].tolist()),
            quat_wxyz=tuple(ph.quat_wxyz[i].tolist()),
            omega_body_radps=tuple(ph.omega_body_radps[i].tolist()),
            specific_force_body_mps2=tuple(ph.specific_force_body_mps2[i].tolist()),
            home_ned_m=tuple(self.home_ned_m[i].tolist()),
            thrust_01=float(self.thrust_sp_N[i] / self.airframe.max_thrust_N),
            battery_voltage_v=float(self.battery.voltage_v[i]),
            battery_current_a=float(self.battery.current_a[i]),
            battery_remaining_pct=float(100.0 * self.battery.remaining()[i]),
            battery_consumed_mah=float(self.battery.consumed_mah[i]),
            setpoint_age_s=float(self.t_s - self.sp_rx_t_s[i]),
            prearm_ok=self.prearm_ok(i),
            extra=extra,
        )


def _trajectory_reason(vals: list[float]) -> str:
    """Why a trajectory setpoint [x, y, z, vx, vy, vz, ax, ay, az, yaw, yaw_rate] (NaN = not
    controlled) is refused, or "" (plain floats: this runs for every streamed setpoint)."""
    for v in vals:
        if math.isinf(v):
            return "setpoint not finite"
    has = [[v == v for v in vals[0:3]], [v == v for v in vals[3:6]], [v == v for v in vals[6:9]]]
    if not (any(has[0]) or any(has[1]) or any(has[2])):
        return "no position, velocity or acceleration"
    for name, h in zip(("position", "velocity", "acceleration"), has, strict=True):
        if h[0] != h[1]:
            return f"{name} x and y must come together"
    for axis in range(3):
        if not (has[0][axis] or has[1][axis] or has[2][axis]):
            return "every axis needs a position, velocity or acceleration"
    for v, limit, what in zip(vals, _TRAJ_LIMITS, _TRAJ_FIELDS, strict=True):
        if abs(v) > limit:  # False for NaN
            return f"{what} {v:g} beyond {limit:g}"
    return ""


def _trajectory_ok_rows(vals: np.ndarray) -> np.ndarray:
    """`_trajectory_reason(row) == ""` for each row of a (k, 11) array, vectorised."""
    fin = ~np.isnan(vals)
    ok = ~np.isinf(vals).any(axis=1)
    pos, vel, acc = fin[:, 0:3], fin[:, 3:6], fin[:, 6:9]
    ok &= pos.any(axis=1) | vel.any(axis=1) | acc.any(axis=1)
    for h in (pos, vel, acc):
        ok &= h[:, 0] == h[:, 1]
    ok &= (pos | vel | acc).all(axis=1)
    with np.errstate(invalid="ignore"):
        ok &= ~(np.abs(vals) > np.array(_TRAJ_LIMITS)).any(axis=1)
    return ok


@jit
def _gate_kernel(cmd, armed, landed, crashed, thrust_N, idle_below_N, omega_min):
    """In place: rotors at omega_min where armed, landed and thrust < idle_below_N; 0 where
    disarmed or crashed (the second rule wins), as the two numpy mask assignments did."""
    for i in range(cmd.shape[0]):
        if not armed[i] or crashed[i]:
            for k in range(4):
                cmd[i, k] = 0.0
        elif landed[i] and thrust_N[i] < idle_below_N:
            for k in range(4):
                cmd[i, k] = omega_min
