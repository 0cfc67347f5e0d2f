"""A crash in a real `sitl run` is visible when it happens (issue 12), and `gcs watch` notices a
simulator killed with SIGKILL within 2 s.

Two neighbouring spawn drones (0 at (0, 0), 1 at (0, 3) m) take off to 5 m and are flown into each
other with OFFBOARD attitude setpoints from pymavlink; drone 2 stays on the ground, disarmed.
"""

from __future__ import annotations

import json
import math
import os
import re
import signal
import subprocess
import sys
import threading
import time

import pytest

from gcs.link import M
from tests.integration.mavclient import Gcs
from tests.integration.test_gcs_cli import REPO, N, gcs
from tests.integration.test_sitl_robustness import SET_MODE, fly_to_hold, start_sitl

pytestmark = pytest.mark.integration

HOVER_THR = 1.3 * 9.81 / 25.652  # default airframe: weight / max thrust
TILT_RAD = 0.2


def tilt_toward(dx_n: float, dy_e: float, tilt_rad: float) -> list[float]:
    """Attitude quaternion (wxyz, yaw 0) whose thrust leans toward the NED direction (dx_n, dy_e)."""
    norm = math.hypot(dx_n, dy_e)
    ux, uy = dx_n / norm, dy_e / norm
    ax, ay = uy, -ux  # rotation axis: north needs nose down (negative pitch), east right wing down
    h = 0.5 * tilt_rad
    return [math.cos(h), ax * math.sin(h), ay * math.sin(h), 0.0]


def stream_until(gs: list[Gcs], q: list[list[float]], thrust: float, seconds: float, stop=None) -> bool:
    """Stream SET_ATTITUDE_TARGET to every drone at ~50 Hz for `seconds` or until stop()."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        for g, qi in zip(gs, q, strict=True):
            lp = g.last.get("LOCAL_POSITION_NED")
            g.conn.mav.set_attitude_target_send(lp.time_boot_ms if lp is not None else 0, g.sysid, 1, 7, qi,
                                                0, 0, 0, thrust)
        for g in gs:
            g.pump(0.01)
        if stop is not None and stop():
            return True
    return False


def test_collision_statustext_heartbeat_status_and_lost_link(procs, mav_base_port):
    assert N == 3
    sim = start_sitl(procs, mav_base_port, N)
    gs = [Gcs(mav_base_port + i, i + 1) for i in range(2)]
    try:
        for g in gs:
            fly_to_hold(g, 5.0)
        for g in gs:
            g.pump(0.2)
        p = [g.last["LOCAL_POSITION_NED"] for g in gs]
        d = (p[1].x - p[0].x, p[1].y - p[0].y)
        assert 2.5 < math.hypot(*d) < 3.5, d  # the spawn grid's 3 m
        level = [[1.0, 0.0, 0.0, 0.0]] * 2
        stream_until(gs, level, HOVER_THR, 0.6)  # setpoints stream COM_OF_STRM_T before OFFBOARD
        for g in gs:
            assert g.command(SET_MODE, 1, 6, 0) == 0
        assert stream_until(gs, level, HOVER_THR, 3.0,
                            stop=lambda: all(g.mode_name() == "OFFBOARD" for g in gs)), [g.texts for g in gs]

        def crashed() -> bool:
            return all(any(sev == M.MAV_SEVERITY_CRITICAL and "CRASH" in t for sev, t in g.statustexts) for g in gs)

        toward = [tilt_toward(d[0], d[1], TILT_RAD), tilt_toward(-d[0], -d[1], TILT_RAD)]
        t0 = time.monotonic()
        assert stream_until(gs, toward, HOVER_THR / math.cos(TILT_RAD), 8.0, stop=crashed), \
            [g.statustexts for g in gs]
        speeds = []
        for i, g in enumerate(gs):
            crit = [t for sev, t in g.statustexts if sev <= M.MAV_SEVERITY_CRITICAL]
            assert len(crit) == 1, crit  # once per crash
            m = re.fullmatch(rf"CRASH: collision with drone {1 - i} at (\d+\.\d) m/s", crit[0])
            assert m, crit
            speeds.append(float(m.group(1)))
        assert speeds[0] == speeds[1] and 1.0 < speeds[0] < 10.0, speeds
        # the heartbeat (1 Hz) says EMERGENCY within about a second
        for g in gs:
            g.wait(lambda c: c.last["HEARTBEAT"].system_status == M.MAV_STATE_EMERGENCY, 3.0, "EMERGENCY")
            assert not g.armed()
        print(f"crash seen {time.monotonic() - t0:.2f} s after the tilt, {speeds[0]} m/s")
        # the simulator said so at once, with sim time
        log = procs.log(sim)
        want = rf"sitl: t = \d+\.\d{{3}} s: CRASH drones 0 and 1 collided at {speeds[0]} m/s, crashed"
        assert re.search(want, log), log[-2000:]

        r = gcs(mav_base_port, "status", "--json")
        rows = {row["id"]: row for row in json.loads(r.stdout)}
        assert r.returncode == 0, r.stderr
        assert [rows[i]["state"] for i in range(N)] == ["CRASHED", "CRASHED", "DISARMED"], rows
        assert rows[0]["system_status"] == M.MAV_STATE_EMERGENCY and rows[2]["system_status"] == M.MAV_STATE_STANDBY
        r = gcs(mav_base_port, "status")
        assert r.stdout.count("CRASHED") == 2 and "DISARMED" in r.stdout, r.stdout
    finally:
        for g in gs:
            g.close()

    # kill -9 of the simulator: `gcs watch` reports the lost link within 2 s and exits (code 1)
    watch = subprocess.Popen([sys.executable, "-m", "gcs.cli", "watch", "--drones", str(N), "--base-port",
                              str(mav_base_port), "--rate", "4"], cwd=REPO, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True, start_new_session=True)
    err_lines: list[tuple[float, str]] = []  # (monotonic time read, line)
    reader = threading.Thread(target=lambda: err_lines.extend((time.monotonic(), ln) for ln in watch.stderr),
                              daemon=True)
    reader.start()
    try:
        time.sleep(3.0)  # connected, a few refreshes
        assert watch.poll() is None, watch.communicate()
        os.killpg(sim.pid, signal.SIGKILL)
        t_kill = time.monotonic()
        out = watch.stdout.read()
        watch.wait(timeout=10)
        exited = time.monotonic() - t_kill
        reader.join(5)
    finally:
        if watch.poll() is None:
            os.killpg(watch.pid, signal.SIGKILL)
            watch.wait(5)
    lost = [t for t, ln in err_lines if "link lost to every drone" in ln]
    assert watch.returncode == 1 and lost, (watch.returncode, err_lines, out[-2000:])
    reported = lost[0] - t_kill
    assert reported < 2.0, f"watch reported the dead simulator after {reported:.2f} s"
    assert "LOST" in out, out[-3000:]
    print(f"gcs watch reported the lost link {reported:.2f} s after kill -9 of the simulator, exited after "
          f"{exited:.2f} s")
