"""GCS MAVLink links: one pymavlink UDP connection per selected drone (sysid 255, compid 190).

Drone i listens on UDP `base_port + i` and has MAVLink system id `i + 1`. The endpoint adds any
address that sends it a datagram as a telemetry client, so every link sends a heartbeat first and
then once a second. `LinkSet` polls all links with one select() so waits are concurrent.
"""

from __future__ import annotations

import select
import struct
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from swarm_wire.mavlink_udp import MavlinkUdp

M = mavlink2
GCS_SYSID = 255
GCS_COMPID = M.MAV_COMP_ID_MISSIONPLANNER  # 190
DEFAULT_HOST = "127.0.0.1"
_INT_PARAM_TYPES = {
    M.MAV_PARAM_TYPE_UINT8: "<B", M.MAV_PARAM_TYPE_INT8: "<b", M.MAV_PARAM_TYPE_UINT16: "<H",
    M.MAV_PARAM_TYPE_INT16: "<h", M.MAV_PARAM_TYPE_UINT32: "<I", M.MAV_PARAM_TYPE_INT32: "<i",
}


class GcsError(RuntimeError):
    """A user-facing failure (no heartbeat, bad arguments); the message says what to check."""


def decode_param_value(value: float, param_type: int) -> float:
    """PARAM_VALUE.param_value as a number: int types carry int bytes in the float (PX4 style)."""
    fmt = _INT_PARAM_TYPES.get(param_type)
    if fmt is None:
        return float(value)
    raw = struct.pack("<f", value)
    return float(struct.unpack(fmt, raw[: struct.calcsize(fmt)])[0])


def encode_param_value(value: float, param_type: int) -> float:
    """The float to put in PARAM_SET.param_value for `value` of `param_type` (int bytes for ints)."""
    fmt = _INT_PARAM_TYPES.get(param_type)
    if fmt is None:
        return float(value)
    raw = struct.pack(fmt, int(round(value))).ljust(4, b"\x00")
    return struct.unpack("<f", raw)[0]


@dataclass
class DroneState:
    """What the GCS knows about one drone from its telemetry (NED metres, m/s)."""

    heartbeat_wall_s: float = 0.0
    custom_mode: int = 0
    base_mode: int = 0
    system_status: int = 0
    pos_ned_m: tuple[float, float, float] | None = None
    vel_ned_mps: tuple[float, float, float] | None = None
    battery_pct: float | None = None
    landed_state: int | None = None
    last_rx_wall_s: float = 0.0  # monotonic wall time of the last message from this drone (any type)
    home: tuple[float, float, float] | None = None  # HOME_POSITION: lat deg, lon deg, AMSL m
    mission_seq: int | None = None  # MISSION_CURRENT.seq / .total (total 0: no mission)
    mission_total: int | None = None
    # the setpoint echoes: POSITION_TARGET_LOCAL_NED (wall time, type_mask), ATTITUDE_TARGET wall time
    pos_target: tuple[float, int] | None = None
    att_target_wall_s: float = 0.0

    @property
    def armed(self) -> bool:
        return bool(self.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)


