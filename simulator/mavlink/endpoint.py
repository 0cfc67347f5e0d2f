"""One MAVLink 2 UDP endpoint per drone over the autopilot API (see docs/mavlink.md).

Drone i (sysid i+1, compid 1) listens on UDP host:base_port+i. Every address that sent a valid
frame within `client_timeout_s` (wall clock) is a client; every outgoing frame is encoded once and
the same bytes go to every client and every configured output. Frames for one drone are packed
into datagrams of at most `max_datagram_bytes` (as PX4 does); 0 sends one frame per datagram.
All times on the wire are simulation time. The parts with no sockets live beside it: transport.py
(datagram packing, destinations, client expiry), stream_schedule.py (which stream is due),
commands.py (command dispatch and retransmission dedupe), params_protocol.py, mission_protocol.py.
"""

from __future__ import annotations

import logging
import math
import select
import socket
import struct
import time
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

import simulator.mavlink.commands as commands
import simulator.mavlink.position_target as ptarget
from simulator.autopilot.api import MavResult
from simulator.mavlink.commands import CommandRequest, Outcome
from simulator.mavlink.framing import Encoder, FrameFilter, Parser, PayloadPacker, frame_many, payload_of
from simulator.mavlink.mission_protocol import HANDLED as MISSION_MSGS
from simulator.mavlink.mission_protocol import MissionService
from simulator.mavlink.params_protocol import ParamService, ParamTable
from simulator.mavlink.stream_schedule import DUE_EPS_S, StreamSchedule
from simulator.mavlink.telemetry import (
    ARRAY_BUILDERS,
    MSG_CLASS,
    SENSOR_ARRAY_BUILDERS,
    STATE_BUILDERS,
    STATE_COLS,
    STREAM_INDEX,
    STREAMS,
    Origin,
    StateBatch,
    heartbeat_values,
    sensor_payloads,
    time_boot_ms,
)
from simulator.mavlink.tlog import TlogWriter, stamp_many
from simulator.mavlink.transport import drop_silent_clients, expand_output, pack_datagrams, send_datagrams
from simulator.sensors.noise import STD_DEFAULTS, STD_NAMES, SensorModel

log = logging.getLogger(__name__)
M = mavlink2

# unsigned frames accepted when a signing key is set: requests that change nothing
ALLOW_UNSIGNED: frozenset[int] = frozenset({
    M.MAVLINK_MSG_ID_HEARTBEAT, M.MAVLINK_MSG_ID_SYSTEM_TIME, M.MAVLINK_MSG_ID_PARAM_REQUEST_READ,
    M.MAVLINK_MSG_ID_PARAM_REQUEST_LIST, M.MAVLINK_MSG_ID_MISSION_REQUEST_LIST, M.MAVLINK_MSG_ID_TIMESYNC,
    M.MAVLINK_MSG_ID_MISSION_REQUEST_INT, M.MAVLINK_MSG_ID_MISSION_REQUEST,
    M.MAVLINK_MSG_ID_RADIO_STATUS, M.MAVLINK_MSG_ID_REQUEST_DATA_STREAM, M.MAVLINK_MSG_ID_PING,
})
# received and deliberately ignored (not counted as unhandled)
IGNORED: frozenset[int] = frozenset({
    M.MAVLINK_MSG_ID_HEARTBEAT, M.MAVLINK_MSG_ID_SYSTEM_TIME, M.MAVLINK_MSG_ID_RADIO_STATUS,
    M.MAVLINK_MSG_ID_REQUEST_DATA_STREAM,
})

COUNTER_KEYS: tuple[str, ...] = (
    "rx_datagrams", "rx_frames", "bad_crc", "parse_errors", "unknown_msgid", "wrong_target",
    "unsigned_rejected", "bad_signature", "rejected_setpoints", "rejected_commands", "rejected_params",
    "unhandled", "handler_errors", "bad_sensor", "tx_frames", "tx_errors", "encode_errors",
    "geofence_breaches",  # the autopilot's count (Geofence.breaches), copied in by _sync_autopilot_counters
)

CAPABILITIES = (
    M.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    | M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT
)
FLIGHT_SW_VERSION = (0 << 24) | (1 << 16) | (0 << 8) | M.FIRMWARE_VERSION_TYPE_DEV  # 0.1.0 dev
UID_BASE = 0x5357524D00000000  # "SWRM" << 32, | sysid

_SEV_CRITICAL = M.MAV_SEVERITY_CRITICAL
_SEV_WARNING = M.MAV_SEVERITY_WARNING
_SEV_INFO = M.MAV_SEVERITY_INFO
MAX_DATAGRAMS_PER_POLL = 2000  # per socket per poll() call (rounds of one datagram per ready socket)
MAX_DRONES = 255  # sysid i + 1 is one byte
BATCH_SETPOINTS_FROM = 12  # fewer setpoints in a poll: one scalar call each (cheaper than numpy's fixed cost)
KEEPALIVE_CHECK_S = 0.05  # wall: how often poll() looks for drones whose keep-alive heartbeat is due
NO_ANSWER_MS = -1  # answer_ms(): no accepted SET_ATTITUDE_TARGET yet
_SAT = M.MAVLink_set_attitude_target_message
_SAT_FILTER = FrameFilter((_SAT,))
_STATE_COL_IDX = np.flatnonzero(STATE_COLS)  # the stream columns built from the state batch
# streams packed for all drones at once
_HOT_COLS = np.array([s.msg_id in ARRAY_BUILDERS if not s.sensor else s.sensor in SENSOR_ARRAY_BUILDERS
                      for s in STREAMS])
_HOT_K = np.flatnonzero(_HOT_COLS)
_PACKERS = {int(k): PayloadPacker(MSG_CLASS[STREAMS[k].msg_id]) for k in _HOT_K}
_STREAM_MSG_ID = np.array([s.msg_id for s in STREAMS])
_STREAM_CRC_EXTRA = np.array([MSG_CLASS[s.msg_id].crc_extra for s in STREAMS])


