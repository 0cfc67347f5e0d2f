"""Benchmark: Q-learning planner on the default formation grid (not a test).

Run:  python bench/bench_planner.py [--walkers N] [--seed S] [--replan]
Prints episodes, iterations, updates, wall time, path length/cost and the Dijkstra reference cost.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from fleet.planners.qlearning import QLearningConfig, QLearningPlanner, reference_shortest_path
from simulator.worlds.grid import GridWorld


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--walkers", type=int, default=QLearningConfig.n_walkers)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--replan", action="store_true", help="also block a path cell and time the warm replan")
    args = ap.parse_args()
    world = GridWorld({}, n=5, seed=args.seed)
    blocked = world.planner_occupancy(only_known=False)
    cfg = QLearningConfig(n_walkers=args.walkers, seed=args.seed)
    t0 = time.perf_counter()
    pl = QLearningPlanner(blocked, world.start_cell, world.goal_cell, cfg, cell_m=world.grid.cell_m)
    t_build = time.perf_counter() - t0
    res = pl.train()
    ref_cost, ref_path = reference_shortest_path(pl)
    print(f"grid {world.grid.shape} cell {world.grid.cell_m} m, blocked {int(blocked.sum())} cells, "
          f"walkers {cfg.n_walkers}")
    print(f"tables {t_build:.3f} s; train: converged={res.converged} episodes={res.episodes} "
          f"iterations={res.iterations} updates={res.updates} wall={res.wall_s:.2f} s")
    print(f"path: {len(res.path) if res.path is not None else None} cells, cost {res.path_cost:.3f}; "
          f"Dijkstra cost {ref_cost:.3f} ({len(ref_path)} cells)")
    if args.replan and res.path is not None:
        cell = res.path[len(res.path) // 2]
        blk = np.zeros_like(blocked)
        blk[max(cell[0] - 1, 0) : cell[0] + 2, max(cell[1] - 1, 0) : cell[1] + 2, :] = True
        r2 = pl.replan(blk)
        print(f"replan (wall at cell {cell.tolist()}): converged={r2.converged} episodes={r2.episodes} "
              f"iterations={r2.iterations} wall={r2.wall_s:.2f} s, path {len(r2.path) if r2.path is not None else None}"
              f" cost {r2.path_cost:.3f}, Dijkstra {reference_shortest_path(pl)[0]:.3f}")


if __name__ == "__main__":
    main()
