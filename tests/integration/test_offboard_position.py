"""Offboard position/velocity setpoints over real UDP (pymavlink) against one `sitl run`:
velocity and position steps, BODY_NED, GLOBAL_INT, echoes, a refused type_mask, attitude <->
position switching, DO_REPOSITION, and the loss failsafe. One simulator for the module, twice
real time; each test leaves the drone flying."""

from __future__ import annotations

import math
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from simulator.autopilot.modes import MainMode
from tests.integration.conftest import Procs, child_env, port_block, start_sitl
from tests.integration.mavclient import Gcs

pytestmark = pytest.mark.integration

ARM, TAKEOFF, SET_MODE, REPOSITION = (M.MAV_CMD_COMPONENT_ARM_DISARM, M.MAV_CMD_NAV_TAKEOFF, M.MAV_CMD_DO_SET_MODE,
                                      M.MAV_CMD_DO_REPOSITION)
LOCAL_NED, BODY_NED, GLOBAL_INT, GLOBAL_REL = 1, 8, 5, 6
VEL_XY_HOLD_Z = 0b110111100011  # x, y ignored; z position; vx, vy; vz, acc, yaw, yaw rate ignored
POS_ONLY = 0b110111111000
POS_YAW = 0b100111111000
VEL_ONLY = 0b110111000111
NAN = float("nan")


@pytest.fixture(scope="module")
def drone(tmp_path_factory):
    base = port_block(79, 4)
    procs = Procs(tmp_path_factory.mktemp("offboard"), child_env(600))
    g = None
    try:
        start_sitl(procs, base, 1, "--speed", "2")
        g = Gcs(base, 1)
        g.hello()
        assert g.command(ARM, 1) == 0
        assert g.command(TAKEOFF, 0, 0, 0, NAN, 0, 0, 5.0) == 0
        g.wait(lambda c: abs(c.alt_m() - 5.0) < 0.3 and c.mode_name() == "LOITER", 30, "5 m and HOLD")
        yield g
    finally:
        if g is not None:
            g.close()
        procs.stop_all()


def pos(g: Gcs) -> tuple[float, float, float]:
    lp = g.last["LOCAL_POSITION_NED"]
    return lp.x, lp.y, lp.z


def send_local(g: Gcs, mask: int, frame: int = LOCAL_NED, p=(0.0, 0.0, 0.0), v=(0.0, 0.0, 0.0), a=(0.0, 0.0, 0.0),
               yaw=0.0, rate=0.0) -> None:
    g.conn.mav.set_position_target_local_ned_send(0, 1, 1, frame, mask, *p, *v, *a, yaw, rate)


def stream(g: Gcs, wall_s: float, send, until=None) -> bool:
    """Send a setpoint every 25 ms of wall time (50 ms of sim time) for wall_s or until until(g)."""
    deadline = time.monotonic() + wall_s
    while time.monotonic() < deadline:
        send()
        g.pump(0.025)
        if until is not None and until(g):
            return True
    return until is None


def ensure_offboard(g: Gcs, send) -> None:
    stream(g, 0.5, send)
    if g.mode_name() != "OFFBOARD":
        assert g.command(SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MainMode.OFFBOARD, 0) == 0
    assert stream(g, 3.0, send, until=lambda c: c.mode_name() == "OFFBOARD")  # heartbeats come at 1 Hz


def test_velocity_step_tracked_and_echoed(drone):
    g = drone
    z0 = pos(g)[2]
    hold = lambda: send_local(g, VEL_XY_HOLD_Z, p=(0, 0, z0), v=(0, 0, 0))  # noqa: E731
    ensure_offboard(g, hold)
    go = lambda: send_local(g, VEL_XY_HOLD_Z, p=(0, 0, z0), v=(2.0, 0, 0))  # noqa: E731
    assert stream(g, 4.0, go, until=lambda c: abs(c.last["LOCAL_POSITION_NED"].vx - 2.0) < 0.1)
    stream(g, 0.5, go)
    lp = g.last["LOCAL_POSITION_NED"]
    assert abs(lp.vx - 2.0) < 0.15 and abs(lp.vy) < 0.15 and abs(lp.z - z0) < 0.3
    echo = g.last["POSITION_TARGET_LOCAL_NED"]
    assert echo.type_mask == VEL_XY_HOLD_Z and abs(echo.vx - 2.0) < 1e-6 and echo.coordinate_frame == LOCAL_NED
    assert "ATTITUDE_TARGET" in g.last and "POSITION_TARGET_GLOBAL_INT" in g.last
    stream(g, 1.5, hold)


def test_position_step_reached(drone):
    g = drone
    x0, y0, z0 = pos(g)
    go = lambda: send_local(g, POS_ONLY, p=(x0, y0 + 5.0, z0))  # noqa: E731
    ensure_offboard(g, go)
    assert stream(g, 6.0, go, until=lambda c: math.dist(pos(c), (x0, y0 + 5.0, z0)) < 0.2)


def test_body_ned_velocity_follows_the_heading(drone):
    g = drone
    x0, y0, z0 = pos(g)
    turn = lambda: send_local(g, POS_YAW, p=(x0, y0, z0), yaw=math.pi / 2)  # noqa: E731
    ensure_offboard(g, turn)
    assert stream(g, 4.0, turn, until=lambda c: abs(c.last["ATTITUDE"].yaw - math.pi / 2) < 0.05)
    fwd = lambda: send_local(g, VEL_ONLY, frame=BODY_NED, v=(1.5, 0.0, 0.0))  # noqa: E731
    assert stream(g, 4.0, fwd, until=lambda c: abs(c.last["LOCAL_POSITION_NED"].vy - 1.5) < 0.1)
    assert abs(g.last["LOCAL_POSITION_NED"].vx) < 0.2  # forward = east
    x1, y1, z1 = pos(g)
    stream(g, 2.0, lambda: send_local(g, POS_ONLY, p=(x1, y1, z1)))


