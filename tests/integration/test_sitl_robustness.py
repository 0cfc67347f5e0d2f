"""Real `sitl run`: fuzzing while flying, offboard attitude tracking, two clients, MAVLink 2 signing."""

from __future__ import annotations

import math
import os
import socket
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from simulator.autopilot.modes import MainMode
from tests.integration.mavclient import Gcs
from tests.unit.test_mavlink_endpoint import _fuzz_datagrams

pytestmark = pytest.mark.integration
ARM, TAKEOFF, SET_MODE = M.MAV_CMD_COMPONENT_ARM_DISARM, M.MAV_CMD_NAV_TAKEOFF, M.MAV_CMD_DO_SET_MODE
FUZZ_FRAMES = int(os.environ.get("SWARM_SITL_FUZZ_FRAMES", "100000"))


def start_sitl(procs, base: int, n: int, *extra: str):
    p = procs.start("sitl", "-m", "simulator.cli", "run", "--drones", str(n), "--base-port", str(base), "--no-truth",
                    *extra)
    procs.wait_log(p, "sitl:", 30)
    return p


def fly_to_hold(g: Gcs, alt_m: float = 5.0) -> None:
    g.hello()
    assert g.command(ARM, 1) == 0
    assert g.command(TAKEOFF, 0, 0, 0, math.nan, 0, 0, alt_m) == 0
    g.wait(lambda c: abs(c.alt_m() - alt_m) < 0.5 and c.mode_name() == "LOITER", 60, f"{alt_m} m and HOLD")


def test_fuzz_while_flying_then_offboard_attitude_tracking(procs, mav_base_port):
    sim = start_sitl(procs, mav_base_port, 1)
    g = Gcs(mav_base_port, 1)
    g2 = Gcs(mav_base_port, 1)  # a second client on the same endpoint
    try:
        fly_to_hold(g)
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            for k, dgram in enumerate(_fuzz_datagrams(FUZZ_FRAMES, seed=11)):
                tx.sendto(dgram, ("127.0.0.1", mav_base_port))
                if k % 2000 == 1999:
                    time.sleep(0.005)  # let the simulator keep up (UDP would drop the rest)
        finally:
            tx.close()
        assert sim.poll() is None, "simulator survived the fuzzing"
        g.pump(2.0)
        assert g.armed() and abs(g.alt_m() - 5.0) < 0.5 and g.mode_name() == "LOITER"
        # rejected frames are counted and visible as read-only parameters
        g.conn.mav.param_request_read_send(1, 1, b"LNK_BAD_CRC", -1)
        g.wait(lambda c: "PARAM_VALUE" in c.last and c.last["PARAM_VALUE"].param_id == "LNK_BAD_CRC", 10,
               "LNK_BAD_CRC")

        # offboard attitude tracking: stream a 0.15 rad roll setpoint at hover thrust
        hover = 1.3 * 9.81 / 25.652
        q_roll = [math.cos(0.075), math.sin(0.075), 0.0, 0.0]

        g2_types: set[str] = set()

        def stream(seconds: float, q) -> list[float]:
            rolls = []
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                lp = g.last.get("LOCAL_POSITION_NED")
                tb = lp.time_boot_ms if lp is not None else 0
                g.conn.mav.set_attitude_target_send(tb, 1, 1, 7, q, 0, 0, 0, hover)
                g.pump(0.02)
                m2 = g2.conn.recv_match(blocking=False)  # the second client reads its own copy of the stream
                while m2 is not None:
                    g2_types.add(m2.get_type())
                    m2 = g2.conn.recv_match(blocking=False)
                if "ATTITUDE" in g.last:
                    rolls.append(g.last["ATTITUDE"].roll)
            return rolls

        g2.hello()
        stream(1.0, [1.0, 0, 0, 0])
        assert g.command(SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MainMode.OFFBOARD, 0) == 0
        stream(1.2, [1.0, 0, 0, 0])  # keep streaming (a pause over COM_OF_LOSS_T fails safe); HEARTBEAT is 1 Hz
        assert g.mode_name() == "OFFBOARD", g.texts
        rolls = stream(1.5, q_roll)
        assert g.mode_name() == "OFFBOARD"
        assert abs(np.median(rolls[-20:]) - 0.15) < 0.03, f"roll tracks the setpoint: {rolls[-5:]}"
        rolls = stream(0.5, [1.0, 0, 0, 0])
        # a NaN setpoint is refused and never reaches the physics
        g.conn.mav.set_attitude_target_send(0, 1, 1, 7, [math.nan] * 4, 0, 0, 0, hover)
        rolls = stream(0.5, [1.0, 0, 0, 0])
        assert max(abs(r) for r in rolls) < 0.1, np.round(rolls, 3)
        assert g.mode_name() == "OFFBOARD"
        assert {"ATTITUDE", "LOCAL_POSITION_NED", "HEARTBEAT"} <= g2_types, "the second client gets telemetry too"
    finally:
        g.close()
        g2.close()


def test_signing_refuses_unsigned_commands(procs, mav_base_port, tmp_path):
    key = bytes(range(32))
    (tmp_path / "key").write_text(key.hex())
    start_sitl(procs, mav_base_port, 1, "--signing-key", str(tmp_path / "key"))
    plain = Gcs(mav_base_port, 1)
    signed = Gcs(mav_base_port, 1)
    signed.conn.setup_signing(key, sign_outgoing=True)
    try:
        plain.hello()  # HEARTBEAT is allowed unsigned; the telemetry it gets back is signed
        plain.conn.mav.command_long_send(1, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0)
        plain.pump(1.0)
        assert "COMMAND_ACK" not in plain.last, "an unsigned command gets no answer"
        signed.hello()
        assert signed.command(ARM, 1) == 0
        signed.wait(lambda c: c.armed(), 5, "armed by the signed client")
        assert signed.last["HEARTBEAT"].get_signed()
    finally:
        plain.close()
        signed.close()
