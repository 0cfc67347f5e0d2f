"""`gcs plan ...`, `gcs goto` and the new `gcs status` columns against one real `sitl run` (2 drones,
--speed 2, module-scoped, the tests run in order): a QGC .plan with 3 waypoints and a fence polygon
is uploaded to both drones (each around its own home), downloaded back, flown (MISSION_ITEM_REACHED
for every item, seen by a pymavlink listener on each drone), paused (HOLD, the drone stops),
resumed, then `gcs goto` moves the drones and `gcs plan clear` empties their lists."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from gcs.plan import load_plan, ned_offset_m, offset_plan
from tests.integration.conftest import Procs, child_env, port_block, start_sitl
from tests.integration.mavclient import Gcs

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[2]
PLAN = REPO / "scenarios" / "plans" / "triangle.plan"
N = 2


class Listener:
    """A pymavlink GCS on one drone, pumped in a thread: every MISSION_ITEM_REACHED, the last of the rest."""

    def __init__(self, port: int, sysid: int) -> None:
        self.gcs = Gcs(port, sysid)
        self.reached: list[int] = []
        self._stop = threading.Event()
        self._lock = threading.RLock()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self) -> None:
        self.gcs.hello()
        self._thread.start()

    def _run(self) -> None:
        g = self.gcs
        while not self._stop.is_set():
            g.heartbeat_if_due()
            m = g.conn.recv_match(blocking=True, timeout=0.05)
            if m is None or m.get_srcSystem() != g.sysid:
                continue
            with self._lock:
                g.last[m.get_type()] = m
                if m.get_type() == "MISSION_ITEM_REACHED":
                    self.reached.append(int(m.seq))

    def get(self, msg_type: str):
        with self._lock:
            return self.gcs.last.get(msg_type)

    def wait(self, pred, timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                if pred(self):
                    return
            time.sleep(0.05)
        raise AssertionError(f"drone {self.gcs.sysid - 1}: timed out waiting for {what}; reached {self.reached}")

    def mode(self) -> tuple[int, int]:
        return (self.get("HEARTBEAT").custom_mode >> 16) & 0xFF, (self.get("HEARTBEAT").custom_mode >> 24) & 0xFF

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.gcs.close()


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    base = port_block(71, N)
    procs = Procs(tmp_path_factory.mktemp("gcs_plan"), child_env())
    listeners: list[Listener] = []
    try:
        start_sitl(procs, base, N, "--no-truth", "--speed", "2")
        listeners = [Listener(base + i, i + 1) for i in range(N)]
        for ln in listeners:
            ln.start()
        yield base, listeners
    finally:
        for ln in listeners:
            ln.close()
        procs.stop_all()


def gcs(base: int, *args: str, timeout_s: float = 20.0) -> subprocess.CompletedProcess:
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


def _speed(ln: Listener) -> float:
    lp = ln.get("LOCAL_POSITION_NED")
    return math.sqrt(lp.vx ** 2 + lp.vy ** 2 + lp.vz ** 2)


def test_upload_and_download_round_trip(rig, tmp_path: Path) -> None:
    base, _ = rig
    bad = tmp_path / "bad.plan"
    bad.write_text(PLAN.read_text().replace('"command": 16', '"comand": 16', 1))
    r = gcs(base, "plan", "upload", str(bad))
    assert r.returncode == 2 and "bad.plan: mission item 2: unknown key 'comand'" in r.stderr, r.stderr

    r = gcs(base, "plan", "upload", str(PLAN), "--drone", "all")
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.count("ACCEPTED - 4 mission, 4 fence, 0 rally item(s)") == N, r.stdout
    r = gcs(base, "plan", "download", str(tmp_path / "got.plan"), "--drone", "all")
    assert r.returncode == 0, r.stdout + r.stderr
    want = load_plan(PLAN)
    for i in range(N):
        got = load_plan(tmp_path / f"got_{i}.plan")
        # each drone got the plan around its own home: HOME_POSITION is the downloaded plannedHomePosition
        n, e = ned_offset_m(*want.planned_home[:2], *got.planned_home[:2])
        assert (round(n, 1), round(e, 1)) == (0.0, 3.0 * i)  # the spawn grid: drone 1 is 3 m east
        moved = offset_plan(want, n, e)
        assert len(got.mission) == 4 and len(got.fence) == 4 and got.rally == []
        for a, b in zip(got.mission + got.fence, moved.mission + moved.fence, strict=True):
            assert (a.command, a.frame, a.seq, a.z, a.param1, a.param2) == (b.command, b.frame, b.seq, b.z,
                                                                            b.param1, b.param2)
            assert abs(a.x - b.x) <= 1 and abs(a.y - b.y) <= 1  # degE7 rounding of the offset


def test_start_pause_resume_status(rig) -> None:
    base, lns = rig
    r = gcs(base, "plan", "start")
    assert r.returncode == 0, r.stdout + r.stderr
    for ln in lns:
        ln.wait(lambda s: 1 in s.reached, 15, "MISSION_ITEM_REACHED 1")
        assert ln.mode() == (4, 4)  # AUTO.MISSION, armed by MISSION_START
    r = gcs(base, "plan", "pause")
    assert r.returncode == 0, r.stdout + r.stderr
    for ln in lns:
        ln.wait(lambda s: s.mode() == (4, 3) and _speed(s) < 0.3, 6, "HOLD and stopped")
    held = [ln.reached[:] for ln in lns]
    time.sleep(1.0)
    assert [ln.reached for ln in lns] == held  # no progress while paused
    r = gcs(base, "plan", "resume")
    assert r.returncode == 0, r.stdout + r.stderr
    for ln in lns:
        ln.wait(lambda s: 3 in s.reached, 15, "MISSION_ITEM_REACHED 3")
        assert sorted(set(ln.reached)) == [0, 1, 2, 3], ln.reached
    r = gcs(base, "status", "--json")
    assert r.returncode == 0, r.stderr
    rows = json.loads(r.stdout)
    assert [(row["mission_seq"], row["mission_total"], row["mode"]) for row in rows] == [(3, 4, "MISSION")] * N
    assert all(row["setpoint"] == "-" for row in rows)  # no offboard setpoint in a mission
    r = gcs(base, "status")
    assert r.returncode == 0 and "wp" in r.stdout and "3/4" in r.stdout, r.stdout


def test_goto_then_clear(rig, tmp_path: Path) -> None:
    base, lns = rig
    r = gcs(base, "goto", "47.3978", "8.5457", "6")  # both drones: around each home (drone 1 3 m east)
    assert r.returncode == 0, r.stdout + r.stderr
    n, e = ned_offset_m(47.397742, 8.545594, 47.3978, 8.5457)
    for i, ln in enumerate(lns):
        def there(s: Listener, i: int = i) -> bool:
            lp = s.get("LOCAL_POSITION_NED")
            return math.dist((lp.x, lp.y, lp.z), (n, e + 3.0 * i, -6.0)) < 0.7 and _speed(s) < 0.5
        ln.wait(there, 15, "the goto point")
    r = gcs(base, "plan", "clear")
    assert r.returncode == 0, r.stdout + r.stderr
    r = gcs(base, "plan", "download", str(tmp_path / "empty.plan"), "--drone", "1")
    assert r.returncode == 0 and "0 mission, 0 fence, 0 rally" in r.stdout, r.stdout + r.stderr
    r = gcs(base, "plan", "resume", "--drone", "0")
    assert r.returncode == 1 and "no valid mission" in r.stdout, r.stdout + r.stderr
