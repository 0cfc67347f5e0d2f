"""The MAVLink mission microservice per drone: upload, download, clear, current item (docs/mavlink.md).

Mission types MISSION (flown by simulator/autopilot/mission.py), FENCE (simulator/autopilot/
geofence.py) and RALLY (stored and returned, not used). State machine after PX4's
mavlink_mission.cpp and https://mavlink.io/en/services/mission.html:
- upload: MISSION_COUNT -> MISSION_REQUEST_INT(seq) ... <- MISSION_ITEM_INT -> MISSION_ACK. A bad
  item ends the transfer with MISSION_ACK(error) and the old list kept. An item with another seq
  than the one requested is ignored (the retry asks again). A missing item is asked again every
  RETRY_S; the transfer is given up (MISSION_ACK OPERATION_CANCELLED) PROTOCOL_TIMEOUT_S after the
  partner's last message. The legacy MISSION_ITEM / MISSION_REQUEST work the same (a partner that
  answers a MISSION_REQUEST_INT with MISSION_ITEM is asked with MISSION_REQUEST from then on).
- download: MISSION_REQUEST_LIST -> MISSION_COUNT <- MISSION_REQUEST_INT(seq) -> MISSION_ITEM_INT
  ... <- MISSION_ACK. Items are returned as uploaded (frame, command, params; x/y as integers).
- Timeouts are wall time (time.monotonic, injectable): a slow lockstep run does not time out a GCS.
All coordinates go to world NED through the endpoint's `Origin`; relative altitudes are above the
drone's home (`home_amsl_m(i)`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from simulator.autopilot import geofence as gf
from simulator.autopilot import mission as ms
from simulator.autopilot.modes import FlightMode
from simulator.autopilot.params import ParamDef

M = mavlink2
RETRY_S = 0.5  # wall: re-request a missing upload item (PX4 MAVLINK_MISSION_RETRY_TIMEOUT_DEFAULT)
PROTOCOL_TIMEOUT_S = 5.0  # wall: give up a transfer this long after the partner's last message (PX4)
MAX_ITEMS = {M.MAV_MISSION_TYPE_MISSION: 2000, M.MAV_MISSION_TYPE_FENCE: 256, M.MAV_MISSION_TYPE_RALLY: 64}
TYPES = (M.MAV_MISSION_TYPE_MISSION, M.MAV_MISSION_TYPE_FENCE, M.MAV_MISSION_TYPE_RALLY)

PARAM_DEFS = [ParamDef("SR_MIS_CURRENT", 1.0, 0.0, 100.0,
                       doc="rate of MISSION_CURRENT, Hz (0 off; also sent on change)")]

HANDLED: tuple[int, ...] = (
    M.MAVLINK_MSG_ID_MISSION_COUNT, M.MAVLINK_MSG_ID_MISSION_ITEM_INT, M.MAVLINK_MSG_ID_MISSION_ITEM,
    M.MAVLINK_MSG_ID_MISSION_REQUEST_LIST, M.MAVLINK_MSG_ID_MISSION_REQUEST_INT, M.MAVLINK_MSG_ID_MISSION_REQUEST,
    M.MAVLINK_MSG_ID_MISSION_ACK, M.MAVLINK_MSG_ID_MISSION_CLEAR_ALL, M.MAVLINK_MSG_ID_MISSION_SET_CURRENT,
)

GLOBAL_FRAMES = {M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_INT}  # altitude AMSL
RELATIVE_FRAMES = {M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT}  # above home
LOCAL_FRAMES = {M.MAV_FRAME_LOCAL_NED}  # world NED metres (MISSION_ITEM_INT: x, y in 1e-4 m)
POSITION_FRAMES = GLOBAL_FRAMES | RELATIVE_FRAMES | LOCAL_FRAMES
FRAMES = POSITION_FRAMES | {M.MAV_FRAME_MISSION}
FENCE_POLYGON = (M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION)
FENCE_CIRCLE = (M.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, M.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION)
FENCE_COMMANDS = frozenset({*FENCE_POLYGON, *FENCE_CIRCLE, M.MAV_CMD_NAV_FENCE_RETURN_POINT})
RALLY_COMMANDS = frozenset({M.MAV_CMD_NAV_RALLY_POINT})
# items whose (0, 0) integer position means "here" (an integer field cannot carry NaN)
_CURRENT_IF_ZERO = {ms.NAV_TAKEOFF, ms.NAV_LAND, ms.NAV_LOITER_UNLIM, ms.NAV_LOITER_TIME}


@dataclass(frozen=True)
class RawItem:
    """An item as uploaded (MISSION_ITEM_INT fields; x/y integers: degE7, or 1e-4 m in LOCAL_NED)."""

    frame: int
    command: int
    autocontinue: int
    params: tuple[float, float, float, float]
    x: int
    y: int
    z: float


@dataclass
class _Transfer:
    up: bool  # upload (GCS -> drone) or download
    mission_type: int
    partner: tuple[int, int]
    count: int
    seq: int = 0  # upload: next item expected; download: next request expected
    items: list[RawItem] = field(default_factory=list)
    int_mode: bool = True
    last_rx: float = 0.0
    last_tx: float = 0.0
    retries: int = 0


@dataclass
class _DroneState:
    lists: dict[int, list[RawItem]] = field(default_factory=lambda: {t: [] for t in TYPES})
    transfer: _Transfer | None = None
    done_upload: tuple[tuple[int, int], int, int] | None = None  # (partner, type, count): a repeated last item
    counters: dict[str, int] = field(default_factory=lambda: {"mission_rejected": 0, "mission_timeouts": 0,
                                                              "mission_retries": 0})


def _values(cls: Any, **kw: Any) -> tuple:
    """Payload tuple in wire order (cls.ordered_fieldnames), for Encoder.pack."""
    return tuple(kw[f] for f in cls.ordered_fieldnames)


class MissionService:
    """Mission microservice for all drones of one endpoint set.

    emit(i, cls, values) queues a frame from drone i; statustext(i, severity, text) a STATUSTEXT;
    home_amsl_m(i) is the AMSL altitude of drone i's home; wall() the wall clock (s).
    """

    def __init__(self, autopilot: Any, origin: Any, emit: Callable[[int, Any, tuple], Any],
                 statustext: Callable[[int, int, str], Any], home_amsl_m: Callable[[int], float],
                 wall: Callable[[], float] = time.monotonic) -> None:
        self.ap = autopilot
        self.origin = origin
        self.emit = emit
        self.statustext = statustext
        self.home_amsl_m = home_amsl_m
        self.wall = wall
        self.drones = [_DroneState() for _ in range(int(autopilot.n))]
        n = len(self.drones)
        self._sent_current = np.full((n, 4), -1, dtype=np.int64)  # the last MISSION_CURRENT fields sent
        self._next_current_t = np.zeros(n)  # sim time of each drone's next periodic MISSION_CURRENT
        # send_due's quiet check: the status inputs, rates and time of the last full pass, and the
        # earliest periodic send then scheduled
        self._told_key: bytes | None = None
        self._told_rate = np.zeros(0)
        self._last_due_t, self._due_floor_t = np.inf, -np.inf
        self._handlers = {
            M.MAVLINK_MSG_ID_MISSION_COUNT: self._on_count,
            M.MAVLINK_MSG_ID_MISSION_ITEM_INT: self._on_item,
            M.MAVLINK_MSG_ID_MISSION_ITEM: self._on_item,
            M.MAVLINK_MSG_ID_MISSION_REQUEST_LIST: self._on_request_list,
            M.MAVLINK_MSG_ID_MISSION_REQUEST_INT: self._on_request,
            M.MAVLINK_MSG_ID_MISSION_REQUEST: self._on_request,
            M.MAVLINK_MSG_ID_MISSION_ACK: self._on_ack,
            M.MAVLINK_MSG_ID_MISSION_CLEAR_ALL: self._on_clear_all,
            M.MAVLINK_MSG_ID_MISSION_SET_CURRENT: self._on_set_current,
        }

    # ------------------------------------------------------------------ entry points
    def handle(self, i: int, m: Any, t_s: float) -> None:
        """One received mission message for drone i (already checked to be addressed to it)."""
        self._handlers[m.get_msgId()](i, m, t_s)

    def poll(self) -> None:
        """Retries and timeouts (wall clock); call often (the endpoint's poll)."""
        now = self.wall()
        for i, s in enumerate(self.drones):
            tr = s.transfer
            if tr is None:
                continue
            if now - tr.last_rx > PROTOCOL_TIMEOUT_S:
                s.transfer = None
                s.counters["mission_timeouts"] += 1
                what = "upload" if tr.up else "download"
                self.statustext(i, M.MAV_SEVERITY_WARNING, f"Mission {what} timeout, aborted")
                if tr.up:
                    self._ack(i, tr.partner, M.MAV_MISSION_OPERATION_CANCELLED, tr.mission_type)
            elif tr.up and now - tr.last_tx > RETRY_S:
                tr.retries += 1
                s.counters["mission_retries"] += 1
                self._request(i, tr)

    def send_due(self, t_s: float) -> None:
        """MISSION_CURRENT at SR_MIS_CURRENT (sim time) and on change; MISSION_ITEM_REACHED per item.

        Runs at every telemetry chance (250 Hz) for every drone: the change check and the schedule
        are array operations, Python runs only for the drones that send, and a call that can send
        nothing (the status inputs as at the last call, every drone told, none due, the clock not
        gone back) returns after comparing one byte string (93 -> 7 us at 50 drones)."""
        ex = getattr(self.ap, "mission", None)
        if ex is not None:
            while ex.reached:
                i, seq = ex.reached.popleft()
                if 0 <= i < len(self.drones):
                    self.emit(i, M.MAVLink_mission_item_reached_message, (int(seq) & 0xFFFF,))
        rate = self._rates()
        key = self._status_key()
        if key is not None and key == self._told_key and self._last_due_t <= t_s < self._due_floor_t \
                and (rate is self._told_rate or np.array_equal(rate, self._told_rate)):  # (a cached parameter array)
            self._last_due_t = t_s
            return
        status = self._current_rows()
        due = (rate > 0) & (t_s >= self._next_current_t)
        send = due | np.any(status != self._sent_current, axis=1)
        for i in np.flatnonzero(send).tolist():
            self._send_current(i, tuple(status[i].tolist()))
        upd = send & (rate > 0)
        self._next_current_t[upd] = (np.floor(t_s * rate[upd] + 1e-6) + 1.0) / rate[upd]
        back = t_s < self._next_current_t - 2.0 / np.maximum(rate, 1e-3)  # the clock went back (a new run)
        self._next_current_t[back] = 0.0
        # every drone now holds the current status: until the inputs change or a periodic send is due
        self._told_key, self._told_rate, self._last_due_t = key, rate, t_s
        self._due_floor_t = float(np.min(self._next_current_t[rate > 0], initial=np.inf))

    def _status_key(self) -> bytes | None:
        """Everything MISSION_CURRENT's fields are computed from (None: no mission executor)."""
        ex = getattr(self.ap, "mission", None)
        if ex is None or not hasattr(ex, "status_key"):
            return None
        return np.asarray(self.ap.mode).tobytes() + np.asarray(self.ap.armed).tobytes() + ex.status_key()

    def _rates(self) -> np.ndarray:
        """SR_MIS_CURRENT per drone (Hz; 1 where the autopilot has no such parameter)."""
        try:
            return np.asarray(self.ap.p.per_drone("SR_MIS_CURRENT"), dtype=float)
        except (AttributeError, KeyError):
            return np.ones(len(self.drones))

    def command(self, i: int, command: int, params: tuple[float, ...]) -> tuple[int, str]:
        """MAV_CMD_MISSION_START (300) and MAV_CMD_DO_SET_MISSION_CURRENT (224): (MAV_RESULT, reason)."""
        if command == M.MAV_CMD_MISSION_START:
            first, last = params[0], params[1]
            first = -1.0 if math.isnan(first) else first
            last = -1.0 if math.isnan(last) else last
            if first != round(first) or last != round(last):
                return int(M.MAV_RESULT_DENIED), "mission start items must be integers"
            first_i, last_i = int(first), int(last)
            if last_i <= max(first_i, 0):
                last_i = -1  # 0 (QGC sends 0, 0) or not after first: to the end (PX4 ignores param2)
            r = self.ap.mission_start(i, first_i, last_i)
            return int(r.result), r.reason
        if command == M.MAV_CMD_DO_SET_MISSION_CURRENT:
            seq, reset = params[0], params[1]
            if math.isnan(seq) or seq == -1:
                r = None
            elif seq != round(seq) or seq < 0:
                return int(M.MAV_RESULT_DENIED), f"mission item {seq} is not an index"
            else:
                r = self.ap.set_mission_current(i, int(seq))
                if not r.ok:
                    return int(r.result), r.reason
            if reset == 1 and self.ap.mission.count(i):  # param2 1: reset the jump counters (restart)
                self.ap.mission.start(i, int(seq) if r is not None else int(self.ap.mission.current[i]), -1)
            self._send_current(i, self._current(i))
            return int(M.MAV_RESULT_ACCEPTED), ""
        return int(M.MAV_RESULT_UNSUPPORTED), f"command {command} not supported"

    def items(self, i: int, mission_type: int) -> list[RawItem]:
        """Drone i's stored list of that type (as uploaded)."""
        return list(self.drones[i].lists.get(mission_type, []))

    def counters(self, i: int) -> dict[str, int]:
        return dict(self.drones[i].counters)

    # ------------------------------------------------------------------ sending helpers
    def _ack(self, i: int, partner: tuple[int, int], result: int, mission_type: int) -> None:
        self.emit(i, M.MAVLink_mission_ack_message,
                  _values(M.MAVLink_mission_ack_message, target_system=partner[0], target_component=partner[1],
                          type=int(result), mission_type=int(mission_type)))

    def _reject(self, i: int, partner: tuple[int, int], result: int, mission_type: int, text: str) -> None:
        self.drones[i].counters["mission_rejected"] += 1
        self.statustext(i, M.MAV_SEVERITY_WARNING, text)
        self._ack(i, partner, result, mission_type)

    def _request(self, i: int, tr: _Transfer) -> None:
        cls = M.MAVLink_mission_request_int_message if tr.int_mode else M.MAVLink_mission_request_message
        self.emit(i, cls, _values(cls, target_system=tr.partner[0], target_component=tr.partner[1], seq=tr.seq,
                                  mission_type=tr.mission_type))
        tr.last_tx = self.wall()

    def _current_rows(self) -> np.ndarray:
        """(n, 4) int64 MISSION_CURRENT fields [seq, total, mission_state, mission_mode] of every drone."""
        n = len(self.drones)
        if not hasattr(self.ap, "mission_status_rows"):
            return np.tile(np.array([0, 0, 1, 0], dtype=np.int64), (n, 1))
        in_mission = np.asarray(self.ap.mode) == int(FlightMode.MISSION)
        return np.column_stack([self.ap.mission_status_rows(), np.where(in_mission, 1, 2)])

    def _current(self, i: int) -> tuple[int, int, int, int]:
        return tuple(self._current_rows()[i].tolist())

    def _send_current(self, i: int, status: tuple[int, int, int, int]) -> None:
        seq, total, state, mode = status
        self.emit(i, M.MAVLink_mission_current_message,
                  _values(M.MAVLink_mission_current_message, seq=seq & 0xFFFF,
                          total=total if total > 0 else 0xFFFF, mission_state=state, mission_mode=mode))
        self._sent_current[i] = status
        self._told_key = None  # a send outside send_due (a command's answer): the next call checks in full

    # ------------------------------------------------------------------ upload
    def _on_count(self, i: int, m: Any, t_s: float) -> None:
        s = self.drones[i]
        src = (m.get_srcSystem(), m.get_srcComponent())
        mt = int(getattr(m, "mission_type", 0))
        tr = s.transfer
        if tr is not None:
            if tr.up and tr.partner == src and tr.mission_type == mt and tr.seq == 0 and tr.count == m.count:
                tr.last_rx = self.wall()
                self._request(i, tr)  # our first request was lost: ask again
                return
            self._reject(i, src, M.MAV_MISSION_ERROR, mt, "Mission upload refused: transfer in progress")
            return
        if mt not in TYPES:
            self._reject(i, src, M.MAV_MISSION_UNSUPPORTED, mt, f"Mission type {mt} not supported")
            return
        if m.count > MAX_ITEMS[mt]:
            self._reject(i, src, M.MAV_MISSION_NO_SPACE, mt, f"Mission too long: {m.count} > {MAX_ITEMS[mt]} items")
            return
        if m.count == 0:
            err = self._commit(i, mt, [])
            self._ack(i, src, M.MAV_MISSION_ACCEPTED if err is None else M.MAV_MISSION_ERROR, mt)
            return
        now = self.wall()
        s.transfer = _Transfer(True, mt, src, int(m.count), last_rx=now)
        s.done_upload = None
        self._request(i, s.transfer)

    def _on_item(self, i: int, m: Any, t_s: float) -> None:
        s = self.drones[i]
        src = (m.get_srcSystem(), m.get_srcComponent())
        mt = int(getattr(m, "mission_type", 0))
        is_int = m.get_msgId() == M.MAVLINK_MSG_ID_MISSION_ITEM_INT
        tr = s.transfer
        if tr is None or not tr.up:
            if s.done_upload == (src, mt, m.seq + 1):  # the GCS missed our ACK and sent the last item again
                self._ack(i, src, M.MAV_MISSION_ACCEPTED, mt)
            elif tr is None:
                self._reject(i, src, M.MAV_MISSION_ERROR, mt, "Mission item ignored: no upload in progress")
            return
        if src != tr.partner:
            self.statustext(i, M.MAV_SEVERITY_WARNING, "Mission item ignored: partner id mismatch")
            return
        if mt != tr.mission_type:
            s.transfer = None
            self._reject(i, src, M.MAV_MISSION_ERROR, mt, "Mission upload aborted: mission type changed")
            return
        tr.last_rx = self.wall()
        if m.seq != tr.seq:
            return  # out of sequence: ignored, the retry asks for the expected one (PX4, spec)
        tr.int_mode = is_int
        raw = self._raw(m, is_int)
        code, text = self._check(raw, mt, tr.count, m.seq)
        if code != M.MAV_MISSION_ACCEPTED:
            s.transfer = None
            self._reject(i, src, code, mt, f"Mission item {m.seq} rejected: {text}")
            return
        tr.items.append(raw)
        tr.seq += 1
        tr.retries = 0
        if tr.seq < tr.count:
            self._request(i, tr)
            return
        s.transfer = None
        err = self._commit(i, mt, tr.items)
        if err is not None:
            code, text = err
            self._reject(i, src, code, mt, f"Mission rejected: {text}")
            return
        s.done_upload = (src, mt, tr.count)
        self._ack(i, src, M.MAV_MISSION_ACCEPTED, mt)

    @staticmethod
    def _raw(m: Any, is_int: bool) -> RawItem:
        params = (float(m.param1), float(m.param2), float(m.param3), float(m.param4))
        if is_int:
            x, y = int(m.x), int(m.y)
        elif m.frame in LOCAL_FRAMES:
            x, y = _to_int(m.x, 1e4), _to_int(m.y, 1e4)
        elif m.frame in POSITION_FRAMES:
            x, y = _to_int(m.x, 1e7), _to_int(m.y, 1e7)
        else:
            x, y = _to_int(m.x, 1.0), _to_int(m.y, 1.0)
        return RawItem(int(m.frame), int(m.command), int(m.autocontinue), params, x, y, float(m.z))

    # ------------------------------------------------------------------ validation and conversion
    def _check(self, it: RawItem, mt: int, count: int, seq: int) -> tuple[int, str]:
        """(MAV_MISSION_RESULT, reason) of one uploaded item."""
        c = it.command
        p1, p2, _p3, p4 = it.params
        if it.frame not in FRAMES:
            return M.MAV_MISSION_UNSUPPORTED_FRAME, f"frame {it.frame} not supported"
        if mt == M.MAV_MISSION_TYPE_MISSION:
            if c not in ms.SUPPORTED_COMMANDS:
                return M.MAV_MISSION_UNSUPPORTED, f"command {c} not supported"
            if c in ms.POSITION_COMMANDS and it.frame not in POSITION_FRAMES:
                return M.MAV_MISSION_UNSUPPORTED_FRAME, f"command {c} needs a position frame"
            if c in (ms.NAV_WAYPOINT, ms.NAV_LOITER_TIME) and not (math.isfinite(p1) and p1 >= 0):
                return M.MAV_MISSION_INVALID_PARAM1, f"hold time {p1} must be >= 0"
            if c == ms.NAV_WAYPOINT and not (math.isnan(p2) or 0 <= p2 < math.inf):
                return M.MAV_MISSION_INVALID_PARAM2, f"acceptance radius {p2} must be >= 0"
            if c in ms.POSITION_COMMANDS and math.isinf(p4):
                return M.MAV_MISSION_INVALID_PARAM4, "yaw must be finite or NaN"
            if c == ms.DO_JUMP:
                if not (math.isfinite(p1) and p1 == round(p1) and 0 <= p1 < count and int(p1) != seq):
                    return M.MAV_MISSION_INVALID_PARAM1, f"DO_JUMP target {p1} outside 0..{count - 1}"
                if not (math.isfinite(p2) and p2 == round(p2) and p2 >= 0):
                    return M.MAV_MISSION_INVALID_PARAM2, f"DO_JUMP repeat {p2} must be an integer >= 0"
            if c == ms.DO_CHANGE_SPEED and not (math.isnan(p2) or p2 == -1 or 0 < p2 <= 30):
                return M.MAV_MISSION_INVALID_PARAM2, f"speed {p2} m/s outside 0..30 (-1 default)"
        elif mt == M.MAV_MISSION_TYPE_FENCE:
            if c not in FENCE_COMMANDS:
                return M.MAV_MISSION_UNSUPPORTED, f"fence command {c} not supported"
            if c in FENCE_POLYGON and not (math.isfinite(p1) and p1 >= 3):
                return M.MAV_MISSION_INVALID_PARAM1, f"polygon vertex count {p1} < 3"
            if c in FENCE_CIRCLE and not (math.isfinite(p1) and p1 > 0):
                return M.MAV_MISSION_INVALID_PARAM1, f"circle radius {p1} must be > 0"
            if it.frame not in POSITION_FRAMES:
                return M.MAV_MISSION_UNSUPPORTED_FRAME, "fence items need a position frame"
        else:
            if c not in RALLY_COMMANDS:
                return M.MAV_MISSION_UNSUPPORTED, f"rally command {c} not supported"
            if it.frame not in POSITION_FRAMES:
                return M.MAV_MISSION_UNSUPPORTED_FRAME, "rally points need a position frame"
        if it.frame in POSITION_FRAMES and c not in (ms.DO_JUMP, ms.DO_CHANGE_SPEED, ms.NAV_RETURN_TO_LAUNCH):
            here = c in _CURRENT_IF_ZERO and (it.x == _NAN_INT or it.y == _NAN_INT)
            if it.frame not in LOCAL_FRAMES and not here:
                if not -900_000_000 <= it.x <= 900_000_000:
                    return M.MAV_MISSION_INVALID_PARAM5_X, f"latitude {it.x / 1e7} outside -90..90"
                if not -1_800_000_000 <= it.y <= 1_800_000_000:
                    return M.MAV_MISSION_INVALID_PARAM6_Y, f"longitude {it.y / 1e7} outside -180..180"
            if math.isinf(it.z) or (math.isnan(it.z) and c not in (ms.NAV_TAKEOFF, ms.NAV_LAND)):
                return M.MAV_MISSION_INVALID_PARAM7, f"altitude {it.z} not finite"
        return M.MAV_MISSION_ACCEPTED, ""

    def _ned(self, i: int, it: RawItem) -> tuple[float, float, float]:
        """World NED of a position item; NaN components mean "current"."""
        if it.frame in LOCAL_FRAMES:
            return it.x / 1e4, it.y / 1e4, it.z
        if it.x == _NAN_INT or it.y == _NAN_INT or (it.x == 0 and it.y == 0 and it.command in _CURRENT_IF_ZERO):
            lat = lon = math.nan
        else:
            lat, lon = it.x / 1e7, it.y / 1e7
        alt = it.z + self.home_amsl_m(i) if it.frame in RELATIVE_FRAMES else it.z
        n, e, d = self.origin.to_ned(0.0 if math.isnan(lat) else lat, 0.0 if math.isnan(lon) else lon,
                                     0.0 if math.isnan(alt) else alt)[0].tolist()
        return (math.nan if math.isnan(lat) else n, math.nan if math.isnan(lon) else e,
                math.nan if math.isnan(alt) else d)

    def mission_items(self, i: int, raw: list[RawItem]) -> list[ms.MissionItem]:
        """Uploaded MISSION items of drone i -> executor items (world NED)."""
        out = []
        for it in raw:
            p1, p2, _p3, p4 = it.params
            c = it.command
            yaw = math.radians(p4) if c in ms.POSITION_COMMANDS and math.isfinite(p4) else math.nan
            if c == ms.NAV_LOITER_TIME:
                yaw = math.nan  # param4 is the exit direction for LOITER_TIME, not a yaw
            pos = self._ned(i, it) if c in ms.POSITION_COMMANDS else (math.nan,) * 3
            out.append(ms.MissionItem(
                c, pos,
                hold_s=p1 if c in (ms.NAV_WAYPOINT, ms.NAV_LOITER_TIME) else 0.0,
                acceptance_m=p2 if c == ms.NAV_WAYPOINT and math.isfinite(p2) else 0.0,
                yaw_rad=yaw,
                speed_mps=p2 if c == ms.DO_CHANGE_SPEED and p2 != -1 else math.nan,
                jump_to=int(p1) if c == ms.DO_JUMP else -1,
                jump_repeat=int(p2) if c == ms.DO_JUMP else 0,
                autocontinue=bool(it.autocontinue)))
        return out

    def fence(self, i: int, raw: list[RawItem]) -> gf.Fence:
        """Uploaded FENCE items of drone i -> a Fence (raises ValueError on a bad polygon grouping)."""
        polygons, circles = [], []
        k = 0
        while k < len(raw):
            it = raw[k]
            if it.command in FENCE_POLYGON:
                nv = int(round(it.params[0]))
                group = raw[k:k + nv]
                if len(group) < nv or any(g.command != it.command or int(round(g.params[0])) != nv for g in group):
                    raise ValueError(f"fence polygon at item {k}: {nv} vertices expected")
                verts = np.array([self._ned(i, g)[:2] for g in group])
                polygons.append(gf.Polygon(verts, inclusion=it.command == FENCE_POLYGON[0]))
                k += nv
                continue
            if it.command in FENCE_CIRCLE:
                n_, e_, _ = self._ned(i, it)
                circles.append(gf.Circle((n_, e_), float(it.params[0]), inclusion=it.command == FENCE_CIRCLE[0]))
            k += 1
        return gf.Fence.make(polygons, circles)

    def _commit(self, i: int, mt: int, raw: list[RawItem]) -> tuple[int, str] | None:
        """Hand a complete list to the autopilot; None, or (MAV_MISSION_RESULT, reason) with the old list kept."""
        try:
            if mt == M.MAV_MISSION_TYPE_MISSION:
                r = self.ap.set_mission(i, self.mission_items(i, raw))
                if not r.ok:
                    return M.MAV_MISSION_INVALID, r.reason
            elif mt == M.MAV_MISSION_TYPE_FENCE:
                self.ap.set_geofence(i, self.fence(i, raw))
        except ValueError as e:
            return M.MAV_MISSION_INVALID, str(e)
        self.drones[i].lists[mt] = list(raw)
        return None

    # ------------------------------------------------------------------ download
    def _on_request_list(self, i: int, m: Any, t_s: float) -> None:
        s = self.drones[i]
        src = (m.get_srcSystem(), m.get_srcComponent())
        mt = int(getattr(m, "mission_type", 0))
        tr = s.transfer
        if tr is not None and (tr.up or tr.partner != src):
            self.statustext(i, M.MAV_SEVERITY_INFO, "Mission download request ignored, already active")
            return
        if mt not in TYPES:
            self._reject(i, src, M.MAV_MISSION_UNSUPPORTED, mt, f"Mission type {mt} not supported")
            return
        count = len(s.lists[mt])
        s.transfer = _Transfer(False, mt, src, count, last_rx=self.wall()) if count else None
        self.emit(i, M.MAVLink_mission_count_message,
                  _values(M.MAVLink_mission_count_message, target_system=src[0], target_component=src[1],
                          count=count, mission_type=mt))

    def _on_request(self, i: int, m: Any, t_s: float) -> None:
        s = self.drones[i]
        src = (m.get_srcSystem(), m.get_srcComponent())
        mt = int(getattr(m, "mission_type", 0))
        tr = s.transfer
        if tr is None or tr.up:
            return  # no download in progress: ignored silently, as PX4 (buggy OSDs)
        if src != tr.partner or mt != tr.mission_type:
            self.statustext(i, M.MAV_SEVERITY_WARNING, "Mission request ignored: partner or type mismatch")
            return
        tr.last_rx = self.wall()
        if m.seq == tr.seq and tr.seq < tr.count:
            tr.seq += 1
        elif m.seq != tr.seq - 1:  # neither the next item nor a repeat of the last one
            s.transfer = None
            self._reject(i, src, M.MAV_MISSION_ERROR, mt, f"Mission request {m.seq} unexpected, aborted")
            return
        self._send_item(i, tr, m.seq, m.get_msgId() == M.MAVLINK_MSG_ID_MISSION_REQUEST_INT)

    def _send_item(self, i: int, tr: _Transfer, seq: int, as_int: bool) -> None:
        it = self.drones[i].lists[tr.mission_type][seq]
        p1, p2, p3, p4 = it.params
        current = 1 if tr.mission_type == M.MAV_MISSION_TYPE_MISSION and seq == self._current(i)[0] else 0
        x: float  # int (scaled 1e7 / 1e4) for MISSION_ITEM_INT, float for MISSION_ITEM
        y: float
        if as_int:
            cls, x, y = M.MAVLink_mission_item_int_message, it.x, it.y
        else:
            cls = M.MAVLink_mission_item_message
            scale = 1e4 if it.frame in LOCAL_FRAMES else 1e7 if it.frame in POSITION_FRAMES else 1.0
            x, y = it.x / scale, it.y / scale
        self.emit(i, cls, _values(cls, target_system=tr.partner[0], target_component=tr.partner[1], seq=seq,
                                  frame=it.frame, command=it.command, current=current, autocontinue=it.autocontinue,
                                  param1=p1, param2=p2, param3=p3, param4=p4, x=x, y=y, z=it.z,
                                  mission_type=tr.mission_type))

    def _on_ack(self, i: int, m: Any, t_s: float) -> None:
        s = self.drones[i]
        tr = s.transfer
        src = (m.get_srcSystem(), m.get_srcComponent())
        if tr is None or src != tr.partner:
            return
        if not tr.up:
            s.transfer = None  # download finished (or cancelled) by the GCS
        elif m.type == M.MAV_MISSION_UNSUPPORTED:  # the partner does not do this item flavour: switch
            tr.int_mode = not tr.int_mode
            tr.last_rx = self.wall()
            self._request(i, tr)
        elif m.type == M.MAV_MISSION_OPERATION_CANCELLED:
            s.transfer = None

    # ------------------------------------------------------------------ clear, set current
    def _on_clear_all(self, i: int, m: Any, t_s: float) -> None:
        s = self.drones[i]
        src = (m.get_srcSystem(), m.get_srcComponent())
        mt = int(getattr(m, "mission_type", 0))
        if s.transfer is not None:
            self.statustext(i, M.MAV_SEVERITY_WARNING, "Mission clear ignored: transfer in progress")
            return
        types = TYPES if mt == M.MAV_MISSION_TYPE_ALL else (mt,)
        if any(t not in TYPES for t in types):
            self._reject(i, src, M.MAV_MISSION_UNSUPPORTED, mt, f"Mission type {mt} not supported")
            return
        for t in types:
            self._commit(i, t, [])
        self._ack(i, src, M.MAV_MISSION_ACCEPTED, mt)

    def _on_set_current(self, i: int, m: Any, t_s: float) -> None:
        tr = self.drones[i].transfer
        if tr is not None and tr.up:
            self.statustext(i, M.MAV_SEVERITY_WARNING, "Mission set current ignored: upload in progress")
            return
        r = self.ap.set_mission_current(i, int(m.seq))
        if not r.ok:
            self.statustext(i, M.MAV_SEVERITY_WARNING, f"Mission set current: {r.reason}")
        self._send_current(i, self._current(i))


_NAN_INT = 0x7FFFFFFF  # INT32_MAX: an integer x/y that was NaN in a float upload


def _to_int(v: float, scale: float) -> int:
    if not math.isfinite(v):
        return _NAN_INT
    return int(max(-2**31, min(2**31 - 1, round(v * scale))))

