"""The gcs CLI against a real `sitl run --drones 3` (subprocesses only; children killed in finalizers).

Ports: $SWARM_TEST_PORT_BASE or 31000 + (pid % 200) * 20; the MAVLink block must be free.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[2]
N = 3
FIELDS = {"id", "online", "state", "mode", "custom_mode", "armed", "system_status", "pos_ned_m", "alt_m",
          "vel_ned_mps", "speed_mps", "battery_pct", "heartbeat_age_s", "companion", "neighbours", "delivery_ratio",
          "rejected_mavlink", "rejected_bus", "rejected", "mission_seq", "mission_total", "setpoint"}


def _base_port() -> int:
    env = os.environ.get("SWARM_TEST_PORT_BASE")
    base = int(env) if env else 30000 + (os.getpid() % 130) * 20
    for p in range(base, base + N):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            try:
                s.bind(("127.0.0.1", p))
            except OSError:
                pytest.skip(f"UDP port {p} is in use; set SWARM_TEST_PORT_BASE to a free block")
    return base


@pytest.fixture(scope="module")
def sitl():
    base = _base_port()
    proc = subprocess.Popen([sys.executable, "-m", "simulator.cli", "run", "--drones", str(N), "--base-port",
                             str(base), "--no-truth"], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, start_new_session=True)
    try:
        line = proc.stdout.readline()  # the start banner, printed once the endpoints are bound
        if "sitl:" not in line or proc.poll() is not None:
            pytest.fail(f"sitl did not start: {line!r}")
        yield base
    finally:
        try:
            os.killpg(proc.pid, signal.SIGTERM)
            proc.wait(5)
        except (ProcessLookupError, subprocess.TimeoutExpired):
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            proc.wait(5)


def gcs(base: int, *args: str, timeout_s: float = 20.0) -> subprocess.CompletedProcess:
    """Run the gcs CLI as a subprocess in its own session (killed if it outlives timeout_s)."""
    cmd = [sys.executable, "-m", "gcs.cli", *args, "--drones", str(N), "--base-port", str(base)]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        out, err = proc.communicate(timeout=timeout_s)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
    return subprocess.CompletedProcess(cmd, proc.returncode, out, err)


def status(base: int) -> list[dict]:
    r = gcs(base, "status", "--json")
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def test_status_commands_params(sitl: int) -> None:
    base = sitl
    rows = status(base)
    assert [r["id"] for r in rows] == list(range(N))
    for r in rows:
        assert set(r) == FIELDS
        assert r["online"] and r["mode"] in ("HOLD", "POSCTL") and r["armed"] is False
        assert r["state"] == "DISARMED" and r["system_status"] == 3  # MAV_STATE_STANDBY
        assert r["companion"] is False and len(r["pos_ned_m"]) == 3

    r = gcs(base, "takeoff", "5")  # disarmed: refused with the autopilot's reason
    assert r.returncode != 0 and "DENIED" in r.stdout, r.stdout + r.stderr

    r = gcs(base, "arm", "--drone", "all")
    assert r.returncode == 0, r.stdout + r.stderr
    rows = status(base)
    assert all(row["armed"] and row["state"] == "LANDED" for row in rows), rows  # armed, still on the ground

    r = gcs(base, "takeoff", "5")
    assert r.returncode == 0, r.stdout + r.stderr
    deadline = time.monotonic() + 15.0
    alts: list = []
    while time.monotonic() < deadline:
        alts = [row["alt_m"] for row in status(base)]
        if all(a is not None and abs(a - 5.0) < 0.5 for a in alts):
            break
        time.sleep(0.5)
    assert all(a is not None and abs(a - 5.0) < 0.5 for a in alts), alts
    assert {row["state"] for row in status(base)} == {"FLYING"}

    r = gcs(base, "param", "set", "MPC_XY_VEL_MAX", "5.0", "--drone", "0-2")
    assert r.returncode == 0, r.stdout + r.stderr
    r = gcs(base, "param", "get", "MPC_XY_VEL_MAX", "--drone", "1")
    assert r.returncode == 0 and "= 5" in r.stdout, r.stdout + r.stderr
    r = gcs(base, "param", "set", "ATT_CTRL", "9", "--drone", "0")
    assert r.returncode != 0 and "REFUSED" in r.stdout, r.stdout + r.stderr

    r = gcs(base, "land")
    assert r.returncode == 0, r.stdout + r.stderr


def test_mission_without_fleet_fails_in_time(sitl: int) -> None:
    t0 = time.monotonic()
    r = gcs(sitl, "mission", "start", "hover", "--timeout", "2")
    assert r.returncode != 0 and "NO ACK" in r.stdout, r.stdout + r.stderr
    assert time.monotonic() - t0 < 10.0


def test_bad_selection_is_a_usage_error(sitl: int) -> None:
    r = gcs(sitl, "arm", "--drone", "7")
    assert r.returncode == 2 and "outside" in r.stderr


def test_fleet_size_comes_from_the_simulator_without_drones_flag(procs, mav_base_port: int,
                                                                  zenoh_env: dict[str, str]) -> None:
    """`gcs status` with no --drones and no `fleet up`: the size from the simulator's truth stream;
    with no simulator either, drone 0 only and a warning that says so."""
    from tests.integration.conftest import start_sitl

    sim = start_sitl(procs, mav_base_port, 4, "--fleet", "sized")

    def status_rows() -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "gcs.cli", "status", "--json", "--base-port", str(mav_base_port),
                               "--fleet", "sized"], cwd=REPO, capture_output=True, text=True,
                              timeout=60, env=zenoh_env)

    r = status_rows()
    assert r.returncode == 0, r.stderr
    assert [row["id"] for row in json.loads(r.stdout)] == [0, 1, 2, 3]
    sim.send_signal(signal.SIGINT)
    sim.wait(timeout=30)
    r = status_rows()
    assert "drone 0 only (give --drones N)" in r.stderr, r.stderr
