"""MAVLink endpoint tests over real loopback UDP against a fake autopilot, with pymavlink clients.

Ports: SWARM_TEST_PORT_BASE (default 24000 + (pid % 500) * 20); each test uses base..base+3.
Fuzz size: SWARM_FUZZ_FRAMES (default 20000).
"""

from __future__ import annotations

import math
import os
import random
import socket
import struct
import time
from collections import deque
from collections.abc import Callable, Iterator

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as M

from simulator.autopilot import modes
from simulator.autopilot.api import (
    ACCEPTED,
    CommandResult,
    LandedState,
    VehicleSnapshot,
    denied,
)
from simulator.autopilot.params import ParamDef, ParamStore
from simulator.mavlink import PARAM_DEFS, MavlinkEndpoints
from simulator.mavlink.params_protocol import COUNTER_PARAMS
from simulator.sensors.noise import SensorModel

PORT_BASE = int(os.environ.get("SWARM_TEST_PORT_BASE", 12000 + (os.getpid() % 400) * 20))
FUZZ_FRAMES = int(os.environ.get("SWARM_FUZZ_FRAMES", "20000"))
KEY = bytes(range(32))

EXTRA_DEFS = [
    ParamDef("MPC_TKO_ALT", 2.5, 0.5, 100.0),
    ParamDef("ATT_CTRL", 0, 0, 2, is_int=True),
    ParamDef("COM_OF_LOSS_T", 1.0, 0.1, 60.0),
]


class FakeAutopilot:
    """Implements the Autopilot API the adapter uses; records calls."""

    def __init__(self, n: int) -> None:
        self.n = n
        self.params = [ParamStore([*PARAM_DEFS, *EXTRA_DEFS]) for _ in range(n)]
        self.events: deque[tuple[int, int, str]] = deque()
        self.armed = [False] * n
        self.mode = [modes.FlightMode.POSCTL] * n
        self.prearm_ok = [True] * n
        self.calls: list[tuple] = []
        self.takeoff_alt: list[float | None] = [None] * n
        self.setpoints: list[tuple] = []
        self.rejected_sp = 0
        self.t_s = 0.0

    def arm(self, i: int, force: bool = False) -> CommandResult:
        self.calls.append(("arm", i, force))
        if not self.prearm_ok[i] and not force:
            return denied("prearm checks failed")
        self.armed[i] = True
        return ACCEPTED

    def disarm(self, i: int, force: bool = False) -> CommandResult:
        self.calls.append(("disarm", i, force))
        self.armed[i] = False
        return ACCEPTED

    def set_mode(self, i: int, main: int, sub: int) -> CommandResult:
        self.calls.append(("set_mode", i, main, sub))
        m = modes.decode(main, sub)
        if m is None:
            return denied(f"mode {main}/{sub} not supported")
        self.mode[i] = m
        return ACCEPTED

    def takeoff(self, i: int, alt_m: float | None = None) -> CommandResult:
        self.calls.append(("takeoff", i, alt_m))
        self.takeoff_alt[i] = alt_m if alt_m is not None else self.params[i]["MPC_TKO_ALT"]
        self.mode[i] = modes.FlightMode.TAKEOFF
        return ACCEPTED

    def land(self, i: int) -> CommandResult:
        self.calls.append(("land", i))
        self.mode[i] = modes.FlightMode.LAND
        return ACCEPTED

    def rtl(self, i: int) -> CommandResult:
        self.calls.append(("rtl", i))
        self.mode[i] = modes.FlightMode.RTL
        return ACCEPTED

    def set_attitude_target(self, i, t_s, type_mask, q_wxyz, body_rates_radps, thrust_01) -> CommandResult:
        vals = [*q_wxyz, *body_rates_radps, thrust_01]
        if not all(math.isfinite(v) for v in vals) or abs(math.sqrt(sum(v * v for v in q_wxyz)) - 1) > 1e-3 \
                or not 0.0 <= thrust_01 <= 1.0:
            self.rejected_sp += 1
            return denied("bad setpoint")
        self.setpoints.append((i, t_s, type_mask, tuple(q_wxyz), tuple(body_rates_radps), thrust_01))
        return ACCEPTED

    def snapshot(self, i: int) -> VehicleSnapshot:
        return VehicleSnapshot(
            index=i, t_s=self.t_s, armed=self.armed[i], mode=int(self.mode[i]),
            custom_mode=modes.encode(self.mode[i]),
            landed_state=LandedState.IN_AIR if self.armed[i] else LandedState.ON_GROUND, crashed=False,
            pos_ned_m=(1.0 + i, 2.0, -3.0), vel_ned_mps=(0.5, 0.0, -0.1), quat_wxyz=(1.0, 0.0, 0.0, 0.0),
            omega_body_radps=(0.0, 0.0, 0.1), specific_force_body_mps2=(0.0, 0.0, -9.81),
            home_ned_m=(float(i), 0.0, 0.0), thrust_01=0.5, battery_voltage_v=16.2, battery_current_a=10.0,
            battery_remaining_pct=87.0, battery_consumed_mah=120.0, setpoint_age_s=math.inf,
            prearm_ok=self.prearm_ok[i], extra={},
        )

    def set_param(self, i: int, name: str, value: float) -> float:
        return self.params[i].set(name, value)


