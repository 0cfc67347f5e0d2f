"""What stock clients (MAVSDK, MAVProxy) needed from the adapter to behave as with PX4 SITL:
SYS_STATUS geofence bits (MAVProxy prints "fence breach" when the health bit is missing),
MAV_CMD_GET_HOME_POSITION answered with ACK + HOME_POSITION, PING echoed (MAVSDK's ping).

The pure geofence rule is tested on `Geofence`; the wire tests run a real Simulation behind real
MavlinkEndpoints on loopback UDP (SWARM_TEST_PORT_BASE + 14, next to test_crash_visible's block).
"""

from __future__ import annotations

import os
import struct
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as M

from simulator.autopilot import geofence as gf
from simulator.mavlink import MavlinkEndpoints
from simulator.sim import Simulation
from tests.unit.test_mavlink_endpoint import PORT_BASE

PORT = PORT_BASE + 14
FENCE = M.MAV_SYS_STATUS_GEOFENCE


def test_geofence_sensor_status_rule():
    g = gf.Geofence(4)
    g.set_fence(1, gf.Fence.make(circles=[gf.Circle((0.0, 0.0), 50.0)]))
    g.set_fence(2, gf.Fence.make(polygons=[gf.Polygon(np.array([[0, 0], [10, 0], [10, 10]], float), False)]))
    g.breached[2] = True
    rows = np.arange(4)
    max_hor = np.array([0.0, 0.0, 0.0, 40.0])  # drone 3: only a distance limit
    present, enabled, healthy = g.sensor_status(rows, max_hor, np.zeros(4), np.array([2, 2, 2, 2]))
    assert present.tolist() == [False, True, True, True]
    assert enabled.tolist() == [False, True, True, True]
    assert healthy.tolist() == [True, True, False, True]  # no fence is healthy, not a breach
    _, enabled, _ = g.sensor_status(rows, max_hor, np.zeros(4), np.array([0, 1, 0, 5]))
    assert enabled.tolist() == [False, True, False, True]  # GF_ACTION 0: present but not enabled
    present, _, healthy = g.sensor_status(np.array([2, 0]), np.zeros(2), np.array([0.0, 30.0]), np.zeros(2))
    assert present.tolist() == [True, True] and healthy.tolist() == [False, True]  # rows are honoured


class _Rig:
    """One real drone behind a real endpoint; `run` advances sim time and collects what a GCS hears."""

    def __init__(self) -> None:
        self.s = Simulation(1)
        self.ep = MavlinkEndpoints(self.s.autopilot, base_port=PORT)
        self.c = mavutil.mavlink_connection(f"udpout:127.0.0.1:{PORT}", source_system=255, source_component=190)
        self.c.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    def run_until(self, types: list[str], cond: Callable = lambda m: True, sim_s: float = 3.0):
        for _ in range(int(round(sim_s / 0.02))):
            for _ in range(10):
                self.s.step()
            self.ep.poll(self.s.t_s)
            self.ep.send_due(self.s.t_s)
            time.sleep(0.0005)
            while (m := self.c.recv_match(blocking=False)) is not None:
                if m.get_type() in types and m.get_srcSystem() == 1 and cond(m):
                    return m
        raise AssertionError(f"no {types} within {sim_s} s of sim time")

    def close(self) -> None:
        self.c.close()
        self.ep.close()


@pytest.fixture
def rig() -> Iterator[_Rig]:
    r = _Rig()
    try:
        yield r
    finally:
        r.close()


def test_sys_status_geofence_bits_follow_the_fence(rig):
    ss = rig.run_until(["SYS_STATUS"])
    assert not ss.onboard_control_sensors_present & FENCE and not ss.onboard_control_sensors_enabled & FENCE
    assert ss.onboard_control_sensors_health & FENCE  # no fence: healthy, so MAVProxy says no "fence breach"
    ap = rig.s.autopilot
    ap.set_geofence(0, gf.Fence.make(circles=[gf.Circle((0.0, 0.0), 30.0)]))
    ss = rig.run_until(["SYS_STATUS"], lambda m: m.onboard_control_sensors_present & FENCE)
    assert ss.onboard_control_sensors_enabled & FENCE and ss.onboard_control_sensors_health & FENCE
    ap.set_param(0, "GF_MAX_VER_DIST", 1.5)
    ap.set_param(0, "GF_ACTION", 1)  # warning only: the drone keeps climbing through the limit
    assert ap.arm(0).result == M.MAV_RESULT_ACCEPTED and ap.takeoff(0, 3.0).result == M.MAV_RESULT_ACCEPTED
    ss = rig.run_until(["SYS_STATUS"], lambda m: not m.onboard_control_sensors_health & FENCE, sim_s=8.0)
    assert ap.geofence.breached[0] and -rig.s.physics.pos_ned_m[0, 2] > 1.5
    assert ss.onboard_control_sensors_present & FENCE
    # the other sensors are untouched by the fence bits
    assert ss.onboard_control_sensors_health & M.MAV_SYS_STATUS_SENSOR_GPS
    # the breach counter: read-only parameter GF_BREACHES and the endpoint's counters (sim_metrics.json)
    rig.c.mav.param_request_read_send(1, 1, b"GF_BREACHES", -1)
    pv = rig.run_until(["PARAM_VALUE"], lambda m: m.param_id == "GF_BREACHES")
    assert pv.param_type == M.MAV_PARAM_TYPE_INT32
    assert int.from_bytes(struct.pack("<f", pv.param_value), "little", signed=True) == 1  # PX4 int32 bytes
    assert rig.ep.counters(0)["geofence_breaches"] == 1


def test_get_home_position_is_acked_then_sent(rig):
    rig.run_until(["HEARTBEAT"])
    rig.c.mav.command_long_send(1, 1, M.MAV_CMD_GET_HOME_POSITION, 0, 0, 0, 0, 0, 0, 0, 0)
    ack = rig.run_until(["COMMAND_ACK"], lambda m: m.command == M.MAV_CMD_GET_HOME_POSITION)
    assert ack.result == M.MAV_RESULT_ACCEPTED and ack.target_system == 255
    hp = rig.run_until(["HOME_POSITION"], sim_s=0.2)  # at once, not the 0.5 Hz stream
    assert hp.latitude == 473977420 and hp.longitude == 85455940


def test_ping_request_is_echoed_to_its_sender(rig):
    rig.run_until(["HEARTBEAT"])
    rig.c.mav.ping_send(123456789, 7, 0, 0)
    p = rig.run_until(["PING"])
    assert (p.time_usec, p.seq, p.target_system, p.target_component) == (123456789, 7, 255, 190)
    rig.c.mav.ping_send(5, 8, 1, 1)  # an answer addressed to us (we never ping): not echoed
    with pytest.raises(AssertionError):
        rig.run_until(["PING"], sim_s=0.3)
    assert rig.ep.counters(0)["unhandled"] == 0 and rig.ep.counters(0)["handler_errors"] == 0
