"""MAVProxy as a user types it (commands on its stdin once it has detected the vehicle) against one real
`sitl run`: no "fence breach" on connect, `wp load` uploads a QGC WPL file, `wp list` reads it back,
`long MISSION_START` arms and flies it to "Mission finished". Twice real time, one test (~12 s).

MAVProxy's `--cmd "wp load ..."` runs before the vehicle is detected and its loader is reset on
detection, so typed commands are the way (docs/mavlink.md "Stock clients").
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

import pytest

from tests.integration.conftest import Procs, child_env, port_block, start_sitl

pytest.importorskip("MAVProxy")
pytestmark = pytest.mark.integration

# three waypoints 5 m apart at 3 m above home (PX4 flies item 0 too: no ArduPilot home item)
WPL = """QGC WPL 110
0\t1\t3\t16\t0\t1\t0\t0\t47.3977869\t8.545594\t3.0\t1
1\t0\t3\t16\t0\t1\t0\t0\t47.3977869\t8.5456603\t3.0\t1
2\t0\t3\t16\t0\t1\t0\t0\t47.397742\t8.5456603\t3.0\t1
"""


class MavProxy:
    """mavproxy.py on a pipe: `type` sends a command line, `wait` waits for a line of its output."""

    def __init__(self, port: int, cwd: str) -> None:
        self.lines: list[str] = []
        self.p = subprocess.Popen([sys.executable, "-u", "-m", "MAVProxy.mavproxy",
                                   f"--master=udpout:127.0.0.1:{port}", "--no-state"],
                                  stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                  text=True, bufsize=1, cwd=cwd, start_new_session=True)
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.p.stdout:
            self.lines.append(line.rstrip())

    def type(self, line: str) -> None:
        self.p.stdin.write(line + "\n")
        self.p.stdin.flush()

    def wait(self, text: str, timeout_s: float) -> str:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for ln in list(self.lines):
                if text in ln:
                    return ln
            time.sleep(0.05)
        raise AssertionError(f"MAVProxy never printed {text!r}:\n" + "\n".join(self.lines[-40:]))

    def close(self) -> None:
        if self.p.poll() is None:
            os.killpg(self.p.pid, signal.SIGTERM)
            try:
                self.p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                os.killpg(self.p.pid, signal.SIGKILL)
                self.p.wait(timeout=5)


@pytest.fixture
def sitl_port(tmp_path):
    base = port_block(73)
    procs = Procs(tmp_path, child_env(1000))
    try:
        start_sitl(procs, base, 1, "--no-truth", "--speed", "2")
        yield base
    finally:
        procs.stop_all()


def test_wp_load_list_and_fly(sitl_port, tmp_path):
    (tmp_path / "m.txt").write_text(WPL)
    mp = MavProxy(sitl_port, str(tmp_path))
    try:
        mp.wait("Detected vehicle 1:1", 15)
        mp.wait("GPS lock", 5)  # telemetry flowing: SYS_STATUS has been seen by now
        time.sleep(1.2)  # > one SYS_STATUS period (1 Hz of sim time at 2x)
        assert not [ln for ln in mp.lines if "fence breach" in ln]
        mp.type("wp load m.txt")
        mp.wait("Got MISSION_ACK: TYPE_MISSION: ACCEPTED", 5)
        mp.type("wp list")
        mp.wait("Requesting 3 waypoints", 5)
        last = mp.wait("16 3 47.3977420000 8.5456603000 3.000000", 5)
        listed = [ln for ln in mp.lines if ln.startswith("16 3 ")]
        assert [ln.split()[2:5] for ln in listed[-3:]] == [
            ["47.3977869000", "8.5455940000", "3.000000"], ["47.3977869000", "8.5456603000", "3.000000"],
            ["47.3977420000", "8.5456603000", "3.000000"]], last
        mp.type("long MISSION_START 0 0")
        mp.wait("Got COMMAND_ACK: MISSION_START: ACCEPTED", 5)
        mp.wait("waypoint 2", 15)  # MAVProxy's line for MISSION_CURRENT 2
        mp.wait("AP: Mission finished, loitering", 10)
        assert not [ln for ln in mp.lines if "not supported" in ln or "fence breach" in ln]
    finally:
        mp.close()
