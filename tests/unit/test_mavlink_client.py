"""VehicleLink (a companion's MAVLink link) over a real UDP socket pair: the struct fast path for
the hot telemetry gives what pymavlink gives, and the setpoint it sends is what pymavlink would send."""

from __future__ import annotations

import socket

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from fleet.mavlink_client import VehicleLink
from simulator.autopilot.modes import FlightMode, encode
from simulator.mavlink.framing import Parser


@pytest.fixture
def link_and_drone():
    drone = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    drone.bind(("127.0.0.1", 0))
    drone.settimeout(2.0)
    port = drone.getsockname()[1]
    link = VehicleLink(2, base_port=port - 2)  # drone 2: sysid 3, the drone socket's port
    link.mav.heartbeat_send(18, 8, 0, 0, 4)
    _, addr = drone.recvfrom(65535)  # the companion's own address
    yield link, drone, addr
    link.close()
    drone.close()


def _recv_all(link: VehicleLink) -> int:
    n = 0
    for _ in range(50):
        link.wait_readable(0.05)
        n += link.poll()
        if n:
            return n
    return n


def test_poll_decodes_a_mixed_datagram_like_pymavlink(link_and_drone):
    link, drone, addr = link_and_drone
    tx = Parser(None, 3, 1)
    other = Parser(None, 4, 1)  # another drone's frame on this link is ignored
    data = (tx.local_position_ned_encode(1500, 1.5, -2.0, -10.0, 0.25, 0.0, -0.5).pack(tx)
            + tx.heartbeat_encode(2, 12, M.MAV_MODE_FLAG_SAFETY_ARMED, encode(FlightMode.OFFBOARD), 4).pack(tx)
            + other.local_position_ned_encode(1500, 99.0, 99.0, 99.0, 0, 0, 0).pack(other)
            + tx.attitude_quaternion_encode(1500, 0.5, 0.5, 0.5, 0.5, 0.1, 0.2, 0.3).pack(tx)
            + b"\xfd\x09garbage")
    drone.sendto(data, addr)
    assert _recv_all(link) == 3  # position, heartbeat, attitude
    s = link.state
    assert s.t_s == 1.5
    np.testing.assert_array_equal(s.pos_ned_m, np.float32([1.5, -2.0, -10.0]))
    np.testing.assert_array_equal(s.vel_ned_mps, np.float32([0.25, 0.0, -0.5]))
    np.testing.assert_array_equal(s.quat_wxyz, [0.5, 0.5, 0.5, 0.5])
    np.testing.assert_array_equal(s.omega_body_radps, np.float32([0.1, 0.2, 0.3]))
    assert s.armed and s.offboard
    assert link.rx_parse_errors == 1  # the truncated tail, dropped: it must not swallow the next datagram
    drone.sendto(tx.heartbeat_encode(2, 12, 0, encode(FlightMode.HOLD), 3).pack(tx), addr)
    assert _recv_all(link) == 1
    assert not s.armed and not s.offboard


def test_send_attitude_target_is_the_pymavlink_frame(link_and_drone):
    link, drone, _ = link_and_drone
    q = np.array([0.9, 0.1, -0.2, 0.3])
    link.send_attitude_target(2.02, q, 0.55, np.array([0.0, 0.1, 0.0]), 0b100)
    data, _ = drone.recvfrom(65535)
    (m,) = Parser(None, 1, 1).parse_buffer(data)
    assert m.get_type() == "SET_ATTITUDE_TARGET" and m.get_srcSystem() == 3 and m.get_srcComponent() == 191
    assert (m.time_boot_ms, m.target_system, m.target_component, m.type_mask) == (2020, 3, 1, 0b100)
    np.testing.assert_allclose(m.q, q, rtol=1e-6)
    np.testing.assert_allclose([m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate, m.thrust],
                               [0.0, 0.1, 0.0, 0.55], rtol=1e-6)


def test_leader_sensor_and_skipped_streams(link_and_drone):
    link, drone, addr = link_and_drone
    tx = Parser(None, 3, 1)
    home = tx.home_position_encode(471234567, 85432100, 400000, 10.0, -5.0, 0.0, [1, 0, 0, 0], 0, 0, 0)
    ft = tx.follow_target_encode(2040, 7, 471240000, 85440000, 395.5, [1.0, -2.0, 0.5], [0.1, 0.2, 0.3],
                                 [1, 0, 0, 0], [0, 0, 0], [0, 0, 0], 0)
    att = tx.attitude_encode(2040, 0.1, 0.2, 0.3, 0, 0, 0)  # a stream a companion does not read
    # one datagram: the fast path must keep the sender's order (the leader needs the home first)
    drone.sendto(home.pack(tx) + att.pack(tx) + ft.pack(tx), addr)
    assert _recv_all(link) == 2  # home and leader; the attitude frame is skipped unparsed
    fast = link.state.sensors["leader"].copy()
    ref = Parser(None, 1, 1).parse_buffer(ft.pack(Parser(None, 3, 1)))[0]
    link._follow_target(ref.lat, ref.lon, ref.alt, ref.vel, ref.acc, ref.timestamp)  # pymavlink's decode
    np.testing.assert_array_equal(fast, link.state.sensors["leader"])
    assert link.state.sensor_t_s["leader"] == 2.04
    assert np.all(np.isfinite(fast)) and abs(fast[2] - (400.0 + 0.0 - 395.5)) < 1e-9  # down = origin alt - alt
