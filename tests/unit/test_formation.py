"""Formation law: repulsion shape, schema, block, and a double-integrator closed loop on the default map."""

from __future__ import annotations

import numpy as np
import pytest

from fleet.controllers.base import VehicleInfo, make
from fleet.controllers.formation import BLOCK_SIZE, repulsion, repulsion_magnitude, validate_params
from fleet.controllers.formation_pointmass import point_mass_step
from simulator.worlds.grid import GridWorld


def test_repulsion_zero_outside_rp_and_grows_near_rs() -> None:
    d = np.array([5.0, 6.0, 4.0, 3.0, 2.0, 1.5, 1.1])
    m = repulsion_magnitude(d, kappa=2.0, r_s=1.0, r_p=5.0)
    assert m[0] == 0.0 and m[1] == 0.0
    assert np.all(np.diff(m[2:]) > 0) and m[-1] > 100 * m[2]
    assert repulsion_magnitude(np.array([0.5]), 2.0, 1.0, 5.0, f_max=7.0)[0] == 7.0
    # the paper's form has no zero at R_p (jump), the continuous one does
    assert repulsion_magnitude(np.array([4.999]), 2.0, 1.0, 5.0, form="paper")[0] > 0.005
    f = repulsion(np.zeros(3), np.array([[2.0, 0.0, 0.0]]), 2.0, 1.0, 5.0)
    assert f[0] < 0 and abs(f[1]) < 1e-12  # pushes away from the obstacle


def test_schema_rejects_bad_keys() -> None:
    with pytest.raises(ValueError, match="gamma3"):
        validate_params({"gamma3": 1.0})
    with pytest.raises(ValueError, match="R_p"):
        validate_params({"R_s_obs_m": 6.0, "R_p_obs_m": 5.0})


def test_closed_loop_point_mass_keeps_formation_without_collisions() -> None:
    n, dt = 5, 0.05
    vi = VehicleInfo(1.3, 25.0)
    shared: dict = {}  # one swarm: the version-0 plan is trained once for the five drones
    ctrls = [make("formation", i, n, {}, vi, shared) for i in range(n)]
    assert len(shared) == 1 and all(c.traj is ctrls[0].traj for c in ctrls)
    world = GridWorld({}, n, 0)  # ground truth incl. the hidden obstacle
    pos = world.spawn(np.random.default_rng(0)).pos_ned_m.copy()
    pos[:, 2] = world.start_ned_m[2]  # start hovering at the start altitude
    vel = np.zeros((n, 3))
    rng = np.random.default_rng(1)
    t_end = ctrls[0].traj.duration_s + ctrls[0].traj_t0 + 20.0
    min_pair, max_err, t = np.inf, 0.0, 0.0
    while t < t_end and max(c.traj_t0 + c.traj.duration_s for c in ctrls[:1]) + 20.0 > t:
        point_mass_step(ctrls, world, t, dt, pos, vel, rng)
        t += dt
        d = np.linalg.norm(pos[:, None] - pos[None], axis=-1) + 1e9 * np.eye(n)
        min_pair = min(min_pair, d.min())
        max_err = max(max_err, max(c.metrics()["formation_err_m"] for c in ctrls))
    assert len(ctrls[0].block()) == BLOCK_SIZE
    assert world.metrics()["min_obstacle_clearance_m"] > 0.25  # drone radius: no collision
    assert min_pair > 1.0
    assert max_err < 5.0  # formation deforms around obstacles but holds
    errs = [c.metrics()["formation_err_m"] for c in ctrls]
    assert max(errs) < 0.5  # re-formed at the goal
    assert np.linalg.norm(pos[0] - world.goal_ned_m) < 2.0
    assert ctrls[0].replans >= 1  # the hidden obstacle forced a replan
    assert len({c.block()[7] for c in ctrls}) == 1  # everybody on the same plan version


def test_scenario_files_load_with_flat_keys_and_wind() -> None:
    from pathlib import Path

    from fleet.scenario import CONTROLLER_SCHEMAS, ScenarioError, load_scenario, parse_scenario

    root = Path(__file__).resolve().parents[2] / "scenarios"
    sc = load_scenario(root / "formation.toml")
    assert sc.controller.name == "formation" and "formation" in CONTROLLER_SCHEMAS
    assert sc.world.kind == "grid" and sc.world.params["wind"]["torque_std_Nm"] == [0.01, 0.01, 0.002]
    assert sc.autopilot["ATT_CTRL"] == 2.0
    p = validate_params({k: v for k, v in sc.controller.params.items() if v is not None})
    assert p["planner"]["gamma"] == 0.8 and p["world"]["shape_cells"] == [40, 30, 15]
    assert p["offsets_ned_m"].shape == (5, 3) and p["planner_id"] == 0
    load_scenario(root / "formation_short.toml")
    with pytest.raises(ScenarioError, match="world"):
        parse_scenario({"world": {"kind": "grid", "cell_m": -1.0}, "controller": {"name": "formation"}})
    with pytest.raises(ScenarioError, match="planner_alpha"):
        parse_scenario({"controller": {"name": "formation", "params": {"planner_alpha": "x"}}})


def test_budgeted_replan_spreads_training_and_matches_direct_replan() -> None:
    from fleet.planners.qlearning import QLearningConfig, QLearningPlanner

    blocked = np.zeros((10, 10, 4), dtype=bool)
    cfg = QLearningConfig(n_walkers=64, seed=3, max_iterations=4000)
    a = QLearningPlanner(blocked, (0, 0, 1), (9, 9, 1), cfg)
    b = QLearningPlanner(blocked, (0, 0, 1), (9, 9, 1), cfg)
    a.train()
    b.train()
    wall = [[5, j, k] for j in range(0, 9) for k in range(4)]
    direct = a.replan(np.array(wall))
    gen = b.replan_steps(np.array(wall))
    n = 0
    while True:
        try:
            next(gen)
            n += 1
        except StopIteration as stop:
            stepped = stop.value
            break
    assert n == stepped.iterations - 1 or n == stepped.iterations  # one yield per iteration
    assert np.array_equal(direct.path, stepped.path) and np.array_equal(a.q_flat, b.q_flat)