def test_global_int_position(drone):
    g = drone
    gp = g.last["GLOBAL_POSITION_INT"]
    x0, y0, _ = pos(g)
    lat, lon = gp.lat + 100, gp.lon  # 1e-5 deg north: 1.11 m
    go = lambda: g.conn.mav.set_position_target_global_int_send(  # noqa: E731
        0, 1, 1, GLOBAL_REL, POS_ONLY, lat, lon, 6.0, 0, 0, 0, 0, 0, 0, 0, 0)
    ensure_offboard(g, go)
    assert stream(g, 5.0, go, until=lambda c: abs(c.alt_m() - 6.0) < 0.1 and abs(pos(c)[0] - x0 - 1.113) < 0.1)
    assert abs(pos(g)[1] - y0) < 0.15


def test_bad_type_mask_refused_counted_and_offboard_kept(drone):
    g = drone
    x0, y0, z0 = pos(g)
    good = lambda: send_local(g, POS_ONLY, p=(x0, y0, z0))  # noqa: E731
    ensure_offboard(g, good)
    n_texts = len(g.texts)
    for _ in range(10):  # FORCE with an acceleration (PX4 refuses), then a setpoint with no axis set
        send_local(g, 0b110000111111 | 512, a=(1.0, 0, 0))
        send_local(g, 0b110111111111)
        good()
        g.pump(0.025)
    for _ in range(12):  # keep the good stream up while the last texts arrive: 0.3 s wall is 0.6 s sim
        good()           # at --speed 2, more than COM_OF_LOSS_T (0.5 s) without a setpoint
        g.pump(0.025)
    refusals = [t for t in g.texts[n_texts:] if t.startswith("setpoint rejected")]
    assert refusals and len(refusals) <= 2, refusals  # rate-limited: at most one per sim second
    assert g.mode_name() == "OFFBOARD"
    g.conn.mav.param_request_read_send(1, 1, b"LNK_REJ_SP", -1)
    g.wait(lambda c: "PARAM_VALUE" in c.last and c.last["PARAM_VALUE"].param_id == "LNK_REJ_SP", 3, "LNK_REJ_SP")
    import struct
    assert struct.unpack("<i", struct.pack("<f", g.last["PARAM_VALUE"].param_value))[0] >= 20


def test_switch_attitude_and_back_then_loss_holds(drone):
    g = drone
    x0, y0, z0 = pos(g)
    good = lambda: send_local(g, POS_ONLY, p=(x0, y0, z0))  # noqa: E731
    ensure_offboard(g, good)
    g.conn.mav.param_request_read_send(1, 1, b"HOVER_THR", -1)
    g.wait(lambda c: "PARAM_VALUE" in c.last and c.last["PARAM_VALUE"].param_id == "HOVER_THR", 3, "HOVER_THR")
    hover = g.last["PARAM_VALUE"].param_value
    att = lambda: g.conn.mav.set_attitude_target_send(0, 1, 1, 7, [1, 0, 0, 0], 0, 0, 0, hover)  # noqa: E731
    stream(g, 0.6, att)
    g.last.pop("POSITION_TARGET_LOCAL_NED", None)
    stream(g, 0.6, att)
    assert g.mode_name() == "OFFBOARD"
    assert "POSITION_TARGET_LOCAL_NED" not in g.last  # no position echo on attitude setpoints (as PX4)
    assert abs(g.last["ATTITUDE_TARGET"].thrust - hover) < 1e-3
    assert stream(g, 5.0, good, until=lambda c: math.dist(pos(c), (x0, y0, z0)) < 0.3)
    stream(g, 0.5, good)
    assert g.mode_name() == "OFFBOARD" and "POSITION_TARGET_LOCAL_NED" in g.last
    t0 = time.monotonic()
    g.wait(lambda c: c.mode_name() == "LOITER", 3, "offboard loss -> HOLD")
    assert time.monotonic() - t0 < 1.5
    assert any("offboard lost" in t for t in g.texts)


def test_do_reposition_holds_at_the_new_point(drone):
    g = drone
    g.wait(lambda c: c.mode_name() == "LOITER", 3, "HOLD")
    gp = g.last["GLOBAL_POSITION_INT"]
    x0, y0, _ = pos(g)
    amsl = gp.alt / 1000.0 + 1.0
    g.last.pop("COMMAND_ACK", None)
    g.conn.mav.command_int_send(1, 1, GLOBAL_INT, REPOSITION, 0, 0, -1, 1, 0, NAN, gp.lat, gp.lon + 300, amsl)
    g.wait(lambda c: "COMMAND_ACK" in c.last and c.last["COMMAND_ACK"].command == REPOSITION, 3, "ACK")
    assert g.last["COMMAND_ACK"].result == 0
    east = math.radians(300e-7) * 6378137.0 * math.cos(math.radians(47.397742))
    g.wait(lambda c: abs(pos(c)[1] - y0 - east) < 0.2 and abs(pos(c)[0] - x0) < 0.2, 10, "repositioned")
    assert g.mode_name() == "LOITER"
