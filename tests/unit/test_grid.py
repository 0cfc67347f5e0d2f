"""Grid world: default map, start/goal, spawn, sensors, hits, metrics, generated maps."""

from __future__ import annotations

import numpy as np
import pytest

from simulator.worlds.grid import GridWorld, connected
from simulator.worlds.obstacles import ObstacleError


def test_default_world_free_start_goal_and_path() -> None:
    w = GridWorld({}, n=5, seed=0)
    assert w.grid.shape == (40, 30, 15) and w.grid.cell_m == 2.0
    occ = w.planner_occupancy(only_known=False)
    assert not occ[tuple(w.start_cell)] and not occ[tuple(w.goal_cell)]
    assert connected(occ, w.start_cell, w.goal_cell)
    assert w.obstacles.known.sum() < w.obstacles.count  # one hidden obstacle in the default map


def test_spawn_sensors_hits_metrics() -> None:
    w = GridWorld({"sensing_range_m": 5.0}, n=5, seed=0)
    sp = w.spawn(np.random.default_rng(0))
    assert sp.pos_ned_m.shape == (5, 3) and np.all(sp.pos_ned_m[:, 2] == 0.0)
    np.testing.assert_allclose(sp.pos_ned_m[0, :2], w.start_ned_m[:2])
    pos = np.array([[20.0, 11.5, -5.0], [20.0, 16.0, -5.0], [5.0, 50.0, -28.0], [0, 0, -1], [1, 1, -1]])
    s = w.sensors(0.0, pos, np.zeros((5, 3)), np.random.default_rng(0))
    assert 0 in s["obstacles"] and 2 not in s["obstacles"]
    assert np.linalg.norm(s["obstacles"][0][0] - pos[0]) == pytest.approx(0.5, abs=1e-6)
    h = w.hits(pos, pos, 0.25)
    assert h.hit.tolist() == [False, True, False, False, False] and "col_a" in h.reasons[1]
    w.step(0.0, 0.01, pos, np.zeros((5, 3)))
    assert w.metrics()["min_obstacle_clearance_m"] < 0 and w.truth()["obstacle_clearance_m"].shape == (5,)


def test_generated_map_guarantees_path_and_bad_key() -> None:
    w = GridWorld({"generate": {"seed": 5, "n_columns": 12}}, n=3, seed=0)
    assert connected(w.planner_occupancy(only_known=False), w.start_cell, w.goal_cell)
    with pytest.raises(ObstacleError, match="bogus"):
        GridWorld({"bogus": 1}, n=1, seed=0)


def test_default_map_is_packaged_and_builtin_world_loads() -> None:
    from simulator.worlds.obstacles import load_obstacles
    from simulator.worlds.registry import load_world, make_world

    assert load_obstacles("formation_default.toml").count == 8
    assert load_obstacles("worlds/formation_default.toml").count == 8  # the old path still resolves
    given = load_world("formation")
    w = make_world(given.config, 5, 0, given.source)
    assert w.kind == "grid" and w.obstacles.count == 8 and not w.obstacles.known.all()
