"""Q-learning planner: action set, optimality on a small known grid, replanning."""

from __future__ import annotations

import numpy as np

from fleet.planners.qlearning import (
    ACTION_LENGTHS,
    ACTIONS,
    QLearningConfig,
    QLearningPlanner,
    reference_shortest_path,
)


def small_grid() -> tuple[np.ndarray, tuple[int, int, int], tuple[int, int, int]]:
    """12 x 10 x 4 grid, a wall across north index 6 with a gap at the east edge."""
    blocked = np.zeros((12, 10, 4), dtype=bool)
    blocked[6, :7, :] = True
    return blocked, (1, 1, 1), (10, 2, 2)


def test_action_set_complete_and_unique() -> None:
    assert ACTIONS.shape == (26, 3)
    assert len({tuple(a) for a in ACTIONS}) == 26
    assert not np.any(np.all(ACTIONS == 0, axis=1))
    assert set(np.unique(ACTIONS)) == {-1, 0, 1}
    assert sorted(np.round(ACTION_LENGTHS**2).astype(int).tolist()) == [1] * 6 + [2] * 12 + [3] * 8


def test_undiscounted_q_learning_matches_dijkstra_cost() -> None:
    blocked, s, g = small_grid()
    cfg = QLearningConfig(gamma=1.0, n_walkers=512, proximity_weight=1.0, proximity_m=2.0, seed=1)
    pl = QLearningPlanner(blocked, s, g, cfg)
    res = pl.train()
    ref_cost, ref_path = reference_shortest_path(pl)
    assert res.converged and res.path is not None and ref_path is not None
    assert tuple(res.path[0]) == s and tuple(res.path[-1]) == g
    assert not blocked[tuple(res.path.T)].any()
    assert np.all(np.abs(np.diff(res.path, axis=0)).max(axis=1) == 1)  # one-cell moves only
    assert abs(res.path_cost - ref_cost) < 1e-9


def test_paper_discount_finds_min_step_path_and_cost_optimal_without_proximity() -> None:
    blocked, s, g = small_grid()
    cfg = QLearningConfig(n_walkers=512, proximity_weight=0.0, seed=2)  # alpha 0.1, zeta 0.8, eps 0.1
    pl = QLearningPlanner(blocked, s, g, cfg)
    res = pl.train()
    ref_cost, _ = reference_shortest_path(pl)
    assert res.converged and res.path is not None
    # with zeta = 0.8 the goal term dominates: fewest moves first; here that is also cost-optimal
    assert abs(res.path_cost - ref_cost) < 1e-9
    assert res.episodes > 0


def test_zero_init_also_converges_to_goal() -> None:
    blocked, s, g = small_grid()
    pl = QLearningPlanner(blocked, s, g, QLearningConfig(init="zero", n_walkers=512, seed=3))
    res = pl.train()
    assert res.path is not None and tuple(res.path[-1]) == g


def test_replan_avoids_new_obstacle_and_warm_starts() -> None:
    blocked, s, g = small_grid()
    pl = QLearningPlanner(blocked, s, g, QLearningConfig(n_walkers=512, proximity_weight=0.0, seed=4))
    first = pl.train()
    assert first.path is not None
    q_before = pl.q.copy()
    # close the east gap except a hole on the top level
    new = np.array([[6, j, k] for j in range(7, 10) for k in range(3)])
    res = pl.replan(new)
    assert res.path is not None and tuple(res.path[-1]) == g
    assert not pl.blocked[tuple(res.path.T)].any()
    assert any(tuple(c) == tuple(c2) for c in res.path for c2 in [[6, j, 3] for j in range(7, 10)])
    ref_cost, _ = reference_shortest_path(pl)
    assert abs(res.path_cost - ref_cost) < 1e-9
    assert np.shares_memory(pl.q, pl.q_flat) and not np.array_equal(q_before, pl.q)
