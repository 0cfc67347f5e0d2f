"""A companion computer's MAVLink link to its own drone (pymavlink over UDP).

Keeps a timestamped vehicle state from telemetry (sim time from time_boot_ms), decodes the world
sensor messages into Observation.sensors, sends SET_ATTITUDE_TARGET and commands with acks.
World NED, body FRD, quaternions wxyz body->world.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from simulator.mavlink.framing import Encoder, FrameFilter, reset_parse_buffer  # pure MAVLink framing
from swarm_wire.codec import sender_status
from swarm_wire.mavlink_udp import MavlinkUdp

EARTH_RADIUS_M = 6378137.0  # same flat-earth model as the simulator's GLOBAL_POSITION_INT
MAV_COMP_ID_ONBOARD_COMPUTER = 191
PX4_MAIN_OFFBOARD, PX4_MAIN_AUTO, PX4_SUB_LOITER = 6, 4, 3
# what the controllers need, and how often (Hz)
CONTROL_STREAMS = {
    mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED: None,  # = control rate
    mavlink2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: None,
    mavlink2.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    # on the ground or not, on sim time, for the status the companion puts on the bus
    mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0,
    mavlink2.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
}
QUIET_RATE_HZ = 4.0
QUIET_STREAMS = (  # telemetry a companion does not use: slowed (not stopped: a stock GCS may show it)
    mavlink2.MAVLINK_MSG_ID_ATTITUDE, mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    mavlink2.MAVLINK_MSG_ID_HIGHRES_IMU, mavlink2.MAVLINK_MSG_ID_GPS_RAW_INT, mavlink2.MAVLINK_MSG_ID_VFR_HUD,
    mavlink2.MAVLINK_MSG_ID_ALTITUDE,
)


_LPN_ID = mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED
_AQ_ID = mavlink2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
_FT_ID = mavlink2.MAVLINK_MSG_ID_FOLLOW_TARGET
# what `VehicleLink._handle` reads; every other message (ATTITUDE, HIGHRES_IMU, ... for a stock GCS)
# is skipped unparsed
HANDLED_MSG_IDS = frozenset((
    _LPN_ID, _AQ_ID, _FT_ID, mavlink2.MAVLINK_MSG_ID_HEARTBEAT, mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
    mavlink2.MAVLINK_MSG_ID_HOME_POSITION, mavlink2.MAVLINK_MSG_ID_COMMAND_ACK, mavlink2.MAVLINK_MSG_ID_PARAM_VALUE,
    mavlink2.MAVLINK_MSG_ID_STATUSTEXT, mavlink2.MAVLINK_MSG_ID_LANDING_TARGET,
    mavlink2.MAVLINK_MSG_ID_OBSTACLE_DISTANCE_3D))
# the messages that arrive every control tick (and the leader sensor): decoded with struct, as pymavlink
# was a third of a host's CPU
_TELEMETRY_FILTER = FrameFilter((mavlink2.MAVLink_local_position_ned_message,
                                 mavlink2.MAVLink_attitude_quaternion_message,
                                 mavlink2.MAVLink_follow_target_message),
                                ignore=frozenset(mavlink2.mavlink_map) - HANDLED_MSG_IDS)
_SAT = mavlink2.MAVLink_set_attitude_target_message
_SPT = mavlink2.MAVLink_set_position_target_local_ned_message


class LinkTimeout(RuntimeError):
    """The drone did not answer in time; the message says which drone, where, and what to check."""


@dataclass
class VehicleState:
    t_s: float = -1.0  # sim time of the latest LOCAL_POSITION_NED
    pos_ned_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    vel_ned_mps: np.ndarray = field(default_factory=lambda: np.zeros(3))
    quat_wxyz: np.ndarray = field(default_factory=lambda: np.array([1.0, 0, 0, 0]))
    omega_body_radps: np.ndarray = field(default_factory=lambda: np.zeros(3))
    armed: bool = False
    custom_mode: int = 0
    landed_state: int = 0  # MAV_LANDED_STATE from EXTENDED_SYS_STATE
    system_status: int = 0  # MAV_STATE from HEARTBEAT (EMERGENCY: the drone crashed)
    heartbeat_wall_s: float = 0.0
    origin_lat_deg: float | None = None
    origin_lon_deg: float | None = None
    origin_alt_m: float = 0.0
    sensors: dict[str, np.ndarray] = field(default_factory=dict)
    sensor_t_s: dict[str, float] = field(default_factory=dict)

    @property
    def main_mode(self) -> int:
        return (self.custom_mode >> 16) & 0xFF

    @property
    def sub_mode(self) -> int:
        return (self.custom_mode >> 24) & 0xFF

    @property
    def offboard(self) -> bool:
        return self.main_mode == PX4_MAIN_OFFBOARD

    @property
    def bus_status(self) -> int:
        """Flying / landed / crashed, as this drone announces itself on the neighbour bus."""
        return sender_status(self.system_status == mavlink2.MAV_STATE_EMERGENCY,
                             self.landed_state == mavlink2.MAV_LANDED_STATE_ON_GROUND)


class VehicleLink(MavlinkUdp):
    """One drone's MAVLink connection from its companion (sysid = drone's, compid 191)."""

    def __init__(self, drone_id: int, host: str = "127.0.0.1", base_port: int = 14540,
                 signing_key: bytes | None = None) -> None:
        super().__init__(drone_id, base_port, host, drone_id + 1, MAV_COMP_ID_ONBOARD_COMPUTER,
                         mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, signing_key)
        self.encoder = Encoder(self.mav)  # shares pymavlink's sequence numbers (and signing, if set up)
        self.state = VehicleState()
        self.rx_parse_errors = 0  # corrupt or truncated datagrams (dropped)
        self._fast_rx = signing_key is None  # a signed link leaves every frame to pymavlink's signature check
        self.acks: dict[int, int] = {}
        self.params: dict[str, float] = {}
        self.statustext: list[str] = []
        self._obstacles: dict[int, tuple[float, np.ndarray]] = {}

    # ---- receiving -----------------------------------------------------------------------
    def poll(self) -> int:
        """Drain every pending datagram; returns how many messages were handled.

        Unsigned LOCAL_POSITION_NED, ATTITUDE_QUATERNION and FOLLOW_TARGET frames are decoded with
        struct (`FrameFilter`), the rest (and every frame of a signed link) by pymavlink, in the
        order they were sent.
        """
        n = 0
        sock = self.conn.port
        sysid = self.sysid
        s = self.state
        while True:
            try:
                data = sock.recv(65535)
            except BlockingIOError:
                break
            except OSError:  # e.g. ECONNREFUSED from an ICMP port-unreachable: nothing to read
                break
            if not data:
                break
            for item in _TELEMETRY_FILTER.split(data) if self._fast_rx else (data,):
                if isinstance(item, bytes):
                    n += self._parse_with_pymavlink(item)
                    continue
                msg_id, src_sys, src_comp, v = item
                if src_sys != sysid or src_comp != 1:
                    continue
                n += 1
                if msg_id == _LPN_ID:
                    s.t_s = v[0] / 1000.0
                    s.pos_ned_m = np.array(v[1:4])
                    s.vel_ned_mps = np.array(v[4:7])
                elif msg_id == _AQ_ID:
                    s.quat_wxyz = np.array(v[1:5])
                    s.omega_body_radps = np.array(v[5:8])
                else:  # FOLLOW_TARGET: timestamp, custom_state, lat, lon, alt, vel[3], acc[3], ...
                    self._follow_target(v[2], v[3], v[4], v[5:8], v[8:11], v[0])
        self.heartbeat_if_due()
        return n

    def _parse_with_pymavlink(self, data: bytes) -> int:
        """Frames the fast path leaves (and a signed link's): pymavlink, one datagram on its own."""
        mav = self.mav
        try:
            msgs = mav.parse_buffer(data) or []
        except Exception:  # a corrupt datagram must not stop the companion
            msgs = [None]
        if mav.buf_len() > 0:  # a truncated frame: counted, never glued to the next datagram
            self.rx_parse_errors += 1
            reset_parse_buffer(mav)
        n = 0
        for msg in msgs:
            if msg is None or msg.get_type() == "BAD_DATA":
                self.rx_parse_errors += 1
                continue
            n += 1
            self._handle(msg)
        return n

    def _handle(self, msg) -> None:
        if msg.get_srcSystem() != self.sysid or msg.get_srcComponent() != 1:
            return
        t = msg.get_type()
        s = self.state
        if t == "LOCAL_POSITION_NED":
            s.t_s = msg.time_boot_ms / 1000.0
            s.pos_ned_m = np.array([msg.x, msg.y, msg.z])
            s.vel_ned_mps = np.array([msg.vx, msg.vy, msg.vz])
        elif t == "ATTITUDE_QUATERNION":
            s.quat_wxyz = np.array([msg.q1, msg.q2, msg.q3, msg.q4])
            s.omega_body_radps = np.array([msg.rollspeed, msg.pitchspeed, msg.yawspeed])
        elif t == "HEARTBEAT":
            s.armed = bool(msg.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)
            s.custom_mode = msg.custom_mode
            s.system_status = msg.system_status
            s.heartbeat_wall_s = time.monotonic()
        elif t == "EXTENDED_SYS_STATE":
            s.landed_state = msg.landed_state
        elif t == "HOME_POSITION":
            lat0 = msg.latitude / 1e7 - math.degrees(msg.x / EARTH_RADIUS_M)
            s.origin_lat_deg = lat0
            s.origin_lon_deg = msg.longitude / 1e7 - math.degrees(
                msg.y / (EARTH_RADIUS_M * math.cos(math.radians(lat0))))
            s.origin_alt_m = msg.altitude / 1000.0 + msg.z
        elif t == "COMMAND_ACK":
            self.acks[msg.command] = msg.result
        elif t == "PARAM_VALUE":
            self.params[msg.param_id] = msg.param_value
        elif t == "STATUSTEXT":
            self.statustext.append(msg.text)
            del self.statustext[:-50]
        elif t == "FOLLOW_TARGET":  # only from a signed link (else the fast path in poll)
            self._follow_target(msg.lat, msg.lon, msg.alt, msg.vel, msg.acc, msg.timestamp)
        elif t == "LANDING_TARGET":
            ring = [msg.x, msg.y, msg.z, *msg.q, msg.size_x, msg.target_num]
            self._sensor("next_ring", np.array(ring, dtype=float), msg.time_usec / 1e6)
        elif t == "OBSTACLE_DISTANCE_3D":
            self._obstacles[msg.obstacle_id] = (msg.time_boot_ms / 1000.0, np.array([msg.x, msg.y, msg.z]))

    def _sensor(self, kind: str, value: np.ndarray, t_s: float) -> None:
        if np.all(np.isfinite(value)):
            self.state.sensors[kind] = value
            self.state.sensor_t_s[kind] = t_s

    def _follow_target(self, lat_e7: int, lon_e7: int, alt_m: float, vel: tuple, acc: tuple,
                       timestamp_ms: int) -> None:
        """The leader sensor z_i = [q, p, u] in NED from FOLLOW_TARGET (needs HOME_POSITION first)."""
        s = self.state
        if s.origin_lat_deg is None or s.origin_lon_deg is None:  # (HOME_POSITION sets both)
            return
        north = math.radians(lat_e7 / 1e7 - s.origin_lat_deg) * EARTH_RADIUS_M
        east = math.radians(lon_e7 / 1e7 - s.origin_lon_deg) * EARTH_RADIUS_M * math.cos(
            math.radians(s.origin_lat_deg))
        down = s.origin_alt_m - alt_m
        z = np.array([north, east, down, *vel, *acc], dtype=float)
        self._sensor("leader", z, timestamp_ms / 1000.0)

    def sensors_at(self, t_s: float, max_age_s: float = 0.25) -> dict[str, np.ndarray]:
        """World sensor readings no older than max_age_s at sim time t_s."""
        out = {k: v for k, v in self.state.sensors.items() if t_s - self.state.sensor_t_s.get(k, -1e9) <= max_age_s}
        obs = [p for (ts, p) in self._obstacles.values() if t_s - ts <= max_age_s]
        if obs:
            out["obstacles"] = np.array(obs)
        return out

    # ---- sending -------------------------------------------------------------------------
    def send_attitude_target(self, t_s: float, q_wxyz: np.ndarray, thrust_01: float, rates_body_radps: np.ndarray,
                             type_mask: int) -> None:
        """SET_ATTITUDE_TARGET stamped with sim time t_s (the lockstep barrier matches it to its tick)."""
        # wire order: time_boot_ms, q[4], body roll/pitch/yaw rate, thrust, target system/component, type_mask
        self.conn.write(self.encoder.pack(_SAT, (int(round(t_s * 1000)), *q_wxyz.tolist(), *rates_body_radps.tolist(),
                                                 float(thrust_01), self.sysid, 1, int(type_mask))))

    def send_position_target(self, t_s: float, cmd) -> None:  # fleet.agent.TrajectoryCommand
        """SET_POSITION_TARGET_LOCAL_NED (MAV_FRAME_LOCAL_NED) stamped with sim time t_s; ignored fields
        (NaN in cmd, their type_mask bit set) go as 0 (PX4 reads the bit, not the value)."""
        v = np.concatenate([cmd.pos_ned_m, cmd.vel_ned_mps, cmd.acc_ned_mps2, (cmd.yaw_rad, cmd.yaw_rate_radps)])
        v = np.where(np.isnan(v), 0.0, v).tolist()
        # wire order: time_boot_ms, x y z, vx vy vz, afx afy afz, yaw, yaw_rate, type_mask, target sys/comp, frame
        self.conn.write(self.encoder.pack(_SPT, (int(round(t_s * 1000)), *v, int(cmd.type_mask), self.sysid, 1,
                                                 mavlink2.MAV_FRAME_LOCAL_NED)))

    def send_command(self, t_s: float, cmd) -> None:  # AttitudeCommand | TrajectoryCommand
        """The agent's latest command as its message (SET_ATTITUDE_TARGET or SET_POSITION_TARGET_LOCAL_NED)."""
        if cmd.kind == "att":
            self.send_attitude_target(t_s, cmd.q_wxyz, cmd.thrust_01, cmd.rates_body_radps, cmd.type_mask)
        else:
            self.send_position_target(t_s, cmd)

    def set_message_interval(self, msg_id: int, rate_hz: float | None) -> None:
        interval = -1 if rate_hz is None or rate_hz <= 0 else int(1e6 / rate_hz)
        self.mav.command_long_send(self.sysid, 1, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                   msg_id, interval, 0, 0, 0, 0, 0)

    def command(self, cmd: int, *params: float, timeout_s: float = 2.0, retries: int = 3) -> int:
        """COMMAND_LONG with retransmission; returns MAV_RESULT or raises LinkTimeout."""
        p = list(params) + [0.0] * (7 - len(params))
        for attempt in range(retries):
            self.acks.pop(cmd, None)
            self.mav.command_long_send(self.sysid, 1, cmd, attempt, *p)
            deadline = time.monotonic() + timeout_s / retries
            while time.monotonic() < deadline:
                self.wait_readable(0.02)
                self.poll()
                if cmd in self.acks:
                    return self.acks[cmd]
        raise LinkTimeout(f"drone {self.drone_id}: no COMMAND_ACK for command {cmd} from udp {self.address} "
                          f"after {timeout_s:g} s")

    def set_mode_px4(self, main: int, sub: int = 0, timeout_s: float = 2.0) -> int:
        return self.command(mavlink2.MAV_CMD_DO_SET_MODE, mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub,
                            timeout_s=timeout_s)

    def get_param(self, name: str, timeout_s: float = 3.0) -> float:
        deadline = time.monotonic() + timeout_s
        self.params.pop(name, None)
        next_send = 0.0
        while time.monotonic() < deadline:
            if time.monotonic() >= next_send:
                self.mav.param_request_read_send(self.sysid, 1, name.encode(), -1)
                next_send = time.monotonic() + 0.5
            self.wait_readable(0.02)
            self.poll()
            if name in self.params:
                return self.params[name]
        raise LinkTimeout(f"drone {self.drone_id}: no PARAM_VALUE for {name} from udp {self.address} "
                          f"after {timeout_s:g} s - is `sitl run` running?")

    def connect(self, control_rate_hz: float, timeout_s: float = 10.0) -> None:
        """Wait for the drone's heartbeat and ask for the telemetry the controllers need."""
        deadline = time.monotonic() + timeout_s
        while self.state.heartbeat_wall_s == 0.0:
            if time.monotonic() > deadline:
                raise LinkTimeout(f"no heartbeat from drone {self.drone_id} on udp {self.address} after "
                                  f"{timeout_s:g} s - is `sitl run` running with enough drones on that base port?")
            self.send_heartbeat()  # any datagram makes the endpoint add us as a client
            self.wait_readable(0.2)
            self.poll()
        for msg_id, rate in CONTROL_STREAMS.items():
            self.set_message_interval(msg_id, control_rate_hz if rate is None else rate)
        for msg_id in QUIET_STREAMS:
            self.set_message_interval(msg_id, QUIET_RATE_HZ)
        self.mav.command_long_send(self.sysid, 1, mavlink2.MAV_CMD_REQUEST_MESSAGE, 0,
                                   mavlink2.MAVLINK_MSG_ID_HOME_POSITION, 0, 0, 0, 0, 0, 0)
