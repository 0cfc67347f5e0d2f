"""Mission items and the AUTO.MISSION executor, vectorised over N drones (pure: no MAVLink).

World NED (x north, y east, z down, metres, origin = the world origin), simulation seconds, yaw in
rad. The MAVLink side (simulator/mavlink/mission_protocol.py) converts uploaded items to
`MissionItem`s; the autopilot calls `MissionExecutor.step` at the position-loop rate for the drones
flying FlightMode.MISSION and applies what it returns (setpoints, actions). The per-tick checks
(distance to the target, hold timers, landing) are numpy over all drones; Python runs per drone only
when an item changes.

Behaviour follows PX4's navigator (MissionBase / MissionBlock), see docs/mavlink.md "Missions":
- NAV_WAYPOINT: reached inside the acceptance radius (param2; 0 -> NAV_ACC_RAD) horizontally and
  NAV_MC_ALT_RAD vertically, then held param1 s; MISSION_ITEM_REACHED after the hold. Yaw param4
  (NaN: face the direction of travel, PX4's MPC_YAW_MODE 0).
- On activation the vehicle first climbs vertically at its position to the next position item's
  altitude when it is more than NAV_MC_ALT_RAD below it (PX4 MissionBase::checkClimbRequired, a
  CLIMB work item: no MISSION_ITEM_REACHED for it); from the ground at least to MIS_TAKEOFF_ALT.
  So a mission without NAV_TAKEOFF takes off like PX4's.
- NAV_TAKEOFF climbs vertically at the current position (MC; the item's lat/lon is ignored).
- NAV_LAND flies to the item's position at the current altitude, then descends at MPC_LAND_SPEED.
- NAV_LOITER_TIME: like a waypoint held param1 s; NAV_LOITER_UNLIM: hold there until told
  otherwise (never reached, as PX4).
- DO_CHANGE_SPEED: param2 m/s horizontal (-1: default); DO_JUMP: jump to param1 param2 times
  (PX4: repeat count = number of jumps; counters reset when the mission completes).
- NAV_RETURN_TO_LAUNCH: reached at once, the mission continues after it on resume; the vehicle
  switches to RTL.
- End of mission: MIS_END_ACT 0 hold in MISSION (PX4 "Mission finished, loitering"), 1 RTL, 2 land.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from simulator.autopilot.params import ParamDef

NAV_WAYPOINT = 16
NAV_LOITER_UNLIM = 17
NAV_LOITER_TIME = 19
NAV_RETURN_TO_LAUNCH = 20
NAV_LAND = 21
NAV_TAKEOFF = 22
DO_JUMP = 177
DO_CHANGE_SPEED = 178
SUPPORTED_COMMANDS: frozenset[int] = frozenset({
    NAV_WAYPOINT, NAV_LOITER_UNLIM, NAV_LOITER_TIME, NAV_RETURN_TO_LAUNCH, NAV_LAND, NAV_TAKEOFF, DO_JUMP,
    DO_CHANGE_SPEED,
})
POSITION_COMMANDS: frozenset[int] = frozenset({NAV_WAYPOINT, NAV_LOITER_UNLIM, NAV_LOITER_TIME, NAV_LAND, NAV_TAKEOFF})
MAX_JUMP_CHAIN = 100  # DO_JUMP resolution gives up after this many jumps in a row (a jump loop)

PARAM_DEFS = [
    ParamDef("NAV_ACC_RAD", 10.0, 0.05, 200.0, doc="mission waypoint acceptance radius when the item says 0 (m)"),
    ParamDef("NAV_MC_ALT_RAD", 0.8, 0.05, 200.0, doc="mission altitude acceptance radius, multicopter (m)"),
    ParamDef("MIS_END_ACT", 0, 0, 2, is_int=True,
             doc="after the last mission item: 0 hold (in MISSION), 1 RTL, 2 land (not a PX4 parameter)"),
]


class MissionState(IntEnum):
    """MAVLink MISSION_STATE (MISSION_CURRENT.mission_state)."""

    UNKNOWN = 0
    NO_MISSION = 1
    NOT_STARTED = 2
    ACTIVE = 3
    PAUSED = 4
    COMPLETE = 5


class Phase(IntEnum):
    IDLE = 0  # no target of its own (not begun, or finished on the ground): the autopilot holds pos_sp
    CLIMB = 1  # the inserted vertical climb before the first position item
    GOTO = 2  # flying to the item's position
    HOLD = 3  # at the item, waiting hold_s (NAV_WAYPOINT param1, NAV_LOITER_TIME param1)
    LAND = 4  # NAV_LAND: descending
    LOITER = 5  # NAV_LOITER_UNLIM: at the item, forever
    TAKEOFF = 6  # NAV_TAKEOFF: vertical climb, reached on altitude only
    DONE = 7  # finished in the air: hover at the last target (MIS_END_ACT 0)


_FLYING_PHASES = np.array([p in (Phase.CLIMB, Phase.GOTO, Phase.HOLD, Phase.LOITER, Phase.TAKEOFF, Phase.DONE)
                           for p in Phase])


@dataclass(frozen=True)
class MissionItem:
    """One mission item in world NED. NaN position components mean "current" (x/y: the current
    horizontal position, z: the current altitude)."""

    command: int
    pos_ned_m: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    hold_s: float = 0.0  # NAV_WAYPOINT / NAV_LOITER_TIME param1
    acceptance_m: float = 0.0  # NAV_WAYPOINT param2; 0 -> NAV_ACC_RAD
    yaw_rad: float = math.nan  # param4; NaN: face the direction of travel
    speed_mps: float = math.nan  # DO_CHANGE_SPEED param2 (-1 or NaN: default)
    jump_to: int = -1  # DO_JUMP param1 (item index)
    jump_repeat: int = 0  # DO_JUMP param2 (number of jumps)
    autocontinue: bool = True


@dataclass
class StepOutput:
    """What `MissionExecutor.step` asks of the autopilot. Rows of drones not stepped are NaN/False.

    pos_sp_ned_m: NaN rows = keep the autopilot's own pos_sp (hold where it is).
    actions: (drone, kind, value) with kind "speed" (m/s, NaN = default), "rtl", "land", "text"
    (value = (severity, text)).
    """

    pos_sp_ned_m: np.ndarray
    yaw_sp_rad: np.ndarray
    landing: np.ndarray  # descend at MPC_LAND_SPEED
    climbing: np.ndarray  # climb at MPC_TKO_SPEED
    fly: np.ndarray  # wants thrust even on the ground (takeoff from the ground)
    actions: list[tuple[int, str, object]]


def validate_items(items: Sequence[MissionItem]) -> str | None:
    """None if the list can be flown, else the reason (DO_JUMP targets, finite numbers)."""
    n = len(items)
    for k, it in enumerate(items):
        if it.command not in SUPPORTED_COMMANDS:
            return f"item {k}: command {it.command} not supported"
        if it.command == DO_JUMP:
            if not 0 <= it.jump_to < n:
                return f"item {k}: DO_JUMP target {it.jump_to} outside 0..{n - 1}"
            if it.jump_to == k:
                return f"item {k}: DO_JUMP to itself"
            if it.jump_repeat < 0:
                return f"item {k}: DO_JUMP repeat {it.jump_repeat} < 0"
        if not (math.isfinite(it.hold_s) and it.hold_s >= 0 and math.isfinite(it.acceptance_m)
                and it.acceptance_m >= 0):
            return f"item {k}: hold time and acceptance radius must be finite and >= 0"
        if any(math.isinf(v) for v in it.pos_ned_m):
            return f"item {k}: position not finite"
    return None


class MissionExecutor:
    """Per-drone mission lists and the executor state, vectorised over n drones."""

    def __init__(self, n: int) -> None:
        self.n = n
        self.items: list[list[MissionItem]] = [[] for _ in range(n)]
        self.n_items = np.zeros(n, dtype=np.int64)  # len(items[i])
        self.jump_count: list[list[int]] = [[] for _ in range(n)]
        self.current = np.zeros(n, dtype=np.int64)  # seq of the current item (MISSION_CURRENT.seq)
        self.last_seq = np.full(n, -1, dtype=np.int64)  # MISSION_START param2 (-1: to the end)
        self.phase = np.zeros(n, dtype=np.int64)
        self.target = np.full((n, 3), np.nan)  # setpoint of the current phase
        self.item_target = np.full((n, 3), np.nan)  # the current item's position (after a climb)
        self.item_yaw = np.full(n, np.nan)
        self.yaw_sp = np.zeros(n)
        self.acc_m = np.full(n, np.inf)
        self.hold_s = np.zeros(n)
        self.hold_until_s = np.full(n, np.inf)
        self.need_begin = np.zeros(n, dtype=bool)
        self.started = np.zeros(n, dtype=bool)
        self.finished = np.zeros(n, dtype=bool)
        self.version = np.zeros(n, dtype=np.int64)  # bumped on every change of the list
        self.reached: deque[tuple[int, int]] = deque(maxlen=1000)  # (drone, seq): MISSION_ITEM_REACHED

    # ---- list management (per drone, rare) ------------------------------------------------
    def load(self, i: int, items: Sequence[MissionItem]) -> str | None:
        """Replace drone i's mission (starts at item 0); None, or the reason it was refused."""
        reason = validate_items(items)
        if reason:
            return reason
        self.items[i] = list(items)
        self.n_items[i] = len(items)
        self.jump_count[i] = [0] * len(items)
        self.current[i] = 0
        self.last_seq[i] = -1
        self._reset(i)
        self.version[i] += 1
        return None

    def clear(self, i: int) -> None:
        self.load(i, [])

    def count(self, i: int) -> int:
        return len(self.items[i])

    def _reset(self, i: int) -> None:
        self.phase[i] = Phase.IDLE
        self.target[i] = np.nan
        self.started[i] = False
        self.finished[i] = False
        self.need_begin[i] = bool(self.items[i])

    def set_current(self, i: int, seq: int) -> str | None:
        """MISSION_SET_CURRENT / DO_SET_MISSION_CURRENT: fly to item seq next (jump counters kept, as PX4)."""
        if not 0 <= seq < len(self.items[i]):
            return f"mission item {seq} not in list (0..{len(self.items[i]) - 1})"
        self.current[i] = seq
        self.finished[i] = False
        self.phase[i] = Phase.IDLE
        self.need_begin[i] = True
        return None

    def start(self, i: int, first: int, last: int) -> str | None:
        """MISSION_START: first item (-1: the current one), last item (-1: to the end)."""
        cnt = len(self.items[i])
        if cnt == 0:
            return "no valid mission"
        if first >= cnt or first < -1 or last >= cnt or last < -1 or (0 <= last < first):
            return f"mission start items {first}..{last} outside 0..{cnt - 1}"
        if first >= 0:
            self.current[i] = first
        elif self.finished[i]:
            self.current[i] = 0
        if self.finished[i] or first >= 0:
            self.jump_count[i] = [0] * cnt
        self.last_seq[i] = last
        self.finished[i] = False
        self.phase[i] = Phase.IDLE
        self.need_begin[i] = True
        return None

    def activate(self, i: int, landed: bool) -> None:
        """The drone entered MISSION (or was armed in it): (re)begin the current item. A finished
        mission restarts from item 0 when the drone is on the ground (PX4 checkMissionRestart)."""
        if not self.items[i]:
            return
        if self.finished[i]:
            if not landed:
                return  # finished in the air: keep hovering
            self.current[i] = 0
            self.jump_count[i] = [0] * len(self.items[i])
            self.finished[i] = False
        self.phase[i] = Phase.IDLE
        self.need_begin[i] = True

    def status_rows(self, in_mission: np.ndarray) -> np.ndarray:
        """`status` of every drone at once: (n, 3) int64 [current seq, total, MISSION_STATE]
        (MISSION_CURRENT is checked for changes every tick; this keeps that O(1) Python calls)."""
        total = self.n_items
        state = np.where(self.finished, int(MissionState.COMPLETE),
                         np.where(~self.started, int(MissionState.NOT_STARTED),
                                  np.where(in_mission, int(MissionState.ACTIVE), int(MissionState.PAUSED))))
        state = np.where(total == 0, int(MissionState.NO_MISSION), state)
        return np.stack([np.where(total == 0, 0, self.current), total, state], axis=1)

    def status_key(self) -> bytes:
        """The arrays status_rows reads besides in_mission, as bytes: equal keys, equal rows."""
        return self.n_items.tobytes() + self.current.tobytes() + self.started.tobytes() + self.finished.tobytes()

    def status(self, i: int, in_mission: bool) -> tuple[int, int, MissionState]:
        """(current seq, total, MISSION_STATE) for MISSION_CURRENT."""
        total = len(self.items[i])
        if total == 0:
            return 0, 0, MissionState.NO_MISSION
        if self.finished[i]:
            return int(self.current[i]), total, MissionState.COMPLETE
        if not self.started[i]:
            return int(self.current[i]), total, MissionState.NOT_STARTED
        return int(self.current[i]), total, MissionState.ACTIVE if in_mission else MissionState.PAUSED

    # ---- stepping ---------------------------------------------------------------------------
    def step(self, t_s: float, active: np.ndarray, pos_ned_m: np.ndarray, landed: np.ndarray,
             home_ned_m: np.ndarray, params: dict[str, np.ndarray]) -> StepOutput:
        """Advance the drones in `active` (flying MISSION, armed) at sim time t_s.

        params: per-drone (n,) arrays of NAV_ACC_RAD, NAV_MC_ALT_RAD, MIS_END_ACT, MIS_TAKEOFF_ALT.
        """
        actions: list[tuple[int, str, object]] = []
        for i in np.flatnonzero(active & self.need_begin).tolist():
            self.need_begin[i] = False
            self._begin(i, int(self.current[i]), True, t_s, pos_ned_m[i], bool(landed[i]), home_ned_m[i], params,
                        actions)
        alt_rad = params["NAV_MC_ALT_RAD"]
        phase = self.phase
        d = self.target - pos_ned_m
        dxy = np.hypot(d[:, 0], d[:, 1])
        dz = np.abs(d[:, 2])
        with np.errstate(invalid="ignore"):
            rising = (phase == Phase.CLIMB) | (phase == Phase.TAKEOFF)
            climb_done = active & rising & (pos_ned_m[:, 2] <= self.target[:, 2] + alt_rad)
            arrived = active & (phase == Phase.GOTO) & (dxy <= self.acc_m) & (dz <= alt_rad)
        hold_done = active & (phase == Phase.HOLD) & (t_s >= self.hold_until_s)
        land_done = active & (phase == Phase.LAND) & landed
        for i in np.flatnonzero(climb_done | arrived | hold_done | land_done).tolist():
            self._transition(i, t_s, pos_ned_m[i], bool(landed[i]), home_ned_m[i], params, actions)
        # yaw: the item's, else towards the target while far from it (PX4 MPC_YAW_MODE 0)
        d = self.target - pos_ned_m
        dxy = np.hypot(d[:, 0], d[:, 1])
        with np.errstate(invalid="ignore"):
            face = active & (self.phase == Phase.GOTO) & (dxy > np.maximum(1.0, 0.5 * np.minimum(self.acc_m, 1e9)))
        self.yaw_sp = np.where(face, np.arctan2(d[:, 1], d[:, 0]), self.yaw_sp)
        fixed = active & np.isfinite(self.item_yaw) & (self.phase != Phase.IDLE)
        self.yaw_sp = np.where(fixed, self.item_yaw, self.yaw_sp)
        ph = self.phase
        on = active[:, None] & (ph != Phase.IDLE)[:, None]
        pos_sp = np.where(on, self.target, np.nan)
        yaw = np.where(active & (ph != Phase.IDLE), self.yaw_sp, np.nan)
        landing = active & (ph == Phase.LAND)
        climbing = active & ((ph == Phase.CLIMB) | (ph == Phase.TAKEOFF))
        fly = active & _FLYING_PHASES[ph]
        return StepOutput(pos_sp, yaw, landing, climbing, fly, actions)

    def _transition(self, i: int, t_s: float, pos: np.ndarray, landed: bool, home: np.ndarray,
                    params: dict[str, np.ndarray], actions: list) -> None:
        """The current phase of drone i is done: next phase, or item reached and the next item."""
        ph = self.phase[i]
        seq = int(self.current[i])
        it = self.items[i][seq]
        if ph == Phase.CLIMB:  # inserted climb done: now the item itself
            self._goto_item(i, it, pos, params)
            return
        if ph == Phase.GOTO:
            if it.command == NAV_LAND:
                self.phase[i] = Phase.LAND
                self.target[i, 2] = pos[2]  # the vertical speed comes from MPC_LAND_SPEED
                return
            if it.command == NAV_LOITER_UNLIM:
                self.phase[i] = Phase.LOITER
                return
            if it.hold_s > 0:
                self.phase[i] = Phase.HOLD
                self.hold_until_s[i] = t_s + it.hold_s
                return
        if not it.autocontinue:
            self.phase[i] = Phase.LOITER  # reached: wait here for MISSION_SET_CURRENT
            self.reached.append((i, seq))
            return
        self.reached.append((i, seq))
        self._begin(i, seq + 1, False, t_s, pos, landed, home, params, actions)

    def _begin(self, i: int, seq: int, activation: bool, t_s: float, pos: np.ndarray, landed: bool,
               home: np.ndarray, params: dict[str, np.ndarray], actions: list) -> None:
        """Make item seq of drone i current: run DO_ items, resolve jumps, set the next target."""
        items = self.items[i]
        jumps = 0
        while True:
            last = int(self.last_seq[i])
            if seq >= len(items) or (last >= 0 and seq > last):
                self._finish(i, pos, landed, params, actions)
                return
            it = items[seq]
            self.current[i] = seq
            self.started[i] = True
            if it.command == DO_JUMP:
                if self.jump_count[i][seq] < it.jump_repeat:
                    self.jump_count[i][seq] += 1
                    seq = it.jump_to
                    jumps += 1
                    if jumps > MAX_JUMP_CHAIN:
                        actions.append((i, "text", (4, "Mission: DO_JUMP loop, mission stopped")))
                        self._finish(i, pos, landed, params, actions)
                        return
                else:
                    seq += 1
                continue
            if it.command == DO_CHANGE_SPEED:
                actions.append((i, "speed", it.speed_mps))
                self.reached.append((i, seq))
                seq += 1
                continue
            if it.command == NAV_RETURN_TO_LAUNCH:
                self.reached.append((i, seq))
                self.phase[i] = Phase.IDLE
                self.target[i] = np.nan
                if seq + 1 >= len(items):
                    self.finished[i] = True
                    self._reset_jumps(i)
                else:
                    self.current[i] = seq + 1
                    self.need_begin[i] = True
                actions.append((i, "rtl", None))
                return
            break
        self.item_yaw[i] = it.yaw_rad
        if activation or landed:
            climb_z = self._climb_z(i, seq, pos, landed, home, params)
            if climb_z is not None:
                self.phase[i] = Phase.CLIMB
                self.target[i] = [pos[0], pos[1], climb_z]
                self.item_target[i] = self._item_pos(it, pos, params, home, i)
                return
        self._goto_item(i, it, pos, params, home)

    def _climb_z(self, i: int, seq: int, pos: np.ndarray, landed: bool, home: np.ndarray,
                 params: dict[str, np.ndarray]) -> float | None:
        """Altitude (NED z) of the inserted climb before item seq, or None when none is needed."""
        it = self.items[i][seq]
        if it.command in (NAV_TAKEOFF, NAV_LAND):
            return None
        z = it.pos_ned_m[2]
        z = pos[2] if math.isnan(z) else z
        if landed:
            z = min(z, home[2] - float(params["MIS_TAKEOFF_ALT"][i]))
        if pos[2] - z > float(params["NAV_MC_ALT_RAD"][i]):
            return float(z)
        return None

    @staticmethod
    def _item_pos(it: MissionItem, pos: np.ndarray, params: dict[str, np.ndarray], home: np.ndarray | None,
                  i: int) -> np.ndarray:
        x, y, z = it.pos_ned_m
        tgt = np.array([pos[0] if math.isnan(x) else x, pos[1] if math.isnan(y) else y, pos[2] if math.isnan(z) else z])
        if it.command == NAV_TAKEOFF:
            tgt[:2] = pos[:2]  # multicopter takeoff: vertical at the current position
            if math.isnan(z) and home is not None:
                tgt[2] = home[2] - float(params["MIS_TAKEOFF_ALT"][i])
        if it.command == NAV_LAND:
            tgt[2] = pos[2]  # fly there at the current altitude, then descend
        return tgt

    def _goto_item(self, i: int, it: MissionItem, pos: np.ndarray, params: dict[str, np.ndarray],
                   home: np.ndarray | None = None) -> None:
        tgt = self.item_target[i] if self.phase[i] == Phase.CLIMB else self._item_pos(it, pos, params, home, i)
        if it.command == NAV_LAND and self.phase[i] == Phase.CLIMB:
            tgt = tgt.copy()
            tgt[2] = pos[2]
        self.target[i] = tgt
        self.hold_s[i] = it.hold_s
        self.hold_until_s[i] = np.inf
        if it.command == NAV_TAKEOFF:
            self.phase[i] = Phase.TAKEOFF
            self.acc_m[i] = np.inf
            if pos[2] <= tgt[2] + float(params["NAV_MC_ALT_RAD"][i]):  # already above: climb nothing
                self.target[i, 2] = min(tgt[2], pos[2])
            return
        self.phase[i] = Phase.GOTO
        self.acc_m[i] = it.acceptance_m if it.acceptance_m > 0 else float(params["NAV_ACC_RAD"][i])

    def _finish(self, i: int, pos: np.ndarray, landed: bool, params: dict[str, np.ndarray], actions: list) -> None:
        self.finished[i] = True
        self._reset_jumps(i)
        if landed:
            self.phase[i] = Phase.IDLE
            self.target[i] = np.nan
            actions.append((i, "text", (6, "Mission finished, landed")))
            return
        act = int(params["MIS_END_ACT"][i])
        hold_at = self.target[i] if np.all(np.isfinite(self.target[i])) else pos
        self.phase[i] = Phase.DONE
        self.target[i] = hold_at
        self.acc_m[i] = np.inf
        if act == 1:
            actions.append((i, "text", (6, "Mission finished, returning")))
            actions.append((i, "rtl", None))
        elif act == 2:
            actions.append((i, "text", (6, "Mission finished, landing")))
            actions.append((i, "land", None))
        else:
            actions.append((i, "text", (6, "Mission finished, loitering")))

    def _reset_jumps(self, i: int) -> None:
        self.jump_count[i] = [0] * len(self.items[i])
