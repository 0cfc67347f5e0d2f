"""Short batch flock on the 6-DOF stack (scenarios/flock8.toml, BELBIC inner loop, 100 Hz control).

8 drones, 20 s of mission: no collision, min distance > 1 m, and the flock follows the leader:
mean_i ||v_i - v_leader|| < 0.8 m/s over the last 5 s (true states, world_truth leader), neighbour
velocity order > 0.9, KCF position error < 1 m. The strict 0.5 m/s all-drone consensus is measured
by bench/bench_flock.py (docs/flocking.md), not asserted here: with the leader sensor's R = 0.5 I the
max over drones keeps crossing 0.5 m/s (noise floor). The metrics are bench_flock's, from the library
(gcs.analysis.flocking.batch_flock_metrics).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fleet.batch import BatchRunner, apply_overrides
from fleet.scenario import load_scenario
from gcs.analysis.flocking import batch_flock_metrics

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def flock8() -> tuple:
    sc, runner = apply_overrides(load_scenario(ROOT / "scenarios" / "flock8.toml"), None)
    br = BatchRunner(sc, 8, 1, runner, 10.0, 0.1)  # bench_flock's run: run_batch's phases, seed 1
    br.takeoff()
    br.start_mission()
    t0 = br.run_mission(20.0)
    res = br.result(20.0, t0, 1.0)
    att = [int(br.sim.autopilot.params[i]["ATT_CTRL"]) for i in range(8)]
    return res, batch_flock_metrics(res, tail_s=5.0, d_max_m=float(sc.controller.params["d_max_m"])), att, br


def test_no_collisions(flock8: tuple) -> None:
    res, m, att, br = flock8
    assert att == [1] * 8 and 1 in br.sim.autopilot.att_ctrls  # BELBIC (the scenario default) really ran
    assert m["collisions"] == 0 and m["crashed"] == 0
    assert m["min_distance_m"] > 1.0


def test_velocity_consensus(flock8: tuple) -> None:
    res, m, _, _ = flock8
    t = res.times - res.mission_start_t_s
    verr = np.linalg.norm(res.vel - res.world_truth["leader_state"][:, None, 3:6], axis=2)
    assert verr[t >= t[-1] - 5.0].mean() < 0.8, m
    assert m["order"] > 0.9, m
    assert m["kcf_error_final_m"] < 1.0, m


def test_fast_paths_equal_reference() -> None:
    """flocking_accel_one / attitude_fast (the per-tick paths) equal flocking_accel / accel_to_attitude."""
    import math

    from fleet.control.accel_to_attitude import accel_to_attitude, attitude_fast
    from fleet.controllers.flocking import FlockingParams, flocking_accel, flocking_accel_one

    rng = np.random.default_rng(0)
    for prm in (FlockingParams(), FlockingParams(potential="near"), FlockingParams(coupling_dt_s=0.02),
                FlockingParams(interaction_tau_s=0.125)):
        for _ in range(50):
            k = int(rng.integers(0, 50))
            qi, pi = rng.normal(0, 30, 3), rng.normal(0, 2, 3)
            qj, pj = rng.normal(0, 40, (k, 3)), rng.normal(0, 2, (k, 3))
            lq, lp, lu = rng.normal(0, 30, 3), rng.normal(0, 2, 3), rng.normal(0, 1, 3)
            g = float(rng.integers(0, 2))
            ref = flocking_accel(qi, pi, qj, pj, lq, lp, lu, g, prm)
            assert np.allclose(flocking_accel_one(qi, pi, qj, pj, lq, lp, lu, g, prm), ref, atol=1e-9)
    for _ in range(200):
        u, yaw = rng.normal(0, 12, 3), float(rng.uniform(-3, 3))
        # the (N, 3) numpy path is the reference for the scalar one
        c = accel_to_attitude(u[None, :], np.array([yaw]), 1.3, 25.7, max_tilt_rad=math.radians(35), min_thrust_N=1.0)
        q, thr, ul = attitude_fast(u, yaw, 1.3, 25.7, 9.81, math.radians(35), 1.0)
        assert np.allclose(c.quat_wxyz[0], q, atol=1e-12) and abs(float(c.thrust_01[0]) - thr) < 1e-12
        assert np.allclose(c.accel_limited_ned_mps2[0], ul, atol=1e-12)
