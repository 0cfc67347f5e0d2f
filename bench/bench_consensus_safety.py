"""Collision check of the consensus controller from the default spawn, in the batch runner.

The README flow's settings (empty world, default consensus parameters: ring, separation on,
takeoff to 10 m) for N drones, 30 s of mission: collisions and the closest approach of two flying
drones. `--baseline` adds the issue-12 behaviour (slot i for drone i, no separation) and each fix
alone, to show what each one buys.

    flock /tmp/swarm-bench.lock python bench/bench_consensus_safety.py --drones 1 5 10 25 50
"""

from __future__ import annotations

import argparse
import json
import time

from fleet.batch import run_batch

VARIANTS = {
    "default": {},
    "index, no separation (before)": {"assignment": "index", "separation": False},
    "index + separation": {"assignment": "index"},
    "assignment, no separation": {"separation": False},
}


def run(n: int, duration_s: float, params: dict, seed: int = 0) -> dict:
    sc = {"fleet": {"n_drones": n, "duration_s": duration_s, "seed": seed}, "world": {"kind": "empty"},
          "controller": {"name": "consensus", "params": params}}
    w0 = time.perf_counter()
    m = run_batch(sc, takeoff_alt_m=10.0).to_metrics()
    return {"n": n, "params": params, "collisions": m["collisions"], "min_distance_m": m["min_distance_m"],
            "wall_s": round(time.perf_counter() - w0, 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--drones", type=int, nargs="+", default=[1, 5, 10, 25, 50])
    ap.add_argument("--duration", type=float, default=30.0, help="mission sim seconds")
    ap.add_argument("--baseline", action="store_true", help="also the variants without one or both fixes")
    args = ap.parse_args()
    names = list(VARIANTS) if args.baseline else ["default"]
    for n in args.drones:
        for name in names:
            r = run(n, args.duration, VARIANTS[name])
            print(json.dumps({"variant": name, **r}), flush=True)


if __name__ == "__main__":
    main()
