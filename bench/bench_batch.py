"""Real-time factor of the in-process batch runner (fleet/batch.py).

hover controller, empty world, 500 Hz physics, 50 Hz control, ~10 s of mission sim time per run,
median of --reps runs per N. RTF = mission sim time / mission wall time (takeoff excluded; the
whole-run figure, takeoff included, and sim time / process CPU time, robust on a loaded machine, too).

    python bench/bench_batch.py [--sizes 1 10 50] [--reps 3] [--duration 10] [--profile N]
    python bench/bench_batch.py --scenario scenarios/flock50.toml --sizes 50 --split   # the paper's mission

--scenario runs a scenario file instead of hover (its own world, controller and rate; takeoff at
the world's takeoff_alt_m or 2 m). --split also times the runner's parts during the mission and
prints their cost in ms of wall time per sim second (median over the runs): the simulator
(Simulation.step), the controllers (update_batch), the bus (HostReceiver deliver, neighbour lists, publish
fan-out), telemetry (observations), the rest of the tick and of the step loop. Neighbour lists
include `HostReceiver.neighbour_arrays` (called inside update_batch, taken out of controllers).
"""

from __future__ import annotations

import argparse
import contextlib
import cProfile
import functools
import pstats
import statistics
import time
from collections.abc import Iterator
from typing import Any

from fleet.batch import RUNNER_DEFAULTS, BatchRunner, apply_overrides
from fleet.gc_quiet import quiet_gc
from fleet.scenario import load_scenario, parse_scenario

SPLIT_PARTS = ("simulator", "controllers", "bus_deliver", "bus_neighbours", "bus_publish", "telemetry",
               "after_step", "tick_other", "loop_other")


@contextlib.contextmanager
def _split_timers(br: BatchRunner) -> Iterator[dict[str, float]]:
    """Wall time of the runner's parts while the block runs (instance-level wrappers, removed after)."""
    acc = dict.fromkeys(SPLIT_PARTS + ("tick", "advance", "nested"), 0.0)
    pc = time.perf_counter

    def timed(name: str, fn: Any) -> Any:
        @functools.wraps(fn)
        def w(*a: Any, **kw: Any) -> Any:
            t0 = pc()
            try:
                return fn(*a, **kw)
            finally:
                acc[name] += pc() - t0
        return w

    saved: list[tuple[Any, str, Any]] = []
    missing = object()

    def patch(obj: Any, attr: str, name: str) -> None:
        saved.append((obj, attr, vars(obj).get(attr, missing)))
        setattr(obj, attr, timed(name, getattr(obj, attr)))

    patch(br.sim, "step", "simulator")
    patch(br, "_control_tick", "tick")
    patch(br, "_observations", "telemetry")
    patch(br, "_publish", "bus_publish")
    patch(br, "_after_step", "after_step")
    patch(br, "advance_to", "advance")
    if br.rx is not None:
        patch(br.rx, "deliver", "bus_deliver")
        patch(br.rx, "neighbours", "bus_neighbours")
        if hasattr(br.rx, "neighbour_arrays"):  # called inside update_batch: counted here, not in controllers
            fn = br.rx.neighbour_arrays

            @functools.wraps(fn)
            def arrays(*a: Any, **kw: Any) -> Any:
                t0 = pc()
                try:
                    return fn(*a, **kw)
                finally:
                    acc["bus_neighbours"] += pc() - t0
                    acc["nested"] += pc() - t0
            saved.append((br.rx, "neighbour_arrays", vars(br.rx).get("neighbour_arrays", missing)))
            br.rx.neighbour_arrays = arrays
    classes = {cls for cls, _, _ in br.groups}
    orig = {cls: cls.__dict__.get("update_batch") for cls in classes}
    for cls in classes:
        cls.update_batch = classmethod(timed("controllers", cls.update_batch.__func__))
    try:
        yield acc
    finally:
        for obj, attr, old in reversed(saved):
            if old is missing:
                delattr(obj, attr)
            else:
                setattr(obj, attr, old)
        for cls, fn in orig.items():
            if fn is None:
                del cls.update_batch
            else:
                cls.update_batch = fn
        acc["controllers"] -= acc["nested"]
        inner = acc["controllers"] + acc["bus_deliver"] + acc["bus_neighbours"] + acc["bus_publish"] + acc["telemetry"]
        acc["tick_other"] = acc["tick"] - inner
        acc["loop_other"] = acc["advance"] - acc["tick"] - acc["simulator"] - acc["after_step"]


