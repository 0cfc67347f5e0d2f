"""Benchmark (not a test): neighbour-bus throughput and wall-clock latency between two processes.

    python bench/bench_bus.py [--base-port 27450] [--phase-s 3]
    python bench/bench_bus.py --receive-only [--drones 50] [--sim-s 10] [--mode both|all|ingest|shared|host]
                              [--ideal | --full] [--receivers K]

Process A (drone 0) publishes state messages (block = [send monotonic time, phase]) through
NeighbourBus; process B (drone 1) polls its NeighbourBus in a loop and records, for every
message applied to its neighbour table, monotonic-now minus the send time (CLOCK_MONOTONIC is
system-wide on Linux, so the two processes share it). No radio emulation (infinite range, no
loss, zero latency): this measures the real transport + codec + receive path. Phases: fixed
publish rates, then "max" (publish as fast as Python can).

--receive-only: pure in-process receive path, no Zenoh. N receivers x N senders at 20 Hz for
sim-s of sim time, truth at 50 Hz, polls (deliver + neighbours) at 50 Hz, range 60 m on a 15 m
grid, p_loss 0.05, latency 20 ms, jitter 10 ms, seed 7 (--ideal: infinite range, no loss, no
latency; --full: also Gilbert-Elliott bursts (0.05, 0.3) and a 2 kB/s per-sender bandwidth
cap). Mode "ingest" feeds every receiver the raw payload (the companion path), "shared" decodes
once and calls BusReceiver.ingest_msg on every receiver (the batch path), "host" feeds each raw
payload once to one HostReceiver hosting all the receivers (a companion host: one decode, the
emulation vectorised across the hosted receivers). Prints receiver-messages per CPU second, CPU
us per receiver-message (all receive work divided by the number of (message, receiver) pairs),
the implied share of one core at 1000 msg/s, and a digest of all counters (same seed -> same
digest, in every mode and before/after an optimisation).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fleet.bus import NeighbourBus
from fleet.bus.host_receiver import HostReceiver
from fleet.bus.link_emulation import GilbertElliott, LinkParams
from fleet.bus.receiver import BusReceiver
from swarm_wire.codec import decode_state, encode_state, state_key
from swarm_wire.truth import encode_truth
from swarm_wire.zenoh_session import ZenohConfig, drone_slot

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


def run_receive_only(
    n: int, sim_s: float, mode: str, ideal: bool, n_rx: int | None = None, block_len: int = 9, full: bool = False
) -> dict:
    """One in-process receive-path run; returns timings (s) per section and a counter digest.

    n_rx: simulate only receivers 0 .. n_rx - 1 (1 = one companion process), default all n.
    """
    if ideal:
        link = LinkParams(seed=7)
    elif full:
        link = LinkParams(
            range_m=60.0,
            p_loss=0.05,
            burst=GilbertElliott(0.05, 0.3),
            latency_s=0.02,
            jitter_s=0.01,
            bandwidth_Bps=2000.0,
            seed=7,
        )
    else:
        link = LinkParams(range_m=60.0, p_loss=0.05, latency_s=0.02, jitter_s=0.01, seed=7)
    fleet = "rx"
    ids = list(range(n if n_rx is None else n_rx))
    host = HostReceiver(ids, n, fleet, link) if mode == "host" else None
    rxs = [] if host else [BusReceiver(i, n, fleet, link) for i in ids]
    side = int(np.ceil(np.sqrt(n)))
    pos0 = np.array([[15.0 * (i % side), 15.0 * (i // side), -10.0] for i in range(n)])
    vel = np.random.default_rng(0).normal(0.0, 1.0, (n, 3)) * [1.0, 1.0, 0.0]
    keys = [state_key(fleet, i) for i in range(n)]
    seqs = [0] * n
    tick_s = 0.01  # 100 Hz base tick: truth and polls every 2 ticks (50 Hz), publish every 5 (20 Hz)
    t_truth = t_ingest = t_deliver = t_nbs = 0.0
    n_pairs = n_nb = 0
    clock = time.process_time  # CPU time of this process: robust on a shared, loaded machine
    for k in range(int(round(sim_s / tick_s)) + 1):
        t = k * tick_s
        pos = pos0 + vel * t
        if k % 2 == 0 and not ideal:
            tp = encode_truth(t, pos)
            c0 = clock()
            if host:
                host.ingest_truth(tp)
            for rx in rxs:
                rx.ingest_truth(tp)
            t_truth += clock() - c0
        if k % 5 == 0:
            payloads = []
            for i in range(n):
                payloads.append(encode_state(i, seqs[i], t, pos[i], vel[i], np.full(block_len, 0.5 * i)))
                seqs[i] += 1
            c0 = clock()
            if host:
                for i, buf in enumerate(payloads):
                    host.ingest(keys[i], buf, t)
            elif mode == "shared":
                for buf in payloads:
                    msg, _ = decode_state(buf, n)
                    for rx in rxs:
                        rx.ingest_msg(msg, t)
            else:
                for i, buf in enumerate(payloads):
                    key = keys[i]
                    for rx in rxs:
                        if rx.drone_id != i:
                            rx.ingest(key, buf, t)
            t_ingest += clock() - c0
            n_pairs += len(ids) * (n - 1)
        if k % 2 == 0:
            c0 = clock()
            if host:
                host.deliver(t)
            for rx in rxs:
                rx.deliver(t)
            c1 = clock()
            if host:
                for i in ids:
                    n_nb += len(host.neighbours(i, t))
            for rx in rxs:
                n_nb += len(rx.neighbours(t))
            c2 = clock()
            t_deliver += c1 - c0
            t_nbs += c2 - c1
    h = hashlib.sha256()
    counters = [host.counters(i) for i in ids] if host else [rx.counters for rx in rxs]
    for c in counters:
        for f in sorted(c.links):
            h.update(c.links[f].tobytes())
        h.update(json.dumps(c.invalid, sort_keys=True).encode())
    totals: dict[str, int] = {}
    for c in counters:
        for f, v in c.totals().items():
            totals[f] = totals.get(f, 0) + int(v)
    return {
        "mode": mode,
        "pairs": n_pairs,
        "neighbours_returned": n_nb,
        "truth_s": t_truth,
        "ingest_s": t_ingest,
        "deliver_s": t_deliver,
        "neighbours_s": t_nbs,
        "digest": h.hexdigest()[:16],
        "totals": totals,
    }


def receive_only(a: argparse.Namespace) -> None:
    modes = {"both": ["ingest", "shared"], "all": ["ingest", "shared", "host"]}.get(a.mode, [a.mode])
    if "shared" in modes and not hasattr(BusReceiver, "ingest_msg"):
        modes.remove("shared")
    print(
        f"receive-only: {a.receivers or a.drones} receivers x {a.drones} senders x 20 Hz x {a.sim_s:g} s sim, "
        f"{'ideal link' if a.ideal else 'range 60 m, p_loss 0.05, latency 20 ms, jitter 10 ms'}"
        f"{', GE bursts (0.05, 0.3), 2 kB/s per sender' if a.full and not a.ideal else ''}"
    )
    print(
        f"{'mode':>7} {'pairs':>8} {'total s':>8} {'msgs/s':>9} {'us/msg':>7} {'ingest':>7} {'deliver':>7} "
        f"{'nbs':>6} {'truth':>6} {'%core@1k/s':>10}  digest"
    )
    for m in modes:
        r = run_receive_only(a.drones, a.sim_s, m, a.ideal, a.receivers, full=a.full)
        tot = r["truth_s"] + r["ingest_s"] + r["deliver_s"] + r["neighbours_s"]
        us = 1e6 * tot / r["pairs"]
        parts = [1e6 * r[f"{p}_s"] / r["pairs"] for p in ("ingest", "deliver", "neighbours", "truth")]
        print(
            f"{m:>7} {r['pairs']:8d} {tot:8.2f} {r['pairs'] / tot:9.0f} {us:7.2f} "
            + " ".join(f"{x:{w}.2f}" for x, w in zip(parts, (7, 7, 6, 6), strict=True))
            + f" {us * 1000 / 1e6 * 100:10.3f}  {r['digest']}"
        )
        if a.verbose:
            print("   ", json.dumps(r["totals"]))
    print("(ingest/deliver/nbs/truth columns: us per receiver-message spent in that call)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--role", choices=["pub", "sub"])
    ap.add_argument("--base-port", type=int, default=27450)
    ap.add_argument("--phase-s", type=float, default=3.0)
    ap.add_argument("--receive-only", action="store_true", help="in-process receive path only, no Zenoh")
    ap.add_argument("--drones", type=int, default=50)
    ap.add_argument("--sim-s", type=float, default=10.0)
    ap.add_argument("--mode", choices=["both", "all", "ingest", "shared", "host"], default="both")
    ap.add_argument("--ideal", action="store_true", help="receive-only: infinite range, no loss, no latency")
    ap.add_argument("--full", action="store_true", help="receive-only: add GE bursts and a bandwidth cap")
    ap.add_argument("--receivers", type=int, default=None, help="receive-only: simulate only this many receivers")
    ap.add_argument("--verbose", action="store_true")
    a = ap.parse_args()
    if a.receive_only:
        return receive_only(a)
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
