"""SITL over real UDP: a pymavlink GCS and real companion processes fly real simulated drones."""

from __future__ import annotations

import os
import signal
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from tests.integration.conftest import start_sitl
from tests.integration.mavclient import Gcs

pytestmark = pytest.mark.integration

ARM, TAKEOFF, LAND, SET_MODE = (M.MAV_CMD_COMPONENT_ARM_DISARM, M.MAV_CMD_NAV_TAKEOFF, M.MAV_CMD_NAV_LAND,
                              M.MAV_CMD_DO_SET_MODE)


def test_takeoff_offboard_and_setpoint_loss_failsafe(procs, mav_base_port):
    n = 2
    start_sitl(procs, mav_base_port, n, "--speed", "2")  # the checks are on sim events; twice real time saves CI time
    gcs = [Gcs(mav_base_port + i, i + 1) for i in range(n)]
    try:
        for g in gcs:
            hb = g.hello()
            assert hb.type == 2 and hb.autopilot == 12  # quadrotor, PX4 custom modes
            assert g.mode_name() == "LOITER"
        for g in gcs:
            assert g.command(ARM, 1) == 0
            assert g.command(TAKEOFF, 0, 0, 0, float("nan"), 0, 0, 5.0) == 0
        for g in gcs:
            g.wait(lambda c: abs(c.alt_m() - 5.0) < 0.5 and c.mode_name() == "LOITER", 60, "5 m and HOLD")
        # companion 0 flies OFFBOARD (hover controller, autostart)
        comp = procs.start("comp0", "-m", "fleet.cli", "companion", "--id", "0", "--drones", str(n),
                           "--controller", "hover", "--base-port", str(mav_base_port), "--autostart")
        procs.wait_log(comp, "READY", 30)
        gcs[0].wait(lambda c: c.mode_name() == "OFFBOARD", 10, "OFFBOARD")
        gcs[0].pump(1.5)
        assert abs(gcs[0].alt_m() - 5.0) < 0.5, "hover controller holds altitude through SET_ATTITUDE_TARGET"
        # kill -9 the companion: hold, then land, then auto-disarm; drone 1 untouched
        os.killpg(comp.pid, signal.SIGKILL)
        t_kill = time.monotonic()
        gcs[0].wait(lambda c: c.mode_name() == "LOITER", 5, "failsafe HOLD")
        assert time.monotonic() - t_kill < 2.5
        gcs[0].wait(lambda c: c.mode_name() == "LAND", 10, "failsafe LAND")
        gcs[0].wait(lambda c: not c.armed() and c.alt_m() < 0.2, 30, "landed and disarmed")
        assert any("offboard lost" in t for t in gcs[0].texts)
        gcs[1].pump(0.5)
        assert gcs[1].armed() and abs(gcs[1].alt_m() - 5.0) < 0.5
        assert gcs[1].command(LAND) == 0
    finally:
        for g in gcs:
            g.close()


def test_bad_arguments_and_port_in_use(procs, mav_base_port):
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "simulator.cli", "run", "--drones", "0"], capture_output=True,
                       text=True, timeout=30)
    assert r.returncode == 2 and "must be at least 1" in r.stderr
    r = subprocess.run([sys.executable, "-m", "simulator.cli", "run", "--world", "nosuchworld"],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "unknown world 'nosuchworld'" in r.stderr
    start_sitl(procs, mav_base_port, 1, "--no-truth")
    r = subprocess.run([sys.executable, "-m", "simulator.cli", "run", "--base-port", str(mav_base_port), "--no-truth"],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and str(mav_base_port) in r.stderr


def test_eso_disturbance_estimate_and_rtf_in_telemetry(procs, mav_base_port):
    start_sitl(procs, mav_base_port, 1, "--param", "ATT_CTRL=2", "--no-truth")
    g = Gcs(mav_base_port, 1)
    try:
        g.hello()
        assert g.command(ARM, 1) == 0
        assert g.command(TAKEOFF, 0, 0, 0, float("nan"), 0, 0, 3.0) == 0
        g.wait(lambda c: "DEBUG_VECT" in c.last and c.last["DEBUG_VECT"].name == "ESO_D", 20, "ESO_D")
        g.wait(lambda c: "NAMED_VALUE_FLOAT" in c.last and c.last["NAMED_VALUE_FLOAT"].name == "RTF"
               and c.last["NAMED_VALUE_FLOAT"].value > 0, 20, "RTF > 0")
        dv = g.last["DEBUG_VECT"]
        assert all(abs(v) < 1.0 for v in (dv.x, dv.y, dv.z))  # N m: a hover has no large disturbance
    finally:
        g.close()
