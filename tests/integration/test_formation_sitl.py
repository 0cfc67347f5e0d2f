"""Lockstep SITL + 5 real formation companions (paper 002) on the short map: the shape holds, no collisions.

sitl run --world scenarios/formation_short.toml --lockstep --param ATT_CTRL=2 (ESO attitude, wind torque
gusts from [world.wind]) + fleet up --scenario; arm / takeoff / mission start via `python -m gcs.cli`.
The obstacle sensor reaches the companions as OBSTACLE_DISTANCE_3D (their min_sensed_obstacle_m metric).
"""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from gcs.analysis.formation import formation_error
from tests.integration.fleetflow import Swarm, start_mission

pytestmark = pytest.mark.integration
SCENARIO = Path(__file__).resolve().parents[2] / "scenarios" / "formation_short.toml"
N = 5
OFFSETS = np.array([[0.0, 0.0, 0.0], [-3.0, -3.0, 0.0], [-3.0, 3.0, 0.0], [3.0, -3.0, 0.0], [3.0, 3.0, 0.0]])
GOAL_NED_M = np.array([27.0, 17.0, -5.0])  # goal cell [13, 8, 2] of 2 m cells
FLY_S = 22.0  # sim seconds after OFFBOARD: 2 s delay + ~15.7 s leader trajectory + settling


def _records(run_dir: Path, i: int) -> list[dict]:
    p = run_dir / "companions" / f"drone_{i}.jsonl"
    return [json.loads(x) for x in p.read_text().splitlines() if x.strip()] if p.exists() else []


def test_formation_short_lockstep_sitl_keeps_shape(procs, mav_base_port, tmp_path):
    swarm = Swarm(mav_base_port, f"f{os.getpid()}", N, procs.env)
    sim, up = start_mission(procs, swarm, SCENARIO, tmp_path, "--world", str(SCENARIO), "--param", "ATT_CTRL=2",
                            "--seed", "0")
    t0 = _records(tmp_path, 0)[-1]["t_s"]
    deadline = time.monotonic() + 90
    while _records(tmp_path, 0)[-1]["t_s"] < t0 + FLY_S and time.monotonic() < deadline:
        time.sleep(0.5)
    rows = swarm.status()
    assert all(r["mode"] == "OFFBOARD" and r["armed"] for r in rows), rows
    sim.send_signal(signal.SIGINT)
    sim.wait(timeout=30)

    metrics = json.loads((tmp_path / "sim_metrics.json").read_text())
    assert metrics["collisions"] == 0, metrics.get("collision_events")
    assert metrics["world"]["min_obstacle_clearance_m"] > 1.0
    truth = np.load(tmp_path / "truth.npz")
    t, pos = truth["t_s"], truth["pos_ned_m"]
    fly = t >= t0
    assert fly.sum() > 50, "too little flight recorded"
    err = formation_error({"times": t[fly], "pos": pos[fly], "offsets_ned_m": OFFSETS})
    assert err.max() < 1.5, f"max formation (shape) error {err.max():.2f} m"
    assert np.sqrt(np.mean(err**2)) < 0.6
    d = np.linalg.norm(pos[fly][:, :, None] - pos[fly][:, None], axis=-1) + 1e9 * np.eye(N)
    assert d.min() > 2.0, f"min inter-drone distance {d.min():.2f} m"
    assert np.linalg.norm(pos[-1, 0] - GOAL_NED_M) < 3.0, f"leader slot at {pos[-1, 0]}, goal {GOAL_NED_M}"
    # the obstacle sensor reached the companions (OBSTACLE_DISTANCE_3D -> Observation.sensors["obstacles"])
    sensed = [rec["metrics"].get("min_sensed_obstacle_m") for i in range(N) for rec in _records(tmp_path, i)[-1:]]
    assert any(s is not None and np.isfinite(s) and s < 10.0 for s in sensed), sensed
    # every companion on the same plan version
    assert len({rec["block"][7] for i in range(N) for rec in _records(tmp_path, i)[-1:]}) == 1