class Harness:
    """Drives the endpoint in sim time while a pymavlink client waits (no threads)."""

    def __init__(self, ep: MavlinkEndpoints, ap: FakeAutopilot) -> None:
        self.ep = ep
        self.ap = ap
        self.t = 0.0
        self.sensors: dict = {}

    def step(self, dt: float = 0.02) -> None:
        self.ep.poll(self.t)
        self.ep.send_due(self.t, self.sensors)
        self.t += dt
        self.ap.t_s = self.t

    def wait(self, conn, types: str | list[str], cond: Callable | None = None, timeout_s: float = 3.0,
             dt: float = 0.02):
        types = [types] if isinstance(types, str) else types
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.step(dt)
            while (m := conn.recv_match(blocking=False)) is not None:
                if m.get_type() in types and (cond is None or cond(m)):
                    return m
            time.sleep(0.0005)
        raise AssertionError(f"no {types} within {timeout_s} s")

    def collect(self, conn, sim_s: float, dt: float = 0.02) -> list:
        out = []
        end = self.t + sim_s
        while self.t < end - 1e-9:
            self.step(dt)
            time.sleep(0.0002)
            while (m := conn.recv_match(blocking=False)) is not None:
                out.append(m)
        for _ in range(20):  # drain
            time.sleep(0.002)
            self.ep.poll(self.t)
            while (m := conn.recv_match(blocking=False)) is not None:
                out.append(m)
        return out


def connect(port: int, key: bytes | None = None, sign: bool = True, sysid: int = 255):
    conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=sysid, source_component=190)
    if key is not None:
        conn.setup_signing(key, sign_outgoing=sign, allow_unsigned_callback=lambda m, i: False)
    conn.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    return conn


@pytest.fixture
def rig(request, tmp_path) -> Iterator[tuple[MavlinkEndpoints, FakeAutopilot, Harness]]:
    kw = getattr(request, "param", {}) or {}
    n = kw.pop("n", 2)
    if kw.pop("tlog", False):
        kw["tlog_dir"] = tmp_path
    ap = FakeAutopilot(n)
    ep = MavlinkEndpoints(ap, base_port=PORT_BASE, sensor_model=SensorModel(n, seed=1), **kw)
    conns: list = []
    h = Harness(ep, ap)
    h.conns = conns  # type: ignore[attr-defined]
    try:
        yield ep, ap, h
    finally:
        for c in conns:
            c.close()
        ep.close()


def client(h: Harness, port: int, **kw):
    c = connect(port, **kw)
    h.conns.append(c)  # type: ignore[attr-defined]
    return c


def command(conn, cmd: int, *params: float, target: int = 1, confirmation: int = 0) -> None:
    p = list(params) + [0.0] * (7 - len(params))
    conn.mav.command_long_send(target, 1, cmd, confirmation, *p)


def ack_for(h: Harness, conn, cmd: int, timeout_s: float = 3.0):
    return h.wait(conn, "COMMAND_ACK", lambda m: m.command == cmd, timeout_s=timeout_s)


# ---------------------------------------------------------------------------------------------