@dataclass
class DroneLink(MavlinkUdp):
    """One drone's MAVLink connection from the GCS."""

    drone_id: int
    base_port: int
    host: str = DEFAULT_HOST
    signing_key: bytes | None = None
    state: DroneState = field(default_factory=DroneState)
    statustext: list[tuple[float, str]] = field(default_factory=list)  # (wall time, text)
    # (wall time, severity, text) of STATUSTEXTs of severity CRITICAL or worse (e.g. a crash report)
    alerts: list[tuple[float, int, str]] = field(default_factory=list)
    handlers: list[Callable[[DroneLink, mavlink2.MAVLink_message], None]] = field(default_factory=list)

    def __post_init__(self) -> None:
        MavlinkUdp.__init__(self, self.drone_id, self.base_port, self.host, GCS_SYSID, GCS_COMPID, M.MAV_TYPE_GCS,
                            self.signing_key)
        self._chunks: dict[int, dict[int, str]] = {}

    def poll(self) -> int:
        """Drain pending messages from this drone; heartbeat the endpoint once a second."""
        n = 0
        while True:
            try:
                msg = self.conn.recv_match(blocking=False)
            except Exception:  # ICMP errors or a corrupt datagram: keep going
                break
            if msg is None:
                break
            n += 1
            self._handle(msg)
        self.heartbeat_if_due()
        return n

    def _handle(self, msg: mavlink2.MAVLink_message) -> None:
        if msg.get_srcSystem() != self.sysid or msg.get_srcComponent() != M.MAV_COMP_ID_AUTOPILOT1:
            return
        t = msg.get_type()
        s = self.state
        s.last_rx_wall_s = time.monotonic()
        if t == "HEARTBEAT":
            s.heartbeat_wall_s = s.last_rx_wall_s
            s.custom_mode, s.base_mode, s.system_status = msg.custom_mode, msg.base_mode, msg.system_status
        elif t == "LOCAL_POSITION_NED":
            s.pos_ned_m = (msg.x, msg.y, msg.z)
            s.vel_ned_mps = (msg.vx, msg.vy, msg.vz)
        elif t == "SYS_STATUS":
            if msg.battery_remaining >= 0:
                s.battery_pct = float(msg.battery_remaining)
        elif t == "BATTERY_STATUS":
            if msg.battery_remaining >= 0 and s.battery_pct is None:
                s.battery_pct = float(msg.battery_remaining)
        elif t == "EXTENDED_SYS_STATE":
            s.landed_state = msg.landed_state
        elif t == "STATUSTEXT":
            self._statustext(msg)
        elif t == "HOME_POSITION":
            s.home = (msg.latitude / 1e7, msg.longitude / 1e7, msg.altitude / 1000.0)
        elif t == "MISSION_CURRENT":
            total = int(getattr(msg, "total", 0))
            s.mission_seq, s.mission_total = int(msg.seq), 0 if total == 65535 else total  # PX4: 65535 = none
        elif t == "POSITION_TARGET_LOCAL_NED":
            s.pos_target = (s.last_rx_wall_s, int(msg.type_mask))
        elif t == "ATTITUDE_TARGET":
            s.att_target_wall_s = s.last_rx_wall_s
        for h in self.handlers:
            h(self, msg)

    def _statustext(self, msg: mavlink2.MAVLink_message) -> None:
        """Keep complete texts; chunked ones (id != 0) are joined until a chunk shorter than 50."""
        text = msg.text.split("\x00", 1)[0]
        sid = getattr(msg, "id", 0)
        if sid:
            parts = self._chunks.setdefault(sid, {})
            parts[getattr(msg, "chunk_seq", 0)] = text
            if len(text) >= 50:
                return
            text = "".join(parts[k] for k in sorted(parts))
            del self._chunks[sid]
        now = time.monotonic()
        self.statustext.append((now, text))
        del self.statustext[:-50]
        severity = getattr(msg, "severity", M.MAV_SEVERITY_INFO)
        if severity <= M.MAV_SEVERITY_CRITICAL:
            self.alerts.append((now, int(severity), text))
            del self.alerts[:-20]


class LinkSet:
    """The links of the selected drones, polled together."""

    def __init__(self, ids: Iterable[int], base_port: int, host: str = DEFAULT_HOST,
                 signing_key: bytes | None = None) -> None:
        self.links: dict[int, DroneLink] = {i: DroneLink(i, base_port, host, signing_key) for i in ids}

    def __iter__(self):
        return iter(self.links.values())

    def __len__(self) -> int:
        return len(self.links)

    def poll(self, wait_s: float = 0.02) -> None:
        """Wait up to wait_s for any datagram, then drain every link."""
        fds = [ln.fileno() for ln in self]
        try:
            select.select(fds, [], [], wait_s)
        except (OSError, ValueError):
            time.sleep(wait_s)
        for ln in self:
            ln.poll()

    def subset(self, ids: Iterable[int]) -> LinkSet:
        """A LinkSet sharing these links (closing it closes them)."""
        out = LinkSet((), 0)
        out.links = {i: self.links[i] for i in ids}
        return out

    def wait_heartbeats(self, timeout_s: float) -> list[int]:
        """Heartbeat every link and wait for each drone's heartbeat; returns the ids still silent."""
        for ln in self:
            ln.send_heartbeat()
        deadline = time.monotonic() + timeout_s
        next_hb = time.monotonic() + 0.25
        while any(ln.state.heartbeat_wall_s == 0.0 for ln in self):
            now = time.monotonic()
            if now > deadline:
                break
            if now >= next_hb:  # re-announce quickly while waiting (first datagrams may be lost)
                for ln in self:
                    if ln.state.heartbeat_wall_s == 0.0:
                        ln.send_heartbeat()
                next_hb = now + 0.25
            self.poll(0.05)
        return [ln.drone_id for ln in self if ln.state.heartbeat_wall_s == 0.0]

    def heartbeat_error(self, drone_id: int, timeout_s: float) -> str:
        ln = self.links[drone_id]
        hint = "" if ln.signing_key else ", and without MAVLink signing (else give --signing-key)"
        return (f"no heartbeat from drone {drone_id} on udp {ln.address} after {timeout_s:g} s"
                f" - is `sitl run` running there (with enough --drones on that --base-port{hint})?")

    def wait_until(self, cond: Callable[[], bool], timeout_s: float) -> bool:
        """Poll until cond() is true or timeout_s passes; returns cond()."""
        deadline = time.monotonic() + timeout_s
        while not cond() and time.monotonic() < deadline:
            self.poll(0.02)
        return cond()

    def close(self) -> None:
        for ln in self:
            ln.close()

    def __enter__(self) -> LinkSet:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
