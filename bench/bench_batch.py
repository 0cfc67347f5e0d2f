"""Real-time factor of the in-process batch runner (fleet/batch.py).

hover controller, empty world, 500 Hz physics, 50 Hz control, ~10 s of mission sim time per run,
median of --reps runs per N. RTF = mission sim time / mission wall time (takeoff excluded; the
whole-run figure, takeoff included, and sim time / process CPU time, robust on a loaded machine, too).

    python bench/bench_batch.py [--sizes 1 10 50] [--reps 3] [--duration 10] [--profile N]
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import statistics
import time

from fleet.batch import RUNNER_DEFAULTS, BatchRunner, apply_overrides
from fleet.scenario import parse_scenario


def one_run(n: int, duration_s: float, seed: int) -> tuple[float, float, float]:
    """(mission RTF, whole-run RTF, mission CPU-time RTF) of one batch run with n hover drones."""
    sc = parse_scenario({"fleet": {"n_drones": n, "duration_s": duration_s, "seed": seed, "rate_hz": 50.0},
                         "world": {"kind": "empty"}, "controller": {"name": "hover"}})
    sc, runner = apply_overrides(sc, {"physics_hz": 500.0})
    assert runner["physics_hz"] == 500.0 and RUNNER_DEFAULTS["bus_rate_hz"] == 20.0
    w0 = time.perf_counter()
    br = BatchRunner(sc, n, seed, runner, 2.0, 0.1)
    br.takeoff()
    br.start_mission()
    w1, c1, t1 = time.perf_counter(), time.process_time(), br.sim.t_s
    br.run_mission(duration_s)
    w2, c2 = time.perf_counter(), time.process_time()
    return (br.sim.t_s - t1) / (w2 - w1), br.sim.t_s / (w2 - w0), (br.sim.t_s - t1) / (c2 - c1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1, 10, 50])
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--profile", type=int, default=0, help="profile one run with N drones instead")
    args = ap.parse_args()
    if args.profile:
        prof = cProfile.Profile()
        prof.runcall(one_run, args.profile, args.duration, 0)
        pstats.Stats(prof).sort_stats("tottime").print_stats(20)
        return
    print(f"{'N':>4} {'RTF mission (median)':>22} {'RTF whole run':>14} {'RTF mission CPU':>16} {'runs':>24}")
    for n in args.sizes:
        runs = [one_run(n, args.duration, seed) for seed in range(args.reps)]
        mission = [r[0] for r in runs]
        whole = [r[1] for r in runs]
        cpu = [r[2] for r in runs]
        print(f"{n:>4} {statistics.median(mission):>22.2f} {statistics.median(whole):>14.2f} "
              f"{statistics.median(cpu):>16.2f} {' '.join(f'{x:.2f}' for x in mission):>24}", flush=True)


if __name__ == "__main__":
    main()