def test_heartbeat_fields_and_mode_names(rig):
    ep, ap, h = rig
    c = client(h, PORT_BASE)
    hb = h.wait(c, "HEARTBEAT", lambda m: m.get_srcSystem() == 1)
    assert hb.get_srcComponent() == 1
    assert hb.type == M.MAV_TYPE_QUADROTOR and hb.autopilot == M.MAV_AUTOPILOT_PX4
    assert hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.system_status == M.MAV_STATE_STANDBY
    assert mavutil.mode_string_v10(hb) == "POSCTL"
    ap.armed[0] = True
    ap.mode[0] = modes.FlightMode.OFFBOARD
    hb = h.wait(c, "HEARTBEAT", lambda m: m.custom_mode == modes.encode(modes.FlightMode.OFFBOARD), timeout_s=5)
    assert hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED and hb.system_status == M.MAV_STATE_ACTIVE
    assert mavutil.mode_string_v10(hb) == "OFFBOARD"
    ap.mode[0] = modes.FlightMode.HOLD
    hb = h.wait(c, "HEARTBEAT", lambda m: m.custom_mode == modes.encode(modes.FlightMode.HOLD), timeout_s=5)
    assert mavutil.mode_string_v10(hb) == "LOITER"  # pymavlink's name for PX4 AUTO.LOITER
    # second drone on the next port has sysid 2
    c2 = client(h, PORT_BASE + 1)
    assert h.wait(c2, "HEARTBEAT").get_srcSystem() == 2


def test_telemetry_set_and_fields(rig):
    ep, ap, h = rig
    c = client(h, PORT_BASE)
    want = {"SYS_STATUS", "ATTITUDE", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT",
            "GPS_RAW_INT", "VFR_HUD", "EXTENDED_SYS_STATE", "HOME_POSITION", "BATTERY_STATUS", "HIGHRES_IMU",
            "SYSTEM_TIME", "ALTITUDE", "HEARTBEAT"}
    msgs = h.collect(c, 2.5)
    seen = {m.get_type(): m for m in msgs}
    assert want <= set(seen), want - set(seen)
    ss = seen["SYS_STATUS"]
    for bit in (M.MAV_SYS_STATUS_SENSOR_GPS, M.MAV_SYS_STATUS_PREARM_CHECK, M.MAV_SYS_STATUS_SENSOR_3D_GYRO):
        assert ss.onboard_control_sensors_present & bit and ss.onboard_control_sensors_health & bit
    lp = seen["LOCAL_POSITION_NED"]
    assert abs(lp.x - 1.0) < 0.5 and abs(lp.z + 3.0) < 0.5
    gp = seen["GLOBAL_POSITION_INT"]
    assert abs(gp.lat - 473977420) < 1000 and abs(gp.relative_alt - 3000) < 500
    assert seen["EXTENDED_SYS_STATE"].landed_state == M.MAV_LANDED_STATE_ON_GROUND
    assert seen["BATTERY_STATUS"].battery_remaining == 87
    # time_boot_ms is sim time
    att = [m for m in msgs if m.get_type() == "ATTITUDE"]
    assert att[-1].time_boot_ms <= int(h.t * 1000) and att[-1].time_boot_ms > 1000
    ap.prearm_ok[0] = False
    ss = h.wait(c, "SYS_STATUS", timeout_s=5)
    ss = h.wait(c, "SYS_STATUS", timeout_s=5)
    assert not ss.onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK


