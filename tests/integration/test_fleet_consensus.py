"""Simulator + 5 real companions (consensus over Zenoh, one host process each) in lockstep; kill -9 one;
compare with batch. And the README's by-hand flow as written (real time, default ring): no collision."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from fleet.batch import run_batch
from fleet.controllers.consensus import drone_slots, slot_offsets
from tests.integration.fleetflow import Swarm, start_mission

pytestmark = pytest.mark.integration
SCENARIO = Path(__file__).resolve().parents[2] / "scenarios" / "consensus5.toml"
N = 5


def ring_error(pos: np.ndarray) -> np.ndarray:
    """Per drone distance (m) from its grid slot around the swarm centroid (scenarios/consensus5.toml)."""
    slots = slot_offsets(N, 5.0, "grid")
    rel = pos - slots
    return np.linalg.norm(rel - rel.mean(axis=0), axis=1)


def test_consensus_fleet_lockstep_kill_and_batch_agreement(procs, mav_base_port, tmp_path):
    swarm = Swarm(mav_base_port, f"t{os.getpid()}", N, procs.env)
    sim, up = start_mission(procs, swarm, SCENARIO, tmp_path, "--seed", "3", fleet_args=("--procs", str(N)))
    # fly 20 s of sim time in formation
    t_start = json.loads((tmp_path / "companions" / "drone_0.jsonl").read_text().splitlines()[-1])["t_s"]

    def sim_time() -> float:
        return json.loads((tmp_path / "companions" / "drone_0.jsonl").read_text().splitlines()[-1])["t_s"]

    deadline = time.monotonic() + 120
    while sim_time() < t_start + 20 and time.monotonic() < deadline:
        time.sleep(0.5)
    rows = swarm.status()
    pos = np.array([r["pos_ned_m"] for r in rows])
    err = ring_error(pos)
    assert np.all(err < 0.7), f"ring error per drone {err}"
    assert np.allclose(-pos[:, 2], 5.0, atol=0.7)
    assert all(r["companion"] and r["neighbours"] == N - 1 for r in rows)

    # kill -9 companion 2: its drone holds, then lands; the others keep their slots
    state = json.loads(next(Path("/tmp").glob(f"swarm-sitl-fleet-{swarm.fleet}-{swarm.base}.json")).read_text())
    assert state["hosts"]["2"]["drones"] == [2]
    os.killpg(int(state["hosts"]["2"]["pid"]), signal.SIGKILL)
    rows = swarm.wait_status(lambda rows: rows[2]["mode"] in ("HOLD", "LAND"), 30, "drone 2 failsafe")
    rows = swarm.wait_status(lambda rows: rows[2]["mode"] == "LAND" or not rows[2]["armed"], 60,
                       "drone 2 landing")
    procs.wait_log(up, "host of drones 2 exited with code -9", 10)  # the supervisor reports the crash
    others = [r for r in rows if r["id"] != 2]
    assert all(r["mode"] == "OFFBOARD" and r["armed"] for r in others)
    assert all(r["alt_m"] > 4.0 for r in others)
    sim.send_signal(signal.SIGINT)
    sim.wait(timeout=30)
    metrics = json.loads((tmp_path / "sim_metrics.json").read_text())
    assert metrics["collisions"] == 0

    # the batch path on the same scenario and seed reaches the same formation
    res = run_batch(SCENARIO, seed=3, duration_s=20.0, takeoff_alt_m=5.0)
    berr = ring_error(res.pos[-1])
    assert np.all(berr < 0.7), f"batch ring error {berr}"
    assert res.to_metrics()["collisions"] == 0
    # both paths put the ring centroid at the same place (spawn and takeoff are the same)
    sitl_centroid = (pos - slot_offsets(N, 5.0, "grid")).mean(axis=0)
    batch_centroid = (res.pos[-1] - slot_offsets(N, 5.0, "grid")).mean(axis=0)
    assert np.linalg.norm(sitl_centroid - batch_centroid) < 1.0, (sitl_centroid, batch_centroid)


def test_readme_flow_flies_to_the_ring_without_collision(procs, mav_base_port, tmp_path, record_property):
    """README "Running the pieces by hand" as written: `sitl run --drones 5 --world empty` (real time),
    `fleet up --drones 5 --controller consensus`, `gcs arm`, `gcs takeoff 10`, `gcs mission start
    consensus`, the gcs commands without --drones as the README types them (they read the fleet's size
    from `fleet up`'s state file; they used to default to drone 0 alone). Issue 12: drones 0 and 4
    crossed paths to their ring slots and collided within 20 s. Now: 0 collisions, the ring formed,
    and the closest approach stays near the assignment's bound."""
    swarm = Swarm(mav_base_port, f"r{os.getpid()}", N, procs.env, gcs_knows_size=True)
    sim, _ = start_mission(procs, swarm, "consensus", tmp_path, "--world", "empty", alt_m=10.0, lockstep=False)
    slots = drone_slots(N, {})  # the default ring, as every companion assigned it

    def ring_err(rows: list[dict]) -> np.ndarray:
        pos = np.array([r["pos_ned_m"] for r in rows])
        rel = pos - slots
        return np.linalg.norm(rel - rel.mean(axis=0), axis=1)

    rows = swarm.wait_status(lambda rows: len(rows) == N and bool(np.all(ring_err(rows) < 0.7)), 60, "the ring")
    time.sleep(10)  # hold it a while (the collision of issue 12 came within 20 s of the start)
    rows = swarm.status()
    assert np.all(ring_err(rows) < 0.7), ring_err(rows)
    assert all(r["mode"] == "OFFBOARD" and r["armed"] for r in rows), rows
    assert np.allclose([r["alt_m"] for r in rows], 10.0, atol=0.7)
    sim.send_signal(signal.SIGINT)
    sim.wait(timeout=30)
    metrics = json.loads((tmp_path / "sim_metrics.json").read_text())
    record_property("min_distance_m", metrics["min_distance_m"])
    print(f"README flow: {metrics['collisions']} collision(s), min distance {metrics['min_distance_m']} m")
    assert metrics["collisions"] == 0, metrics["collision_events"]
    assert metrics["min_distance_m"] > 1.5  # synchronised paths keep >= 2.12 m; tracking error aside


def test_companion_without_drone_times_out_clearly(mav_base_port, zenoh_env):
    r = subprocess.run([sys.executable, "-m", "fleet.cli", "companion", "--id", "0", "--controller", "hover",
                        "--base-port", str(mav_base_port)], capture_output=True, text=True, timeout=120,
                       env={**zenoh_env, "SWARM_COMPANION_CONNECT_TIMEOUT_S": "3"})
    assert r.returncode == 3
    assert f"no heartbeat from drone 0 on udp 127.0.0.1:{mav_base_port}" in r.stderr


def test_fleet_rejects_bad_arguments():
    r = subprocess.run([sys.executable, "-m", "fleet.cli", "up", "--drones", "2", "--controller", "nosuch"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode != 0 and "unknown controller 'nosuch'" in r.stderr
    r = subprocess.run([sys.executable, "-m", "fleet.cli", "up", "--drones", "2", "--controller", "hover",
                        "--dropout", "1.5"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--dropout" in r.stderr
