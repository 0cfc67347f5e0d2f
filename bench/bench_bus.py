"""Benchmark (not a test): neighbour-bus throughput and wall-clock latency between two processes.

    python bench/bench_bus.py [--base-port 27450] [--phase-s 3]

Process A (drone 0) publishes state messages (block = [send monotonic time, phase]) through
NeighbourBus; process B (drone 1) polls its NeighbourBus in a loop and records, for every
message applied to its neighbour table, monotonic-now minus the send time (CLOCK_MONOTONIC is
system-wide on Linux, so the two processes share it). No radio emulation (infinite range, no
loss, zero latency): this measures the real transport + codec + receive path. Phases: fixed
publish rates, then "max" (publish as fast as Python can).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fleet.bus import NeighbourBus, ZenohConfig, drone_slot  # noqa: E402

FLEET = "bench"
RATES_HZ = [20.0, 200.0, 1000.0, 5000.0, 0.0]  # 0 = as fast as possible
SETTLE_S = 1.5
GAP_S = 0.5


def run_pub(base: int, phase_s: float) -> None:
    with NeighbourBus(0, 2, fleet=FLEET, zenoh_config=ZenohConfig.loopback(base, drone_slot(0))) as bus:
        time.sleep(SETTLE_S)
        sent = []
        for ph, rate in enumerate(RATES_HZ):
            n, t0 = 0, time.monotonic()
            period = 1.0 / rate if rate else 0.0
            while (now := time.monotonic()) < t0 + phase_s:
                if period and now < t0 + n * period:
                    time.sleep(min(0.0005, t0 + n * period - now))
                    continue
                bus.publish(now, np.zeros(3), np.zeros(3), np.array([now, ph]), force=True)
                n += 1
            sent.append(n)
            time.sleep(GAP_S)
        print(json.dumps({"sent": sent}), flush=True)


def run_sub(base: int, phase_s: float) -> None:
    lat: dict[int, list[float]] = {k: [] for k in range(len(RATES_HZ))}
    with NeighbourBus(
        1,
        2,
        fleet=FLEET,
        zenoh_config=ZenohConfig.loopback(base, drone_slot(1)),
        ring_capacity=8192,
        future_tol_s=1e9,
        staleness_s=1e9,
    ) as bus:
        table = bus.receiver.table
        orig = table.apply

        def apply(msg, t_now_s):  # record every applied message
            lat[int(msg.block[1])].append(time.monotonic() - msg.block[0])
            return orig(msg, t_now_s)

        table.apply = apply
        t_end = time.monotonic() + SETTLE_S + len(RATES_HZ) * (phase_s + GAP_S) + 2.0
        while time.monotonic() < t_end:
            if bus.poll(time.monotonic()) == 0:
                time.sleep(0.0002)
        gaps = int(bus.counters.links["gaps"][0])
    out = {"gaps": gaps, "phases": []}
    for v in lat.values():
        a = np.array(v) * 1e3
        out["phases"].append(
            {
                "n": int(a.size),
                "p50_ms": float(np.percentile(a, 50)) if a.size else None,
                "p99_ms": float(np.percentile(a, 99)) if a.size else None,
            }
        )
    print(json.dumps(out), flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--role", choices=["pub", "sub"])
    ap.add_argument("--base-port", type=int, default=27450)
    ap.add_argument("--phase-s", type=float, default=3.0)
    a = ap.parse_args()
    if a.role == "pub":
        return run_pub(a.base_port, a.phase_s)
    if a.role == "sub":
        return run_sub(a.base_port, a.phase_s)
    cmd = [sys.executable, __file__, "--base-port", str(a.base_port), "--phase-s", str(a.phase_s)]
    procs = [subprocess.Popen([*cmd, "--role", r], stdout=subprocess.PIPE, text=True) for r in ("sub", "pub")]
    try:
        sub_out, _ = procs[0].communicate(timeout=120)
        pub_out, _ = procs[1].communicate(timeout=30)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    sub, pub = json.loads(sub_out.splitlines()[-1]), json.loads(pub_out.splitlines()[-1])
    print(f"{'rate':>8} {'sent/s':>9} {'delivered/s':>12} {'ratio':>6} {'p50 ms':>8} {'p99 ms':>8}")
    for rate, n_sent, ph in zip(RATES_HZ, pub["sent"], sub["phases"], strict=True):
        label = f"{rate:.0f}Hz" if rate else "max"
        p50 = f"{ph['p50_ms']:.3f}" if ph["p50_ms"] is not None else "-"
        p99 = f"{ph['p99_ms']:.3f}" if ph["p99_ms"] is not None else "-"
        print(
            f"{label:>8} {n_sent / a.phase_s:9.0f} {ph['n'] / a.phase_s:12.0f} "
            f"{ph['n'] / max(n_sent, 1):6.3f} {p50:>8} {p99:>8}"
        )
    print(f"seq gaps seen by the receiver (transport/ring drops): {sub['gaps']}")


if __name__ == "__main__":
    main()