class _Drone:
    """Per-drone link state."""

    def __init__(self, i: int, sock: socket.socket, port: int) -> None:
        self.i = i
        self.sysid = i + 1
        self.sock = sock
        self.port = port
        self.mav = Parser(None, srcSystem=self.sysid, srcComponent=M.MAV_COMP_ID_AUTOPILOT1)
        self.mav.robust_parsing = True
        self.enc: Encoder
        self.clients: dict[tuple[str, int], float] = {}
        self.outputs: list[tuple[str, int]] = []
        self.dests: list[tuple[str, int]] = []
        self.out: list[bytes] = []  # queued chunks: one frame, or a telemetry tick's frames that fit one datagram
        self.out_frames = 0  # frames in out
        self.counters: dict[str, int] = dict.fromkeys(COUNTER_KEYS, 0)
        self.tlog: TlogWriter | None = None
        self.params: ParamTable
        self.acks = commands.AckCache()
        self.last_sp_t: float | None = None
        self.last_hb_wall = -math.inf
        self.statustext_id = 0
        self.tick_frames: list[bytes] = []  # the chunks of the last telemetry tick (resend_tick)
        self.tick_n = 0  # and their number of frames
        self.tick_t: float = -math.inf

    def rebuild_dests(self) -> None:
        seen = dict.fromkeys(self.outputs)
        seen.update(dict.fromkeys(self.clients))
        self.dests = list(seen)


