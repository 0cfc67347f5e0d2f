"""The `waypoints` fleet controller in full SITL: `sitl run --speed 2` + `fleet up --scenario
scenarios/waypoints.toml --autostart` (3 drones, companions sending SET_POSITION_TARGET_LOCAL_NED
velocity setpoints), `gcs arm`: every drone takes OFFBOARD on the ground, climbs and passes its 4
waypoints (companion records and truth.npz), `gcs status` shows sp = vel, nothing is rejected."""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from fleet.scenario import load_scenario
from tests.integration.fleetflow import Swarm

pytestmark = pytest.mark.integration
SCENARIO = Path(__file__).resolve().parents[2] / "scenarios" / "waypoints.toml"
N = 3


def _records(run_dir: Path, i: int) -> list[dict]:
    return [json.loads(x) for x in (run_dir / "companions" / f"drone_{i}.jsonl").read_text().splitlines() if x]


def _last(run_dir: Path, i: int) -> dict:
    return _records(run_dir, i)[-1]


def test_waypoints_fleet_flies_every_waypoint(procs, mav_base_port, tmp_path):
    swarm = Swarm(mav_base_port, f"w{os.getpid()}", N, procs.env)
    # real time at 2x and `fleet up --autostart`: the mission starts on the ground and `gcs arm` is all it
    # takes (the Agent asks for OFFBOARD once armed, the first waypoint is a 3 m climb); lockstep plus
    # arm/takeoff/mission start would spend ~25 s of wall time before the first waypoint
    sim = procs.start("sitl", "-m", "simulator.cli", "run", "--drones", str(N), "--base-port", str(swarm.base),
                      "--fleet", swarm.fleet, "--out", str(tmp_path), "--seed", "5", "--speed", "2")
    procs.wait_log(sim, "sitl:", 30)
    up = procs.start("fleet", "-m", "fleet.cli", "up", "--scenario", str(SCENARIO), "--base-port", str(swarm.base),
                     "--fleet", swarm.fleet, "--run-dir", str(tmp_path), "--procs", "1", "--autostart")
    procs.wait_log(up, "companions up", 90)
    r = swarm.gcs("arm")
    assert r.returncode == 0, r.stdout + r.stderr
    # the POSITION_TARGET_LOCAL_NED echo says velocity (retried: a loaded machine may delay the echo)
    swarm.wait_status(lambda rows: all(r["mode"] == "OFFBOARD" and r["setpoint"] == "vel" for r in rows), 15,
                      "OFFBOARD with velocity setpoints")
    deadline = time.monotonic() + 40
    while time.monotonic() < deadline and not all(_last(tmp_path, i)["metrics"].get("wp_reached") == 4
                                                  for i in range(N)):
        time.sleep(0.3)
    recs = [_records(tmp_path, i) for i in range(N)]
    assert [r[-1]["metrics"].get("wp_reached") for r in recs] == [4] * N, [r[-1] for r in recs]
    # the mission start (each drone's waypoint origin) and when the last waypoint was passed
    t_start = [next(x["t_s"] for x in r if x["mission"]) for r in recs]
    t_done = [next(x["t_s"] for x in r if x["metrics"].get("wp_reached") == 4) for r in recs]
    assert all(b - a < 12.0 for a, b in zip(t_start, t_done, strict=True)), (t_start, t_done)  # ~7 s in batch
    sim.send_signal(signal.SIGINT)
    sim.wait(timeout=30)
    metrics = json.loads((tmp_path / "sim_metrics.json").read_text())
    assert metrics["collisions"] == 0
    assert metrics.get("rejected_setpoints", 0) == 0, metrics.get("rejected_setpoints")
    truth = np.load(tmp_path / "truth.npz")
    t, pos = truth["t_s"], truth["pos_ned_m"]
    wps = np.array(load_scenario(SCENARIO).controller.params["waypoints_ned_m"])
    for i in range(N):
        k0 = int(np.searchsorted(t, t_start[i]))
        start = pos[k0, i]
        for w in wps:  # the true path passes each waypoint (0.4 m acceptance, tracking error, start offset)
            d = np.linalg.norm(pos[k0:, i] - (start + w), axis=1).min()
            assert d < 0.8, (i, w, d)