def test_every_command_gets_one_ack(rig):
    ep, ap, h = rig
    c = client(h, PORT_BASE)
    h.wait(c, "HEARTBEAT")
    cases = [
        (M.MAV_CMD_COMPONENT_ARM_DISARM, (1,), M.MAV_RESULT_ACCEPTED),
        (M.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, math.nan, math.nan, math.nan, math.nan), M.MAV_RESULT_ACCEPTED),
        (M.MAV_CMD_NAV_LAND, (0, 0, 0, math.nan), M.MAV_RESULT_ACCEPTED),
        (M.MAV_CMD_NAV_RETURN_TO_LAUNCH, (), M.MAV_RESULT_ACCEPTED),
        (M.MAV_CMD_DO_SET_MODE, (1, 6, 0), M.MAV_RESULT_ACCEPTED),
        (M.MAV_CMD_REQUEST_MESSAGE, (M.MAVLINK_MSG_ID_HOME_POSITION,), M.MAV_RESULT_ACCEPTED),
        (M.MAV_CMD_SET_MESSAGE_INTERVAL, (M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 1e6), M.MAV_RESULT_ACCEPTED),
        (M.MAV_CMD_GET_MESSAGE_INTERVAL, (M.MAVLINK_MSG_ID_ATTITUDE,), M.MAV_RESULT_ACCEPTED),
        (M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, (1,), M.MAV_RESULT_ACCEPTED),
        (M.MAV_CMD_DO_SET_SERVO, (1, 1500), M.MAV_RESULT_UNSUPPORTED),
        (M.MAV_CMD_COMPONENT_ARM_DISARM, (0, 21196), M.MAV_RESULT_ACCEPTED),
        # nonsense parameters -> DENIED
        (M.MAV_CMD_COMPONENT_ARM_DISARM, (5,), M.MAV_RESULT_DENIED),
        (M.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, 0, 0, 0, math.inf), M.MAV_RESULT_DENIED),
        (M.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, 0, 0, 0, -4.0), M.MAV_RESULT_DENIED),
        (M.MAV_CMD_DO_SET_MODE, (1, math.nan, 0), M.MAV_RESULT_DENIED),
        (M.MAV_CMD_DO_SET_MODE, (1, 9, 0), M.MAV_RESULT_DENIED),  # autopilot: mode not flown
        (M.MAV_CMD_REQUEST_MESSAGE, (math.nan,), M.MAV_RESULT_DENIED),
        (M.MAV_CMD_REQUEST_MESSAGE, (395,), M.MAV_RESULT_UNSUPPORTED),
        (M.MAV_CMD_SET_MESSAGE_INTERVAL, (M.MAVLINK_MSG_ID_ATTITUDE, -7), M.MAV_RESULT_DENIED),
        (M.MAV_CMD_SET_MESSAGE_INTERVAL, (9999, 1000), M.MAV_RESULT_DENIED),
    ]
    for cmd, params, result in cases:
        command(c, cmd, *params)
        a = ack_for(h, c, cmd)
        assert a.result == result, (cmd, params, a.result)
        assert a.target_system == 255 and a.target_component == 190
        extra = [m for m in h.collect(c, 0.1) if m.get_type() == "COMMAND_ACK"]
        assert extra == [], (cmd, extra)
    assert ap.takeoff_alt[0] == 2.5  # NaN -> parameter
    assert ep.counters(0)["rejected_commands"] == 10
    assert ("disarm", 0, True) in ap.calls


def test_denial_reason_statustext_and_takeoff_alt(rig):
    ep, ap, h = rig
    c = client(h, PORT_BASE)
    command(c, M.MAV_CMD_COMPONENT_ARM_DISARM, 3)
    st = h.wait(c, "STATUSTEXT")
    assert "param1" in st.text and st.severity == M.MAV_SEVERITY_WARNING
    command(c, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 7.5)
    assert ack_for(h, c, M.MAV_CMD_NAV_TAKEOFF).result == M.MAV_RESULT_ACCEPTED
    assert ap.takeoff_alt[0] == 7.5
    # COMMAND_INT with an AMSL frame: altitude made relative to home
    c.mav.command_int_send(1, 1, M.MAV_FRAME_GLOBAL, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 0, 488.0 + 4.0)
    assert ack_for(h, c, M.MAV_CMD_NAV_TAKEOFF).result == M.MAV_RESULT_ACCEPTED
    assert abs(ap.takeoff_alt[0] - 4.0) < 1e-3


def test_duplicate_retransmission_is_idempotent(rig):
    ep, ap, h = rig
    c = client(h, PORT_BASE)
    command(c, M.MAV_CMD_COMPONENT_ARM_DISARM, 1, confirmation=0)
    assert ack_for(h, c, M.MAV_CMD_COMPONENT_ARM_DISARM).result == M.MAV_RESULT_ACCEPTED
    command(c, M.MAV_CMD_COMPONENT_ARM_DISARM, 1, confirmation=1)
    assert ack_for(h, c, M.MAV_CMD_COMPONENT_ARM_DISARM).result == M.MAV_RESULT_ACCEPTED
    assert [x for x in ap.calls if x[0] == "arm"] == [("arm", 0, False)]


def test_legacy_set_mode_and_heartbeat(rig):
    ep, ap, h = rig
    c = client(h, PORT_BASE)
    c.mav.set_mode_send(1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, modes.encode(modes.FlightMode.RTL))
    assert ack_for(h, c, M.MAV_CMD_DO_SET_MODE).result == M.MAV_RESULT_ACCEPTED
    hb = h.wait(c, "HEARTBEAT", lambda m: m.get_srcSystem() == 1, timeout_s=3)
    hb = h.wait(c, "HEARTBEAT", lambda m: m.get_srcSystem() == 1, timeout_s=3)
    assert mavutil.mode_string_v10(hb) == "RTL"