class MavlinkEndpoints:
    """MAVLink endpoints for all drones of one autopilot.

    Call `poll(t_s)` often (it reads and answers), `send_due(t_s, sensors)` every sim tick
    (telemetry at SR_* rates in sim time), `close()` at the end.
    """

    def __init__(
        self,
        autopilot: Any,
        base_port: int = 14540,
        host: str = "127.0.0.1",
        outputs: Iterable[str] = (),
        signing_key: bytes | None = None,
        sensor_model: SensorModel | None = None,
        home_lat_deg: float = 47.397742,
        home_lon_deg: float = 8.545594,
        home_alt_m: float = 488.0,
        tlog_dir: str | Path | None = None,
        client_timeout_s: float = 5.0,
        *,
        seed: int = 0,
        params_per_poll: int = 20,
        max_datagram_bytes: int = 1400,
    ) -> None:
        self.autopilot = autopilot
        self.n = int(autopilot.n)
        if self.n > MAX_DRONES:
            raise ValueError(f"{self.n} drones: MAVLink system ids are 1-{MAX_DRONES}, so at most {MAX_DRONES} "
                             "drones can have endpoints (the batch runner has no such limit)")
        self.base_port = int(base_port)
        self.host = host
        self.client_timeout_s = float(client_timeout_s)
        self.max_datagram_bytes = int(max_datagram_bytes)
        self.origin = Origin(float(home_lat_deg), float(home_lon_deg), float(home_alt_m))
        self.model = sensor_model if sensor_model is not None else SensorModel(self.n, seed)
        self._aux_model = SensorModel(self.n, seed + 7919)  # on-request messages: keep the main stream reproducible
        if signing_key is not None and len(bytes(signing_key)) != 32:
            raise ValueError(f"signing_key must be 32 bytes, got {len(bytes(signing_key))}")
        self.signing_key = bytes(signing_key) if signing_key is not None else None
        self.wall0_s = time.time()
        self._t_s = 0.0
        self._closed = False
        out_templates = list(outputs)
        self._drones: list[_Drone] = []
        self._dirty: list[_Drone] = []  # drones with queued frames (flushed once per poll/send_due)
        self._pending_sp: list[tuple[_Drone, tuple]] = []  # fast-path setpoints, applied at the end of poll()
        self._by_fd: dict[int, _Drone] = {}
        self._poller = select.epoll()  # registered once: a wait costs O(ready sockets), not O(n)
        self._rx_wall = time.monotonic()  # wall time of the poll round being read (client last-heard times)
        self._last_pos = np.full((self.n, 3), np.nan)  # each drone's last noisy position sent (NED m; NaN: none yet)
        try:
            for i in range(self.n):
                port = self.base_port + i
                sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                try:
                    sock.bind((host, port))
                except OSError as e:
                    sock.close()
                    raise OSError(e.errno, f"drone {i + 1}: cannot bind UDP {host}:{port}: {e.strerror}"
                                  f" (port in use? choose another --base-port)") from e
                sock.setblocking(False)
                for opt in (socket.SO_RCVBUF, socket.SO_SNDBUF):
                    try:
                        sock.setsockopt(socket.SOL_SOCKET, opt, 1 << 20)
                    except OSError:
                        pass
                d = _Drone(i, sock, port)
                self._drones.append(d)
                d.enc = Encoder(d.mav, self.signing_key, link_id=0)
                if self.signing_key is not None:
                    d.mav.signing.allow_unsigned_callback = _allow_unsigned
                d.outputs = [expand_output(t, i) for t in out_templates]
                d.rebuild_dests()
                d.params = ParamTable(autopilot.params[i], d.counters)
                if tlog_dir is not None:
                    d.tlog = TlogWriter(Path(tlog_dir) / f"drone_{i + 1}.tlog", self.wall0_s)
                self._by_fd[sock.fileno()] = d
                self._poller.register(sock.fileno(), select.EPOLLIN)
        except BaseException:
            self.close()
            raise
        self._schedule = StreamSchedule(self.n, len(STREAMS))
        self._local_pos_col = [s.msg_id for s in STREAMS].index(M.MAVLINK_MSG_ID_LOCAL_POSITION_NED)
        self._local_pos_sent_t = np.full(self.n, -np.inf)
        # lockstep bookkeeping for the runner, as arrays (O(1) numpy per poll instead of a loop over drones)
        self._local_pos_sent_ms = np.full(self.n, np.iinfo(np.int64).min, dtype=np.int64)
        self._answer_ms = np.full(self.n, NO_ANSWER_MS, dtype=np.int64)
        self._last_hb_wall = np.full(self.n, -np.inf)
        self._next_keepalive_check = -math.inf
        self._std = np.tile(np.array(STD_DEFAULTS), (self.n, 1))
        self._sensor_cols = {s.sensor: k for k, s in enumerate(STREAMS) if s.sensor}
        self._last_refresh_t = -math.inf
        self._params_dirty = True
        self._last_maint_wall = time.monotonic()
        self._refresh_params(0.0, initial=True)
        self.param_service = ParamService(
            [d.params for d in self._drones], lambda i, k, t: self._emit_param(self._drones[i], k, t),
            lambda i, text, t: self._statustext(self._drones[i], _SEV_WARNING, text, t),
            autopilot.set_param, params_per_poll)
        self._sp_notices = ptarget.RejectNotices(self.n)  # rate-limited STATUSTEXT for refused setpoints
        self._handlers = {
            M.MAVLINK_MSG_ID_COMMAND_LONG: self._on_command_long,
            M.MAVLINK_MSG_ID_COMMAND_INT: self._on_command_int,
            M.MAVLINK_MSG_ID_SET_MODE: self._on_set_mode,
            M.MAVLINK_MSG_ID_PARAM_REQUEST_LIST: self._on_param_request_list,
            M.MAVLINK_MSG_ID_PARAM_REQUEST_READ: self._on_param_request_read,
            M.MAVLINK_MSG_ID_PARAM_SET: self._on_param_set,
            M.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET: self._on_set_attitude_target,
            M.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED: self._on_set_position_target_local,
            M.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT: self._on_set_position_target_global,
            M.MAVLINK_MSG_ID_TIMESYNC: self._on_timesync,
            M.MAVLINK_MSG_ID_PING: self._on_ping,
        }
        # the mission microservice (mission_protocol.py): upload/download/clear/set current, MISSION_CURRENT
        self.missions = MissionService(autopilot, self.origin,
                                       lambda i, cls, vals: self._emit_values(self._drones[i], cls, vals, self._t_s),
                                       lambda i, sev, text: self._statustext(self._drones[i], sev, text, self._t_s),
                                       self.home_amsl_m)
        self._handlers.update(dict.fromkeys(MISSION_MSGS, self._on_mission))

    # ------------------------------------------------------------------ public API

    @property
    def ports(self) -> list[int]:
        """UDP port of each drone (index i)."""
        return [d.port for d in self._drones]

    def counters(self, i: int) -> dict[str, int]:
        """A copy of drone i's link counters (keys COUNTER_KEYS)."""
        self._sync_autopilot_counters()
        return dict(self._drones[i].counters)

    def _sync_autopilot_counters(self) -> None:
        """Counters the autopilot keeps (geofence breaches) into each drone's counter dict, which the
        read-only parameters (GF_BREACHES) and sim_metrics.json read."""
        fence = getattr(self.autopilot, "geofence", None)
        if fence is not None:
            for d, b in zip(self._drones, fence.breaches.tolist(), strict=True):
                d.counters["geofence_breaches"] = b

    def clients(self, i: int) -> list[tuple[str, int]]:
        """Addresses currently receiving drone i's telemetry (clients and outputs)."""
        return list(self._drones[i].dests)

    def state_sent_t_s(self, i: int) -> float:
        """Sim time of the last LOCAL_POSITION_NED sent for drone i (what a companion answers in lockstep)."""
        return float(self._local_pos_sent_t[i])

    def companion_answer_t_s(self, i: int) -> float | None:
        """Sim time (time_boot_ms / 1000) of the last accepted SET_ATTITUDE_TARGET for drone i."""
        return self._drones[i].last_sp_t

    def answer_ms(self) -> np.ndarray:
        """(n,) int64 time_boot_ms of each drone's last accepted SET_ATTITUDE_TARGET (NO_ANSWER_MS if none).

        The live array (read it, do not write it): what the lockstep barrier compares per poll.
        """
        return self._answer_ms

    def state_sent_ms(self) -> np.ndarray:
        """(n,) int64 round(1000 * sim time) of the last LOCAL_POSITION_NED sent per drone (live array)."""
        return self._local_pos_sent_ms

    def poll(self, t_s: float, wait_s: float = 0.0) -> int:
        """Read and handle all pending datagrams at sim time t_s, first waiting up to wait_s (wall)
        for one to arrive; returns the number of valid frames."""
        if self._closed:
            return 0
        self._t_s = t_s
        handled = 0
        # rounds: one datagram from every ready socket, then ask epoll again (one syscall tells which
        # sockets still hold datagrams, where reading each until EAGAIN costs a failed recvfrom per
        # socket); a drone's datagrams stay in their order
        timeout = wait_s if wait_s > 0 else 0
        for _ in range(MAX_DATAGRAMS_PER_POLL):
            try:
                ready = self._poller.poll(timeout)
            except InterruptedError:
                break
            if not ready:
                break
            timeout = 0
            self._rx_wall = time.monotonic()
            for fd, _ev in ready:
                d = self._by_fd.get(fd)
                if d is None:
                    continue
                try:
                    data, addr = d.sock.recvfrom(65535)
                except (BlockingIOError, InterruptedError):
                    continue
                except OSError:  # e.g. ECONNREFUSED from an ICMP error; keep going
                    continue
                handled += self._on_datagram(d, data, addr, t_s)
        self._apply_setpoints()
        wall = time.monotonic()
        if self.param_service.streaming:
            self.param_service.poll(t_s)
        if wall >= self._next_keepalive_check:
            # keep-alive: stock GCSs drop a vehicle after ~3.5 s without heartbeat (wall clock); the
            # HEARTBEAT needs three fields, no state batch (at RTF 0.1 this runs for every drone each
            # wall second)
            self._next_keepalive_check = wall + KEEPALIVE_CHECK_S
            due = (wall - self._last_hb_wall >= 1.0) & self._schedule.enabled(0)
            for i in np.flatnonzero(due).tolist():
                self._keepalive_heartbeat(self._drones[i], t_s, wall)
        self.missions.poll()  # upload retries and transfer timeouts (wall clock)
        self._flush_all()
        self._maintain(wall)
        return handled

    def send_due(self, t_s: float, sensors: Mapping[str, Mapping[int, np.ndarray]] | None = None) -> int:
        """Send telemetry and world-sensor messages due at sim time t_s, and pending STATUSTEXTs.

        Returns the number of frames queued.
        """
        if self._closed:
            return 0
        self._t_s = t_s
        if self._params_dirty or t_s - self._last_refresh_t >= 1.0 or t_s < self._last_refresh_t:
            self._refresh_params(t_s)
        n_frames = self._pop_events(t_s)
        self.missions.send_due(t_s)  # MISSION_CURRENT, MISSION_ITEM_REACHED
        # no stream that can go out is due (4 of 5 calls at 250 Hz): without world sensors only the state
        # streams can (a sensor stream whose reading is absent stays due, so the minimum over all would not do)
        nd = self._schedule.next_due
        if (nd.min() if sensors else nd[:, _STATE_COL_IDX].min()) > t_s + DUE_EPS_S:
            self._flush_all()
            self._maintain(time.monotonic())
            return n_frames
        due = self._schedule.due(t_s)
        if sensors:
            present = np.zeros((self.n, len(STREAMS)), dtype=bool)
            present[:, STATE_COLS] = True
            for kind, per_drone in sensors.items():
                col = self._sensor_cols.get(kind)
                if col is None or not per_drone:
                    continue
                keys = np.array(list(per_drone))
                if keys.dtype.kind in "iu":  # drone indices (the usual case): one array operation
                    present[keys[(keys >= 0) & (keys < self.n)], col] = True
                    continue
                for i in per_drone:
                    if isinstance(i, (int, np.integer)) and 0 <= i < self.n:
                        present[i, col] = True
            due &= present
        else:
            due[:, ~STATE_COLS] = False
        if due.any():
            n_frames += self._send_streams(t_s, due, sensors or {})
            lp = due[:, self._local_pos_col]
            self._local_pos_sent_t[lp] = t_s
            self._local_pos_sent_ms[lp] = time_boot_ms(t_s)
            self._schedule.advance(due, t_s)
        self._flush_all()
        self._maintain(time.monotonic())
        return n_frames

    def close(self) -> None:
        """Close sockets and tlogs (idempotent)."""
        self._closed = True
        for d in self._drones:
            try:
                self._flush(d)
            except Exception:  # closing must not fail
                pass
            d.sock.close()  # closing a socket removes it from the epoll set
            if d.tlog is not None:
                d.tlog.close()
        self._poller.close()

    def __enter__(self) -> MavlinkEndpoints:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ used by commands.py

    def home_amsl_m(self, i: int) -> float:
        """AMSL altitude of drone i's home, m."""
        return self.origin.alt_m - float(self.autopilot.snapshot(i).home_ned_m[2])

    def is_stream(self, msg_id: int) -> bool:
        return msg_id in STREAM_INDEX

    def can_build(self, msg_id: int) -> bool:
        return msg_id in STATE_BUILDERS or msg_id in (M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, M.MAVLINK_MSG_ID_STATUSTEXT)

    def interval_us(self, i: int, msg_id: int) -> int:
        """Current interval of a stream in us (-1 disabled, 0 not a stream)."""
        k = STREAM_INDEX.get(msg_id)
        return 0 if k is None else self._schedule.interval_us(i, k)

    def set_interval(self, i: int, msg_id: int, interval_us: int, t_s: float) -> None:
        """SET_MESSAGE_INTERVAL: -1 stop, 0 back to the SR_* default, >0 interval in us."""
        self._schedule.set_override(i, STREAM_INDEX[msg_id], interval_us, t_s)

    def send_message(self, i: int, msg_id: int, t_s: float) -> bool:
        """Queue one message for drone i now (REQUEST_MESSAGE and friends); False if unknown."""
        d = self._drones[i]
        if msg_id in STATE_BUILDERS:
            batch = self._batch(np.array([i]), t_s, self._aux_model)
            vals = STATE_BUILDERS[msg_id](batch, 0)  # None: nothing to report (a setpoint echo)
            ok = vals is not None and self._emit_values(d, MSG_CLASS[msg_id], vals, t_s)
            if msg_id == M.MAVLINK_MSG_ID_HEARTBEAT and ok:
                self._mark_heartbeat(d, time.monotonic())
            return ok
        if msg_id == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            z8 = (0,) * 8
            vals = (CAPABILITIES, UID_BASE | d.sysid, FLIGHT_SW_VERSION, 0, 0, 0, 0, 0, *z8, *z8, *z8, *(0,) * 18)
            return self._emit_values(d, M.MAVLink_autopilot_version_message, vals, t_s)
        if msg_id == M.MAVLINK_MSG_ID_STATUSTEXT:
            c = d.counters
            text = ("LNK " + " ".join(f"{k}={c[k]}" for k in COUNTER_KEYS if c[k] or k == "rx_frames"))
            self._statustext(d, _SEV_INFO, text, t_s)
            return True
        return False

    def send_message_interval(self, i: int, msg_id: int) -> None:
        self._emit_values(self._drones[i], M.MAVLink_message_interval_message,
                          (self.interval_us(i, msg_id), msg_id), self._t_s)

    # ------------------------------------------------------------------ receiving

    def _fast_setpoint(self, d: _Drone, data: bytes, addr: tuple[str, int], t_s: float) -> bool:
        """Fast path for the commonest datagram: one unsigned MAVLink 2 SET_ATTITUDE_TARGET frame.

        Returns False (caller falls back to pymavlink) for anything else or a bad CRC.
        """
        frame = _SAT_FILTER.single(data)
        if frame is None:
            return False
        v = frame[3]
        c = d.counters
        c["rx_frames"] += 1
        self._register(d, addr)
        if d.tlog is not None:
            d.tlog.write(t_s, data)
        if (v[9] != 0 and v[9] != d.sysid) or v[10] not in (0, M.MAV_COMP_ID_AUTOPILOT1):
            c["wrong_target"] += 1
            return True
        self._pending_sp.append((d, v))
        return True

    def _apply_setpoints(self) -> None:
        """The SET_ATTITUDE_TARGETs the fast path took since the last call, in arrival order: one
        `Autopilot.set_attitude_targets` call per round of distinct drones (the same checks, state
        and counters as one `set_attitude_target` each; a drone's second setpoint goes in the next
        round, so the last one wins as before); a round of fewer than BATCH_SETPOINTS_FROM goes
        one `set_attitude_target` at a time."""
        pending = self._pending_sp
        if not pending:
            return
        self._pending_sp = []
        many = getattr(self.autopilot, "set_attitude_targets", None)
        while pending:
            seen: set[int] = set()
            now: list[tuple[_Drone, tuple]] = []
            later: list[tuple[_Drone, tuple]] = []
            for item in pending:
                (later if item[0].i in seen else now).append(item)
                seen.add(item[0].i)
            pending = later
            if many is None or len(now) < BATCH_SETPOINTS_FROM:
                for d, v in now:
                    self._setpoint_fast(d, v)
                continue
            # v: SET_ATTITUDE_TARGET in wire order (time_boot_ms, q[4], rates[3], thrust, sys, comp, mask)
            idx = np.array([d.i for d, _v in now])
            vals = np.array([v[:9] for _d, v in now], dtype=np.float64)
            try:
                res = many(idx, self.autopilot.t_s, np.array([v[11] for _d, v in now], dtype=np.int64),
                           vals[:, 1:5], vals[:, 5:8], vals[:, 8])
            except Exception:  # one at a time instead, where an error is counted per setpoint
                log.exception("set_attitude_targets failed; applying %d setpoints one at a time", len(now))
                for d, v in now:
                    self._setpoint_fast(d, v)
                continue
            ok = res == int(MavResult.ACCEPTED)
            for (d, v), good in zip(now, ok.tolist(), strict=True):
                if good:
                    t_sp = v[0] / 1000.0
                    d.last_sp_t = t_sp
                    self._answer_ms[d.i] = int(round(t_sp * 1000))
                else:
                    d.counters["rejected_setpoints"] += 1

    def _setpoint_fast(self, d: _Drone, v: tuple) -> None:
        try:
            self._setpoint(d, v[0], v[11], v[1:5], v[5:8], v[8])
        except Exception:
            d.counters["handler_errors"] += 1
            log.exception("drone %d: error handling SET_ATTITUDE_TARGET", d.sysid)

    def _register(self, d: _Drone, addr: tuple[str, int]) -> None:
        known = addr in d.clients
        d.clients[addr] = self._rx_wall  # (the poll's wall time: a client times out after seconds)
        if not known:
            d.rebuild_dests()

    def _on_datagram(self, d: _Drone, data: bytes, addr: tuple[str, int], t_s: float) -> int:
        c = d.counters
        c["rx_datagrams"] += 1
        if self.signing_key is None and len(data) > 12 and data[0] == 253 and self._fast_setpoint(d, data, addr, t_s):
            return 1
        self._apply_setpoints()  # what came before this datagram takes effect first (e.g. before an OFFBOARD switch)
        mav = d.mav
        mav.reset_buffer()
        msgs: list[Any] = []
        try:
            m = mav.parse_char(data)
            while m is not None:
                msgs.append(m)
                m = mav.parse_char(b"")
        except Exception:  # pymavlink may raise on hostile input
            c["parse_errors"] += 1
        if mav.buf_len() > 0:  # truncated frame at the end of the datagram
            c["parse_errors"] += 1
        mav.reset_buffer()
        handled = 0
        for m in msgs:
            mid = m.get_msgId()
            if mid == M.MAVLINK_MSG_ID_BAD_DATA:
                self._count_bad(d, m)
                continue
            if mid == M.MAVLINK_MSG_ID_UNKNOWN:
                c["unknown_msgid"] += 1
                continue
            c["rx_frames"] += 1
            handled += 1
            self._register(d, addr)
            if d.tlog is not None:
                d.tlog.write(t_s, bytes(m.get_msgbuf()))
            handler = self._handlers.get(mid)
            if handler is None:
                if mid not in IGNORED:
                    c["unhandled"] += 1
                continue
            ts = getattr(m, "target_system", 0)
            tc = getattr(m, "target_component", 0)
            if (ts != 0 and ts != d.sysid) or tc not in (0, M.MAV_COMP_ID_AUTOPILOT1):
                c["wrong_target"] += 1
                continue
            try:
                handler(d, m, t_s)
            except Exception:  # one bad message must not stop the simulator
                c["handler_errors"] += 1
                log.exception("drone %d: error handling %s", d.sysid, m.get_type())
        return handled

    @staticmethod
    def _count_bad(d: _Drone, m: Any) -> None:
        reason = str(getattr(m, "reason", ""))
        c = d.counters
        if "signature" in reason:
            data = bytes(getattr(m, "data", b""))
            signed = len(data) > 2 and data[0] == 253 and data[2] & M.MAVLINK_IFLAG_SIGNED
            c["bad_signature" if signed else "unsigned_rejected"] += 1
        elif "CRC" in reason:
            c["bad_crc"] += 1
        else:
            c["parse_errors"] += 1

    def _src(self, m: Any) -> tuple[int, int]:
        return m.get_srcSystem(), m.get_srcComponent()

    def _on_command_long(self, d: _Drone, m: Any, t_s: float) -> None:
        params = (m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7)
        self._command(d, CommandRequest(m.command, params, *self._src(m), confirmation=m.confirmation), t_s)

    def _on_command_int(self, d: _Drone, m: Any, t_s: float) -> None:
        params = (m.param1, m.param2, m.param3, m.param4, float(m.x), float(m.y), m.z)
        self._command(d, CommandRequest(m.command, params, *self._src(m), frame=m.frame), t_s)

    def _command(self, d: _Drone, req: CommandRequest, t_s: float) -> None:
        now = time.monotonic()
        cached = d.acks.duplicate(req, now)
        if cached is not None:
            self._ack(d, req.command, cached, req.src_system, req.src_component, t_s)
            return
        try:
            out = commands.execute(self, d.i, t_s, req)
        except Exception as e:  # the ACK must go out whatever happens
            d.counters["handler_errors"] += 1
            log.exception("drone %d: command %d failed", d.sysid, req.command)
            out = Outcome(int(MavResult.FAILED), f"internal error: {e}")
        self._finish_command(d, req.command, out, req.src_system, req.src_component, t_s)
        d.acks.store(req, out.result, now)

    def _finish_command(self, d: _Drone, command: int, out: Outcome, src_sys: int, src_comp: int,
                        t_s: float) -> None:
        if out.result != MavResult.ACCEPTED:
            d.counters["rejected_commands"] += 1
            if out.reason:
                self._statustext(d, _SEV_WARNING, out.reason, t_s)
        self._ack(d, command, out.result, src_sys, src_comp, t_s)
        for f in out.then:
            f()

    def _ack(self, d: _Drone, command: int, result: int, src_sys: int, src_comp: int, t_s: float) -> None:
        self._emit_values(d, M.MAVLink_command_ack_message, (command, int(result), 0, 0, src_sys, src_comp), t_s)

    def _on_set_mode(self, d: _Drone, m: Any, t_s: float) -> None:
        if not m.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            out = Outcome(int(MavResult.DENIED), "SET_MODE needs MAV_MODE_FLAG_CUSTOM_MODE_ENABLED")
        else:
            main, sub = (m.custom_mode >> 16) & 0xFF, (m.custom_mode >> 24) & 0xFF
            r = self.autopilot.set_mode(d.i, main, sub)
            out = Outcome(int(r.result), r.reason)
        # PX4 answers SET_MODE with a COMMAND_ACK for MAV_CMD_DO_SET_MODE
        self._finish_command(d, M.MAV_CMD_DO_SET_MODE, out, *self._src(m), t_s)

    def _on_set_attitude_target(self, d: _Drone, m: Any, t_s: float) -> None:
        self._setpoint(d, m.time_boot_ms, m.type_mask, m.q, (m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate),
                       m.thrust)

    def _setpoint(self, d: _Drone, time_boot_ms: int, type_mask: int, q: Any, rates: Any, thrust: float) -> None:
        t_sp = time_boot_ms / 1000.0
        r = self.autopilot.set_attitude_target(d.i, t_sp, int(type_mask), tuple(q), tuple(rates), thrust)
        if r.ok:
            d.last_sp_t = t_sp
            self._answer_ms[d.i] = int(round(t_sp * 1000))
        else:
            d.counters["rejected_setpoints"] += 1

    def _on_set_position_target_local(self, d: _Drone, m: Any, t_s: float) -> None:
        ph = self.autopilot.physics
        q = ph.quat_wxyz[d.i]
        yaw = math.atan2(2.0 * (q[0] * q[3] + q[1] * q[2]), 1.0 - 2.0 * (q[2] * q[2] + q[3] * q[3]))
        tgt = ptarget.decode_local(m.coordinate_frame, m.type_mask, (m.x, m.y, m.z), (m.vx, m.vy, m.vz),
                                   (m.afx, m.afy, m.afz), m.yaw, m.yaw_rate, ph.pos_ned_m[d.i].tolist(), yaw)
        self._position_target(d, m.time_boot_ms, tgt, t_s)

    def _on_set_position_target_global(self, d: _Drone, m: Any, t_s: float) -> None:
        home_amsl = self.origin.alt_m - float(self.autopilot.home_ned_m[d.i, 2])
        tgt = ptarget.decode_global(m.coordinate_frame, m.type_mask, m.lat_int, m.lon_int, m.alt, (m.vx, m.vy, m.vz),
                                    (m.afx, m.afy, m.afz), m.yaw, m.yaw_rate, self.origin, home_amsl)
        self._position_target(d, m.time_boot_ms, tgt, t_s)

    def _position_target(self, d: _Drone, time_boot_ms: int, tgt: ptarget.Target | str, t_s: float) -> None:
        """Hand a decoded trajectory setpoint to the autopilot; a refusal (decoding or autopilot) is
        counted in both rejected_setpoints counters, with a rate-limited STATUSTEXT."""
        t_sp = time_boot_ms / 1000.0
        if isinstance(tgt, str):
            reason = tgt
            self.autopilot.rejected_setpoints[d.i] += 1
        else:
            r = self.autopilot.set_position_target(d.i, t_sp, tgt.pos, tgt.vel, tgt.acc, tgt.yaw, tgt.yaw_rate)
            if r.ok:
                d.last_sp_t = t_sp
                self._answer_ms[d.i] = int(round(t_sp * 1000))  # answers a lockstep tick as attitude setpoints do
                return
            reason = r.reason
        d.counters["rejected_setpoints"] += 1
        text = self._sp_notices.text(d.i, t_s, reason)
        if text:
            self._statustext(d, _SEV_WARNING, text, t_s)

    def _on_timesync(self, d: _Drone, m: Any, t_s: float) -> None:
        if m.tc1 == 0:  # a request: answer with our (sim) time in ns, echo ts1
            self._emit_values(d, M.MAVLink_timesync_message, (max(1, int(t_s * 1e9)), m.ts1), t_s)

    def _on_ping(self, d: _Drone, m: Any, t_s: float) -> None:
        """A PING request (target 0/0) is echoed to its sender, as PX4 does (MAVSDK sends one a second);
        a PING addressed to us is an answer to a ping we never send: ignored."""
        if m.target_system == 0 and m.target_component == 0:
            self._emit_values(d, M.MAVLink_ping_message, (m.time_usec, m.seq, *self._src(m)), t_s)

    def _on_mission(self, d: _Drone, m: Any, t_s: float) -> None:
        self.missions.handle(d.i, m, t_s)

    # ------------------------------------------------------------------ parameters

    def _on_param_request_list(self, d: _Drone, m: Any, t_s: float) -> None:
        self.param_service.request_list(d.i)

    def _on_param_request_read(self, d: _Drone, m: Any, t_s: float) -> None:
        self.param_service.request_read(d.i, m.param_index, m.param_id, t_s)

    def _on_param_set(self, d: _Drone, m: Any, t_s: float) -> None:
        name = self.param_service.set(d.i, m.param_id, payload_of(m)[:4], m.param_type, t_s)
        if name is not None and name.startswith(("SR_", "SENS_")):
            self._params_dirty = True

    def _emit_param(self, d: _Drone, index: int, t_s: float) -> None:
        if d.params.names[index] == "GF_BREACHES":
            self._sync_autopilot_counters()
        self._emit(d, d.enc.pack_raw(M.MAVLink_param_value_message, d.params.payload(index)), t_s)

    def _refresh_params(self, t_s: float, initial: bool = False) -> None:
        """Re-read SR_* rates and SENS_* stds from the parameter stores (1 Hz sim, or after a set)."""
        for d in self._drones:
            store = self.autopilot.params[d.i]
            for k, s in enumerate(STREAMS):
                self._schedule.rate_hz[d.i, k] = float(store.get(s.param, s.default_hz))
            for j, name in enumerate(STD_NAMES):
                self._std[d.i, j] = max(0.0, float(store.get(name, STD_DEFAULTS[j])))
        for i in range(self.n):
            for k in range(len(STREAMS)):
                self._schedule.recompute(i, k, t_s, initial=initial)
        self._sync_autopilot_counters()
        self._params_dirty = False
        self._last_refresh_t = t_s

    # ------------------------------------------------------------------ sending

    def _batch(self, rows: np.ndarray, t_s: float, model: SensorModel) -> StateBatch:
        many = getattr(self.autopilot, "snapshot_rows", None)
        if many is not None:  # one vectorised pass over the autopilot's arrays
            snaps = many(rows)
        else:
            snaps = [self.autopilot.snapshot(int(i)) for i in rows]
        return StateBatch(t_s, rows, snaps, model, self._std, self.origin, self.wall0_s)

    def _mark_heartbeat(self, d: _Drone, wall: float) -> None:
        d.last_hb_wall = wall
        self._last_hb_wall[d.i] = wall

    def _keepalive_heartbeat(self, d: _Drone, t_s: float, wall: float) -> bool:
        """Queue a HEARTBEAT for drone d now; True if it was queued."""
        ap = self.autopilot
        fields = getattr(ap, "heartbeat_fields", None)
        if fields is not None:
            values = heartbeat_values(*fields(d.i))
        else:
            s = ap.snapshot(d.i)
            values = heartbeat_values(int(s.custom_mode), bool(s.armed), bool(s.crashed))
        if self._emit_values(d, MSG_CLASS[M.MAVLINK_MSG_ID_HEARTBEAT], values, t_s):
            self._mark_heartbeat(d, wall)
            return True
        return False

    def _send_streams(self, t_s: float, due: np.ndarray, sensors: Mapping[str, Mapping[int, Any]]) -> int:
        """Queue the due streams' frames: per drone in stream order, as one `_emit_values` per frame would.

        The 50 Hz state streams (`ARRAY_BUILDERS`) are built and packed for all their drones at
        once (`PayloadPacker`); the other streams and the world sensors one payload at a time. Then
        every unsigned frame of the tick is made in one `frame_many` pass (signed links: `Encoder`).
        """
        rows = np.flatnonzero(due[:, STATE_COLS].any(axis=1))
        batch = self._batch(rows, t_s, self.model) if rows.size else None
        row_of = np.full(self.n, -1, dtype=np.int64)
        row_of[rows] = np.arange(rows.size)
        if batch is not None:
            self._last_pos[rows] = batch.array("pos")
        drones_all = self._drones
        chunks: list[np.ndarray] = []  # payload bytes, flat
        ent_i: list[np.ndarray] = []
        ent_k: list[np.ndarray] = []
        ent_len: list[np.ndarray] = []
        cold = due.copy()

        def add_columns(k: int, drones: np.ndarray, cols: tuple) -> None:
            packer = _PACKERS[k]
            pay, ok = packer.pack(cols, drones.size)
            if not ok.all():
                for i in drones[~ok].tolist():
                    drones_all[i].counters["encode_errors"] += 1
                drones, pay = drones[ok], pay[ok]
            chunks.append(pay.ravel())
            ent_i.append(drones)
            ent_k.append(np.full(drones.size, k))
            ent_len.append(np.full(drones.size, packer.size))
            cold[:, k] = False

        for hot in np.flatnonzero(due[:, _HOT_COLS].any(axis=0)).tolist():
            k = int(_HOT_K[hot])
            drones = np.flatnonzero(due[:, k])
            s = STREAMS[k]
            if not s.sensor:
                assert batch is not None
                cols = batch.columns(s.msg_id, ARRAY_BUILDERS[s.msg_id])
                if drones.size != rows.size:  # (else every batch row, in order)
                    sel = row_of[drones]
                    cols = tuple(c[sel] if isinstance(c, np.ndarray) else c for c in cols)
                add_columns(k, drones, cols)
                continue
            build, widths = SENSOR_ARRAY_BUILDERS[s.sensor]
            try:
                z = np.array([sensors[s.sensor][i] for i in drones.tolist()], dtype=float)
            except (ValueError, TypeError):  # ragged or not numeric: one reading at a time below
                continue
            if z.ndim != 2 or z.shape[1] not in widths:
                continue
            good = np.isfinite(z[:, :widths[0]]).all(axis=1)
            for i in drones[~good].tolist():  # a bad world reading must not stop telemetry
                drones_all[i].counters["bad_sensor"] += 1
            add_columns(k, drones[good], build(z[good], t_s, self.origin))
        cold_i: list[int] = []
        cold_k: list[int] = []
        cold_j: list[int] = []
        cold_pay: list[bytes] = []
        ii, kk = np.nonzero(cold)
        for i, k in zip(ii.tolist(), kk.tolist(), strict=True):
            s = STREAMS[k]
            if s.sensor:
                try:
                    own = self._last_pos[i]
                    items = sensor_payloads(s.sensor, sensors[s.sensor][i], t_s, self.origin,
                                            None if np.isnan(own[0]) else own)
                except Exception:  # a bad world reading must not stop telemetry
                    drones_all[i].counters["bad_sensor"] += 1
                    continue
            else:
                assert batch is not None
                vals = STATE_BUILDERS[s.msg_id](batch, int(row_of[i]))
                items = [] if vals is None else [(MSG_CLASS[s.msg_id], vals)]
            cls: Any
            for j, (cls, vals) in enumerate(items):
                try:
                    cold_pay.append(cls.unpacker.pack(*vals))
                except (struct.error, OverflowError, TypeError, ValueError):
                    drones_all[i].counters["encode_errors"] += 1
                    continue
                cold_i.append(i)
                cold_k.append(k)
                cold_j.append(j)
        if cold_pay:
            chunks.append(np.frombuffer(b"".join(cold_pay), dtype=np.uint8))
            ent_i.append(np.array(cold_i))
            ent_k.append(np.array(cold_k))
            ent_len.append(np.array([len(p) for p in cold_pay]))
        if not ent_i:
            return 0
        e_i, e_k, e_len = (np.concatenate(a) for a in (ent_i, ent_k, ent_len))
        e_j = np.zeros(e_len.size, dtype=np.int64)  # frame j of one stream (an obstacle sensor gives several)
        if cold_j:
            e_j[e_len.size - len(cold_j):] = cold_j
        e_off = np.zeros(e_len.size, dtype=np.int64)
        np.cumsum(e_len[:-1], out=e_off[1:])
        order = np.lexsort((e_j, e_k, e_i))  # per drone, in stream order: the frames' sequence numbers
        e_i, e_k, e_off, e_len = e_i[order], e_k[order], e_off[order], e_len[order]
        payload = np.concatenate(chunks) if len(chunks) > 1 else chunks[0]
        bounds = np.flatnonzero(np.diff(e_i)) + 1
        starts = np.concatenate(([0], bounds)).tolist()
        ends = np.concatenate((bounds, [e_i.size])).tolist()
        drones_sent = [self._drones[i] for i in e_i[starts].tolist()]
        # every stream's frames are of its own message class (a sensor's too: sensor_payloads)
        blocks: list[list[bytes]] = []
        if self.signing_key is None:
            seq = np.array([d.mav.seq for d in drones_sent], dtype=np.uint8)
            link = np.repeat(np.arange(len(drones_sent)), np.subtract(ends, starts))
            tlogs = [d.tlog for d in drones_sent]
            stamps = None if all(tl is None for tl in tlogs) else np.frombuffer(stamp_many(tlogs, t_s), dtype=np.uint8)
            buf, off, logged = frame_many(payload, e_off, e_len, _STREAM_MSG_ID[e_k], _STREAM_CRC_EXTRA[e_k], link,
                                          seq, [d.sysid for d in drones_sent],
                                          np.full(len(drones_sent), M.MAV_COMP_ID_AUTOPILOT1), stamps)
            raw = buf.tobytes()
            rec = logged.tobytes() if logged is not None else b""
            offs = off.tolist()
            limit = self.max_datagram_bytes
            for d, a, b, s_next in zip(drones_sent, starts, ends, seq.tolist(), strict=True):
                d.mav.seq = s_next
                lo, hi = offs[a], offs[b]
                if 0 < limit and hi - lo <= limit:  # the tick's frames fit one datagram: one chunk
                    blocks.append([raw[lo:hi]])
                else:
                    blocks.append([raw[offs[e]:offs[e + 1]] for e in range(a, b)])
                if d.tlog is not None:
                    d.tlog.write_records(rec[lo + 8 * a:hi + 8 * b], b - a)
        else:  # signed links: Encoder frames (and signs) one at a time, in the same order
            flat = payload.tobytes()
            ol = list(zip(e_off.tolist(), e_len.tolist(), [MSG_CLASS[STREAMS[k].msg_id] for k in e_k.tolist()],
                          strict=True))
            for d, a, b in zip(drones_sent, starts, ends, strict=True):
                blocks.append([d.enc.pack_raw(c, flat[o:o + n]) for o, n, c in ol[a:b]])
                if d.tlog is not None:
                    d.tlog.write_many(t_s, blocks[-1])
        wall = time.monotonic()
        hb_sent = np.zeros(self.n, dtype=bool)
        hb_sent[e_i[e_k == 0]] = True
        for d, chunk, a, b in zip(drones_sent, blocks, starts, ends, strict=True):
            if not d.out:
                self._dirty.append(d)
            d.out.extend(chunk)
            d.out_frames += b - a
            d.tick_frames = chunk
            d.tick_n = b - a
            d.tick_t = t_s
            if hb_sent[d.i]:
                self._mark_heartbeat(d, wall)
        return int(e_i.size)

    def resend_tick(self, t_s: float) -> int:
        """Send again, to every current client, the frames of each drone's last telemetry tick if
        it was at sim time t_s (the held clock's repeat): the same bytes, so no noise is drawn and
        nothing goes to the tlogs twice. Returns the number of frames queued."""
        if self._closed:
            return 0
        n = 0
        for d in self._drones:
            if d.tick_frames and abs(d.tick_t - t_s) < 1e-9:
                if not d.out:
                    self._dirty.append(d)
                d.out.extend(d.tick_frames)
                d.out_frames += d.tick_n
                n += d.tick_n
        self._flush_all()
        return n

    def _pop_events(self, t_s: float) -> int:
        events = getattr(self.autopilot, "events", None)
        n = 0
        while events:
            try:
                i, sev, text = events.popleft()
            except (IndexError, ValueError, TypeError):
                break
            if isinstance(i, (int, np.integer)) and 0 <= i < self.n:
                d = self._drones[int(i)]
                n += self._statustext(d, int(sev) & 0xFF, str(text), t_s)
                if int(sev) <= _SEV_CRITICAL:  # a crash: the heartbeat's EMERGENCY goes out with it, not ~1 s later
                    n += self._keepalive_heartbeat(d, t_s, time.monotonic())
        return n

    def _statustext(self, d: _Drone, severity: int, text: str, t_s: float) -> int:
        """STATUSTEXT, chunked (id/chunk_seq) when longer than 50 bytes; returns frames queued."""
        raw = text.encode("ascii", errors="replace")
        if len(raw) <= 50:
            return int(self._emit_values(d, M.MAVLink_statustext_message, (severity, raw, 0, 0), t_s))
        d.statustext_id = d.statustext_id % 65535 + 1
        chunks = [raw[k : k + 50] for k in range(0, len(raw), 50)]
        if len(chunks[-1]) == 50:
            chunks.append(b"")  # a terminating empty chunk
        n = 0
        for seq, chunk in enumerate(chunks[:256]):
            n += self._emit_values(d, M.MAVLink_statustext_message, (severity, chunk, d.statustext_id, seq), t_s)
        return n

    def send_named_float(self, name: str, value: float, t_s: float) -> None:
        """NAMED_VALUE_FLOAT from every drone (e.g. "RTF", the achieved real-time factor)."""
        raw = name.encode("ascii", errors="replace")[:10]
        for d in self._drones:
            self._emit_values(d, M.MAVLink_named_value_float_message, (time_boot_ms(t_s), float(value),
                                                                       raw), t_s)

    def send_debug_vect(self, i: int, name: str, xyz: np.ndarray, t_s: float) -> None:
        """DEBUG_VECT from drone i (e.g. "ESO_D", the ESO's disturbance estimate, N m body FRD)."""
        raw = name.encode("ascii", errors="replace")[:10]
        x, y, z = (float(v) for v in xyz)
        self._emit_values(self._drones[i], M.MAVLink_debug_vect_message, (int(t_s * 1e6), x, y, z, raw), t_s)

    def _emit_values(self, d: _Drone, cls: Any, values: tuple, t_s: float) -> bool:
        try:
            frame = d.enc.pack(cls, values)
        except (struct.error, OverflowError, TypeError, ValueError):
            d.counters["encode_errors"] += 1
            return False
        self._emit(d, frame, t_s)
        return True

    def _emit(self, d: _Drone, frame: bytes, t_s: float) -> None:
        if not d.out:
            self._dirty.append(d)
        d.out.append(frame)
        d.out_frames += 1
        if d.tlog is not None:
            d.tlog.write(t_s, frame)

    def _flush_all(self) -> None:
        dirty = self._dirty
        if not dirty:
            return
        self._dirty = []
        for d in dirty:
            if d.out:
                self._flush(d)

    def _flush(self, d: _Drone) -> None:
        out = d.out
        if not out:
            return
        d.out = []
        d.counters["tx_frames"] += d.out_frames
        d.out_frames = 0
        d.counters["tx_errors"] += send_datagrams(d.sock, d.dests, pack_datagrams(out, self.max_datagram_bytes))

    def _maintain(self, wall: float) -> None:
        """Once a second (wall): drop silent clients, flush tlogs."""
        if wall - self._last_maint_wall < 1.0:
            return
        self._last_maint_wall = wall
        for d in self._drones:
            if drop_silent_clients(d.clients, wall, self.client_timeout_s):
                d.rebuild_dests()
            if d.tlog is not None:
                d.tlog.flush()


def _allow_unsigned(mav: Any, msg_id: int) -> bool:
    """pymavlink allow_unsigned_callback: only harmless requests pass without a valid signature."""
    return msg_id in ALLOW_UNSIGNED
