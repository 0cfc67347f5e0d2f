"""Companion hosts (`fleet up --procs K`): real simulator, real host processes, real UDP and Zenoh.

A killed host fails safe exactly the drones it hosted (offboard-loss failsafe: HOLD), the others
fly on; a killed supervisor takes its hosts with it (PR_SET_PDEATHSIG).
"""

from __future__ import annotations

import json
import os
import signal
import tempfile
import time
from pathlib import Path

import pytest

from tests.integration.fleetflow import Swarm

pytestmark = pytest.mark.integration


def _state(fleet: str, base: int) -> dict:
    return json.loads((Path(tempfile.gettempdir()) / f"swarm-sitl-fleet-{fleet}-{base}.json").read_text())


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(")")[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


def _fly(procs, swarm: Swarm, run_dir: Path, k: int):
    sim = procs.start("sitl", "-m", "simulator.cli", "run", "--drones", str(swarm.n), "--base-port", str(swarm.base),
                      "--lockstep", "--fleet", swarm.fleet, "--out", str(run_dir))
    procs.wait_log(sim, "sitl:", 30)
    up = procs.start("fleet", "-m", "fleet.cli", "up", "--drones", str(swarm.n), "--controller", "hover",
                     "--procs", str(k), "--base-port", str(swarm.base), "--fleet", swarm.fleet,
                     "--run-dir", str(run_dir))
    procs.wait_log(up, "companions up", 90)
    assert f"in {k} host process(es)" in procs.log(up)
    assert swarm.gcs("arm").returncode == 0
    assert swarm.gcs("takeoff", "4").returncode == 0
    swarm.wait_status(lambda rows: all(r["mode"] == "HOLD" and r["alt_m"] > 3.5 for r in rows), 90, "holding at 4 m")
    r = swarm.gcs("mission", "start", "hover")
    assert r.returncode == 0, r.stdout + r.stderr
    swarm.wait_status(lambda rows: all(r["mode"] == "OFFBOARD" for r in rows), 30, "OFFBOARD")
    return sim, up


def test_killed_host_fails_safe_only_its_drones(procs, mav_base_port, zenoh_env, tmp_path):
    swarm = Swarm(mav_base_port, f"hosts{mav_base_port}", 4, zenoh_env)
    sim, up = _fly(procs, swarm, tmp_path / "run", 2)
    hosts = _state(swarm.fleet, swarm.base)["hosts"]
    assert {h: v["drones"] for h, v in hosts.items()} == {"0": [0, 1], "2": [2, 3]}
    rows = swarm.status()
    assert all(r["companion"] and r["neighbours"] == 3 for r in rows), rows  # one bus across the two hosts
    os.kill(hosts["2"]["pid"], signal.SIGKILL)
    t0 = time.monotonic()
    # the failsafe chain: HOLD after COM_OF_LOSS_T, LAND after COM_OBL_HOLD_T (lockstep runs it fast)
    rows = swarm.wait_status(lambda rows: all(rows[i]["mode"] in ("HOLD", "LAND") for i in (2, 3)), 20,
                             "drones 2 and 3 in the offboard-loss failsafe")
    assert time.monotonic() - t0 < 20
    assert rows[0]["mode"] == "OFFBOARD" and rows[1]["mode"] == "OFFBOARD", rows  # the other host flies on
    assert all(rows[i]["armed"] and rows[i]["alt_m"] > 3.0 for i in (0, 1)), rows
    assert not rows[2]["companion"] and not rows[3]["companion"]
    log = procs.log(sim)
    assert "collision" not in log.replace("0 collision(s)", ""), log[-2000:]
    procs.wait_log(up, "host of drones 2-3 exited with code -9", 10)
    assert sim.poll() is None and up.poll() is None


def test_killed_supervisor_takes_its_hosts(procs, mav_base_port, zenoh_env, tmp_path):
    base = mav_base_port + 20
    sim = procs.start("sitl", "-m", "simulator.cli", "run", "--drones", "3", "--base-port", str(base),
                      "--fleet", f"orph{base}", "--out", str(tmp_path / "run"))
    procs.wait_log(sim, "sitl:", 30)
    up = procs.start("fleet", "-m", "fleet.cli", "up", "--drones", "3", "--controller", "hover", "--procs", "3",
                     "--base-port", str(base), "--fleet", f"orph{base}", "--run-dir", str(tmp_path / "run"))
    procs.wait_log(up, "companions up", 90)
    pids = [h["pid"] for h in _state(f"orph{base}", base)["hosts"].values()]
    assert len(pids) == 3 and all(_alive(p) for p in pids)
    os.kill(up.pid, signal.SIGKILL)
    deadline = time.monotonic() + 5
    while any(_alive(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(_alive(p) for p in pids), "companion hosts outlived their supervisor"
    (Path(tempfile.gettempdir()) / f"swarm-sitl-fleet-orph{base}-{base}.json").unlink(missing_ok=True)
