"""Benchmark: QuadPhysics.step throughput in drone-steps/s (not a test).

Run:  python bench/bench_physics.py [--sizes 1 10 50 200 1000] [--repeats 7] [--seconds 0.25]
                                    [--wind] [--json PATH]
Each size: build, warm up (the numba kernel is compiled or loaded from cache on the first step and
reported as "first step"), then `repeats` timed runs of about `seconds` each through the public
`step()` API (Python call overhead included); the table shows the median and the spread.
Goal: >= 1e6 drone-steps/s at N = 50 on one core.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

import numpy as np

from simulator.physics.airframe import default_airframe
from simulator.physics.wind import WindConfig


def bench_size(n: int, repeats: int, seconds: float, wind: bool) -> dict:
    from simulator.physics.rigid_body import QuadPhysics

    af = default_airframe()
    cfg = WindConfig(gust_std_mps=1.0, torque_std_Nm=1e-3) if wind else None
    phys = QuadPhysics(af, n, wind=cfg, seed=0)
    side = int(np.ceil(np.sqrt(n)))
    rng = np.random.default_rng(0)

    def place() -> None:
        # in flight, high enough never to reach the ground, with non-zero rates (so the kernel
        # takes its general path: trig in the exponential map, gyroscopic terms)
        for i in range(n):
            phys.reset_drone(i, [3.0 * (i // side), 3.0 * (i % side), -1e5])
        phys.omega_body_radps[:] = rng.uniform(-0.5, 0.5, (n, 3))

    place()
    cmd = af.hover_omega_radps * (1.0 + 0.01 * rng.standard_normal((n, 4)))
    t0 = time.perf_counter()
    phys.step(cmd)
    first_s = time.perf_counter() - t0
    for _ in range(200):
        phys.step(cmd)
    # steps per repeat from a short calibration
    t0 = time.perf_counter()
    for _ in range(100):
        phys.step(cmd)
    per_step = (time.perf_counter() - t0) / 100
    steps = max(50, int(seconds / max(per_step, 1e-9)))
    rates = []
    for _ in range(repeats):
        place()
        t0 = time.perf_counter()
        for _ in range(steps):
            phys.step(cmd)
        dt = time.perf_counter() - t0
        rates.append(n * steps / dt)
    assert not phys.crashed.any() and not phys.landed.any()
    med = statistics.median(rates)
    return {
        "n": n,
        "steps_per_repeat": steps,
        "repeats": repeats,
        "drone_steps_per_s_median": med,
        "drone_steps_per_s_min": min(rates),
        "drone_steps_per_s_max": max(rates),
        "us_per_step_median": 1e6 * n / med,
        "realtime_factor_at_500Hz": med / n / 500.0,
        "first_step_s": first_s,
        "wind": wind,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1, 10, 50, 200, 1000])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--seconds", type=float, default=0.25, help="wall time per timed repeat")
    ap.add_argument("--wind", action="store_true", help="enable gusts and torque disturbance")
    ap.add_argument("--json", metavar="PATH", help="also write the results as JSON")
    args = ap.parse_args()

    t0 = time.perf_counter()
    import simulator.physics.rigid_body  # noqa: F401  (import + numba cache load)

    import_s = time.perf_counter() - t0
    rows = [bench_size(n, args.repeats, args.seconds, args.wind) for n in args.sizes]
    print(f"QuadPhysics.step, dt 2 ms, wind {'on' if args.wind else 'off'}; import {import_s:.2f} s")
    hdr = ("N", "drone-steps/s", "min", "max", "us/step", "x realtime", "first")
    print("".join(f"{h:>{w}}" for h, w in zip(hdr, (6, 16, 13, 13, 10, 12, 8), strict=True)))
    for r in rows:
        print(
            f"{r['n']:>6} {r['drone_steps_per_s_median']:>15,.0f} {r['drone_steps_per_s_min']:>12,.0f} "
            f"{r['drone_steps_per_s_max']:>12,.0f} {r['us_per_step_median']:>9.1f} "
            f"{r['realtime_factor_at_500Hz']:>11.1f} {r['first_step_s']:>6.2f}s"
        )
    if args.json:
        meta = {"python": platform.python_version(), "machine": platform.machine(), "import_s": import_s}
        with open(args.json, "w") as fh:
            json.dump({"meta": meta, "results": rows}, fh, indent=2)
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