def one_run(n: int, duration_s: float, seed: int, scenario: str | None = None,
            split: bool = False) -> tuple[float, float, float, dict[str, float]]:
    """(mission RTF, whole-run RTF, mission CPU-time RTF, split ms per sim s) of one batch run.

    Without a scenario: n hover drones in the empty world, separation layer off (no bus: the
    configuration crazyflow's figures are for); with one: that scenario with n drones.
    """
    if scenario is None:
        sc = parse_scenario({"fleet": {"n_drones": n, "duration_s": duration_s, "seed": seed, "rate_hz": 50.0},
                             "world": {"kind": "empty"},
                             # no radio, as crazyflow's hover (the separation layer would need the bus)
                             "controller": {"name": "hover", "params": {"separation": False}}})
        alt = 2.0
    else:
        sc = load_scenario(scenario)
        alt = float(sc.world.params.get("takeoff_alt_m", 2.0))
    sc, runner = apply_overrides(sc, {"physics_hz": 500.0})
    assert runner["physics_hz"] == 500.0 and RUNNER_DEFAULTS["bus_rate_hz"] == 20.0
    w0 = time.perf_counter()
    br = BatchRunner(sc, n, seed, runner, alt, 0.1)
    with quiet_gc():
        br.takeoff()
        br.start_mission()
        w1, c1, t1 = time.perf_counter(), time.process_time(), br.sim.t_s
        with _split_timers(br) if split else contextlib.nullcontext(dict.fromkeys(SPLIT_PARTS, 0.0)) as acc:
            br.run_mission(duration_s)
        w2, c2 = time.perf_counter(), time.process_time()
    sim_s = br.sim.t_s - t1
    ms = {k: 1000.0 * acc[k] / sim_s for k in SPLIT_PARTS}
    return sim_s / (w2 - w1), br.sim.t_s / (w2 - w0), sim_s / (c2 - c1), ms


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1, 10, 50])
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--profile", type=int, default=0, help="profile one run with N drones instead")
    ap.add_argument("--scenario", default=None, help="scenario TOML instead of hover (e.g. scenarios/flock50.toml)")
    ap.add_argument("--split", action="store_true", help="also print the parts' cost, ms wall per sim second")
    args = ap.parse_args()
    if args.profile:
        prof = cProfile.Profile()
        prof.runcall(one_run, args.profile, args.duration, 0, args.scenario)
        pstats.Stats(prof).sort_stats("tottime").print_stats(20)
        return
    print(f"{'N':>4} {'RTF mission (median)':>22} {'RTF whole run':>14} {'RTF mission CPU':>16} {'runs':>24}")
    for n in args.sizes:
        runs = [one_run(n, args.duration, seed, args.scenario, args.split) for seed in range(args.reps)]
        mission = [r[0] for r in runs]
        whole = [r[1] for r in runs]
        cpu = [r[2] for r in runs]
        print(f"{n:>4} {statistics.median(mission):>22.2f} {statistics.median(whole):>14.2f} "
              f"{statistics.median(cpu):>16.2f} {' '.join(f'{x:.2f}' for x in mission):>24}", flush=True)
        if args.split:
            parts = "  ".join(f"{k} {statistics.median(r[3][k] for r in runs):.1f}" for k in SPLIT_PARTS)
            print(f"     ms per sim s (median): {parts}", flush=True)


if __name__ == "__main__":
    main()