def test_param_protocol_round_trip(rig):
    ep, ap, h = rig
    c = client(h, PORT_BASE)
    c.mav.param_request_list_send(1, 1)
    got: dict[int, object] = {}
    deadline = time.monotonic() + 5
    count = None
    while time.monotonic() < deadline and (count is None or len(got) < count):
        for m in h.collect(c, 0.02):
            if m.get_type() == "PARAM_VALUE":
                count = m.param_count
                got[m.param_index] = m
    assert count == len(ap.params[0]) + len(COUNTER_PARAMS) and sorted(got) == list(range(count))
    names = [got[k].param_id for k in range(count)]
    assert names[: len(ap.params[0])] == list(ap.params[0]) and "LNK_RX_FRAMES" in names
    int_msg = next(m for m in got.values() if m.param_id == "ATT_CTRL")
    assert int_msg.param_type == M.MAV_PARAM_TYPE_INT32
    # read by name and by index
    c.mav.param_request_read_send(1, 1, b"SR_ATTITUDE", -1)
    pv = h.wait(c, "PARAM_VALUE", lambda m: m.param_id == "SR_ATTITUDE")
    assert pv.param_value == 50.0 and pv.param_type == M.MAV_PARAM_TYPE_REAL32
    c.mav.param_request_read_send(1, 1, b"", 3)
    pv = h.wait(c, "PARAM_VALUE", lambda m: m.param_index == 3)
    assert pv.param_id == names[3]
    # float set
    c.mav.param_set_send(1, 1, b"MPC_TKO_ALT", 4.25, M.MAV_PARAM_TYPE_REAL32)
    pv = h.wait(c, "PARAM_VALUE", lambda m: m.param_id == "MPC_TKO_ALT")
    assert pv.param_value == 4.25 and ap.params[0]["MPC_TKO_ALT"] == 4.25
    # int set, byte-wise INT32 both ways
    as_float = struct.unpack("<f", struct.pack("<i", 2))[0]
    c.mav.param_set_send(1, 1, b"ATT_CTRL", as_float, M.MAV_PARAM_TYPE_INT32)
    pv = h.wait(c, "PARAM_VALUE", lambda m: m.param_id == "ATT_CTRL")
    assert struct.unpack("<i", struct.pack("<f", pv.param_value))[0] == 2 and ap.params[0]["ATT_CTRL"] == 2
    # failed set: answered with the current value, reason by STATUSTEXT
    c.mav.param_set_send(1, 1, b"MPC_TKO_ALT", 1e6, M.MAV_PARAM_TYPE_REAL32)
    msgs = h.collect(c, 0.1)
    pvs = [m for m in msgs if m.get_type() == "PARAM_VALUE" and m.param_id == "MPC_TKO_ALT"]
    assert len(pvs) == 1 and pvs[0].param_value == 4.25
    assert any(m.get_type() == "STATUSTEXT" and "MPC_TKO_ALT" in m.text for m in msgs)
    c.mav.param_set_send(1, 1, b"LNK_RX_FRAMES", 0, M.MAV_PARAM_TYPE_INT32)
    pv = h.wait(c, "PARAM_VALUE", lambda m: m.param_id == "LNK_RX_FRAMES")
    assert struct.unpack("<i", struct.pack("<f", pv.param_value))[0] > 0
    assert ep.counters(0)["rejected_params"] == 2


def test_message_interval_changes_rate(rig):
    ep, ap, h = rig
    c = client(h, PORT_BASE)
    h.wait(c, "HEARTBEAT")

    def rate(name: str) -> float:
        msgs = h.collect(c, 2.0, dt=0.004)
        return sum(1 for m in msgs if m.get_type() == name and m.get_srcSystem() == 1) / 2.0

    assert 45 <= rate("ATTITUDE") <= 55
    command(c, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, 100_000)
    assert ack_for(h, c, M.MAV_CMD_SET_MESSAGE_INTERVAL).result == M.MAV_RESULT_ACCEPTED
    assert 8 <= rate("ATTITUDE") <= 12
    command(c, M.MAV_CMD_GET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE)
    mi = h.wait(c, "MESSAGE_INTERVAL")
    assert mi.message_id == M.MAVLINK_MSG_ID_ATTITUDE and mi.interval_us == 100_000
    command(c, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, -1)
    ack_for(h, c, M.MAV_CMD_SET_MESSAGE_INTERVAL)
    assert rate("ATTITUDE") == 0
    command(c, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, 0)
    ack_for(h, c, M.MAV_CMD_SET_MESSAGE_INTERVAL)
    assert 45 <= rate("ATTITUDE") <= 55
    assert 45 <= rate("LOCAL_POSITION_NED") <= 55  # others untouched
    # the SR_* parameter changes the default rate
    c.mav.param_set_send(1, 1, b"SR_LOCAL_POS", 20.0, M.MAV_PARAM_TYPE_REAL32)
    h.wait(c, "PARAM_VALUE", lambda m: m.param_id == "SR_LOCAL_POS")
    assert 18 <= rate("LOCAL_POSITION_NED") <= 22


def test_request_message_autopilot_version(rig):
    ep, ap, h = rig
    c = client(h, PORT_BASE)
    command(c, M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert ack_for(h, c, M.MAV_CMD_REQUEST_MESSAGE).result == M.MAV_RESULT_ACCEPTED
    av = h.wait(c, "AUTOPILOT_VERSION")
    for cap in (M.MAV_PROTOCOL_CAPABILITY_MAVLINK2, M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT,
                M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT, M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET,
                M.MAV_PROTOCOL_CAPABILITY_MISSION_INT):
        assert av.capabilities & cap
    assert av.uid & 0xFF == 1 and av.flight_sw_version >> 16 == 1
    command(c, M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_STATUSTEXT)  # counters report
    st = h.wait(c, "STATUSTEXT", lambda m: m.text.startswith("LNK"))
    assert "rx_frames=" in st.text


def test_two_clients_both_receive_and_outputs(rig):
    ep, ap, h = rig
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sink.bind(("127.0.0.1", 0))
        sink.settimeout(0.0)
        c1 = client(h, PORT_BASE)
        c2 = client(h, PORT_BASE, sysid=254)
        h.wait(c1, "ATTITUDE")
        h.wait(c2, "ATTITUDE")
        assert len(ep.clients(0)) == 2
        command(c2, M.MAV_CMD_NAV_LAND)
        a1 = ack_for(h, c1, M.MAV_CMD_NAV_LAND)  # a link is a broadcast medium: everyone sees the ACK
        assert a1.target_system == 254
    finally:
        sink.close()


def test_configured_output_gets_pushed(tmp_path):
    ap = FakeAutopilot(2)
    sinks = []
    try:
        for k in range(2):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", PORT_BASE + 10 + k))
            s.settimeout(2.0)
            sinks.append(s)
        with MavlinkEndpoints(ap, base_port=PORT_BASE, outputs=[f"127.0.0.1:{{{PORT_BASE + 10}+i}}"]) as ep:
            ep.send_due(0.0, {})
            for k, s in enumerate(sinks):
                data = s.recv(65535)
                mav = M.MAVLink(None)
                msgs = mav.parse_buffer(data)
                assert msgs and msgs[0].get_srcSystem() == k + 1
    finally:
        for s in sinks:
            s.close()


def test_set_attitude_target_and_lockstep_time(rig):
    ep, ap, h = rig
    c = client(h, PORT_BASE + 1)
    h.wait(c, "HEARTBEAT")
    c.mav.set_attitude_target_send(1234, 2, 1, 7, [1, 0, 0, 0], 0.0, 0.0, 0.1, 0.6)
    h.step()
    h.step()
    assert ep.companion_answer_t_s(1) == pytest.approx(1.234)
    assert ap.setpoints[-1][:3] == (1, 1.234, 7)
    c.mav.set_attitude_target_send(2000, 2, 1, 0, [math.nan, 0, 0, 0], 0.0, 0.0, 0.0, 0.6)
    c.mav.set_attitude_target_send(2000, 2, 1, 0, [1, 0, 0, 0], 0.0, 0.0, 0.0, 3.0)
    c.mav.set_attitude_target_send(2000, 3, 1, 0, [1, 0, 0, 0], 0.0, 0.0, 0.0, 0.5)  # wrong target
    for _ in range(5):
        h.step()
        time.sleep(0.001)
    assert ep.counters(1)["rejected_setpoints"] == 2
    assert ep.counters(1)["wrong_target"] == 1
    assert ep.companion_answer_t_s(1) == pytest.approx(1.234)
    assert ep.companion_answer_t_s(0) is None


def test_timesync_mission_and_events(rig):
    ep, ap, h = rig
    c = client(h, PORT_BASE)
    c.mav.timesync_send(0, 777)
    ts = h.wait(c, "TIMESYNC", lambda m: m.ts1 == 777)
    assert ts.tc1 > 0 and abs(ts.tc1 / 1e9 - h.t) < 0.1
    c.mav.mission_request_list_send(1, 1, 0)
    assert h.wait(c, "MISSION_COUNT").count == 0
    ap.events.append((0, M.MAV_SEVERITY_CRITICAL, "offboard lost, holding"))
    ap.events.append((0, M.MAV_SEVERITY_INFO, "x" * 70))
    st = h.wait(c, "STATUSTEXT", lambda m: "offboard" in m.text)
    assert st.severity == M.MAV_SEVERITY_CRITICAL
    st = h.wait(c, "STATUSTEXT", lambda m: m.id != 0 and m.chunk_seq == 1)
    assert st.text == "x" * 20


def test_world_sensor_messages(rig):
    ep, ap, h = rig
    import numpy as np

    c = client(h, PORT_BASE)
    h.sensors = {
        "leader": {0: np.array([10.0, 5.0, -20.0, 1.0, 0.0, 0.0, 0.0, 0.1, 0.0, 0.5])},
        "next_ring": {0: np.array([30.0, 0.0, -5.0, 1.0, 0.0, 0.0, 0.0, 1.5, 3])},
        "obstacles": {0: np.array([[1.0, 2.0, -3.0], [4.0, 5.0, -6.0]]), 1: np.zeros((0, 3))},
    }
    ft = h.wait(c, "FOLLOW_TARGET")
    assert ft.est_capabilities == 7 and abs(ft.alt - (488.0 + 20.0)) < 1e-3 and ft.vel[0] == 1.0
    assert ft.position_cov[0] == pytest.approx(0.25)
    lt = h.wait(c, "LANDING_TARGET")
    assert lt.frame == M.MAV_FRAME_LOCAL_NED and lt.position_valid == 1 and lt.target_num == 3
    assert (lt.x, lt.size_x) == (30.0, 1.5)
    obs = [m for m in h.collect(c, 0.1) if m.get_type() == "OBSTACLE_DISTANCE_3D"]
    assert {m.obstacle_id for m in obs} == {0, 1} and obs[0].frame == M.MAV_FRAME_LOCAL_NED
    h.sensors = {"leader": {0: np.array([math.nan] * 9)}}
    h.step()
    assert ep.counters(0)["bad_sensor"] >= 1


@pytest.mark.parametrize("rig", [{"signing_key": KEY}], indirect=True)
def test_signing(rig):
    ep, ap, h = rig
    signed = client(h, PORT_BASE, key=KEY)
    unsigned = client(h, PORT_BASE, sysid=250)
    wrong = client(h, PORT_BASE, key=bytes(32), sysid=251)
    hb = h.wait(signed, "HEARTBEAT")
    assert hb.get_signed()  # outgoing telemetry is signed and verifies with the key
    command(unsigned, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    command(wrong, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    h.collect(signed, 0.2)
    assert not ap.armed[0]
    cnt = ep.counters(0)
    assert cnt["unsigned_rejected"] == 1 and cnt["bad_signature"] == 1
    command(signed, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    a = ack_for(h, signed, M.MAV_CMD_COMPONENT_ARM_DISARM)
    assert a.result == M.MAV_RESULT_ACCEPTED and a.get_signed() and ap.armed[0]
    # harmless requests are allowed unsigned
    unsigned.mav.param_request_read_send(1, 1, b"SR_ATTITUDE", -1)
    pv = h.wait(signed, "PARAM_VALUE", lambda m: m.param_id == "SR_ATTITUDE")
    assert pv.param_value == 50.0
    unsigned.mav.param_set_send(1, 1, b"SR_ATTITUDE", 1.0, M.MAV_PARAM_TYPE_REAL32)
    h.collect(signed, 0.1)
    assert ap.params[0]["SR_ATTITUDE"] == 50.0 and ep.counters(0)["unsigned_rejected"] == 2


def test_unsigned_without_key_accepted(rig):
    ep, ap, h = rig
    c = client(h, PORT_BASE)
    command(c, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert ack_for(h, c, M.MAV_CMD_COMPONENT_ARM_DISARM).result == M.MAV_RESULT_ACCEPTED


@pytest.mark.parametrize("rig", [{"tlog": True}], indirect=True)
def test_tlog_readable(rig, tmp_path):
    ep, ap, h = rig
    c = client(h, PORT_BASE)
    h.collect(c, 1.0)
    command(c, M.MAV_CMD_NAV_LAND)
    ack_for(h, c, M.MAV_CMD_NAV_LAND)
    ep.close()
    path = tmp_path / "drone_1.tlog"
    assert path.exists() and (tmp_path / "drone_2.tlog").exists()
    log = mavutil.mavlink_connection(str(path))
    types: dict[str, int] = {}
    stamps = []
    while (m := log.recv_match()) is not None:
        types[m.get_type()] = types.get(m.get_type(), 0) + 1
        stamps.append(m._timestamp)
    log.close()
    assert types.get("HEARTBEAT", 0) >= 1 and types.get("ATTITUDE", 0) >= 40
    assert types.get("COMMAND_LONG") == 1 and types.get("COMMAND_ACK") == 1  # received and sent
    assert "BAD_DATA" not in types
    assert stamps == sorted(stamps) and abs(stamps[0] - ep.wall0_s) < 5


def test_port_in_use_error_names_port():
    blocker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        blocker.bind(("127.0.0.1", PORT_BASE + 1))
        with pytest.raises(OSError, match=str(PORT_BASE + 1)):
            MavlinkEndpoints(FakeAutopilot(2), base_port=PORT_BASE)
        # the first socket was released: the port is free again
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", PORT_BASE))
        s.close()
    finally:
        blocker.close()


def _fuzz_datagrams(count: int, seed: int = 7) -> Iterator[bytes]:
    rng = random.Random(seed)
    mav = M.MAVLink(None, 200, 1)
    templates = [
        M.MAVLink_command_long_message(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0),
        M.MAVLink_set_attitude_target_message(1, 1, 1, 0, [1, 0, 0, 0], 0, 0, 0, 0.5),
        M.MAVLink_param_set_message(1, 1, b"SR_HEARTBEAT", 0.0, 9),
        M.MAVLink_command_int_message(1, 1, 0, M.MAV_CMD_DO_SET_MODE, 0, 0, 1, modes.MainMode.AUTO,
                                      modes.AutoSub.LOITER, 0, 0, 0, 0),
        M.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3),
        M.MAVLink_param_request_list_message(1, 1),
    ]
    for _ in range(count):
        kind = rng.randrange(7)
        frame = bytearray(rng.choice(templates).pack(mav))
        mav.seq = (mav.seq + 1) & 0xFF
        if kind == 0:  # random bytes
            yield bytes(rng.randrange(256) for _ in range(rng.randrange(1, 80)))
        elif kind in (1, 2):  # one corrupted byte after the magic (CRC or framing error)
            k = rng.randrange(1, len(frame))
            frame[k] ^= rng.randrange(1, 256)
            yield bytes(frame)
        elif kind == 3:  # truncated
            yield bytes(frame[: rng.randrange(1, len(frame) - 1)])
        elif kind == 4:  # unknown message id, otherwise well formed
            body = bytes([253, 4, 0, 0, 0, 200, 1]) + struct.pack("<I", 0xF0F0F0)[:3] + b"abcd"
            yield body + b"\x12\x34"
        elif kind == 5:  # valid frame for another system
            f = M.MAVLink_command_long_message(42, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(mav)
            mav.seq = (mav.seq + 1) & 0xFF
            yield f
        else:  # valid setpoint full of NaN, and garbage glued to a frame
            f = M.MAVLink_set_attitude_target_message(
                1, 1, 1, 0, [math.nan] * 4, math.nan, 0, 0, math.nan).pack(mav)
            mav.seq = (mav.seq + 1) & 0xFF
            yield f + bytes(rng.randrange(256) for _ in range(rng.randrange(0, 20)))


@pytest.mark.parametrize("rig", [{"n": 1}], indirect=True)
def test_fuzz_random_and_mutated_frames(rig):
    ep, ap, h = rig
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for k, dgram in enumerate(_fuzz_datagrams(FUZZ_FRAMES)):
            tx.sendto(dgram, ("127.0.0.1", PORT_BASE))
            if k % 200 == 199:
                h.step()
        for _ in range(10):
            h.step()
            time.sleep(0.002)
    finally:
        tx.close()
    cnt = ep.counters(0)
    assert cnt["rx_datagrams"] >= FUZZ_FRAMES * 0.9
    assert cnt["bad_crc"] > FUZZ_FRAMES * 0.05 and cnt["parse_errors"] > FUZZ_FRAMES * 0.05
    assert cnt["unknown_msgid"] > 0 and cnt["wrong_target"] > 0 and cnt["rejected_setpoints"] > 0
    assert cnt["handler_errors"] == 0
    assert not ap.armed[0]  # no corrupted arm command got through
    # the endpoint still answers correctly
    c = client(h, PORT_BASE)
    h.wait(c, "HEARTBEAT")
    command(c, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert ack_for(h, c, M.MAV_CMD_COMPONENT_ARM_DISARM).result == M.MAV_RESULT_ACCEPTED
