"""Zenoh topology for a fleet on one machine: loopback peer mesh vs a router (not a test).

The fleet's traffic, without the simulator or controllers: one "simulator" process puts a truth
snapshot (12 + 24 N bytes) at 50 Hz; K "host" processes each put the states of N/K drones
(66 + 72 bytes) at 20 Hz and subscribe to every state and to the truth, as companion hosts do.
Topologies: `peer` (every process a peer listening on loopback, gossip completes the mesh: what
`sitl run` and `fleet up` do) and `router` (the simulator's session in Zenoh's router mode, the
hosts as clients of it). Reports the CPU of all processes per delivered sample and per wall
second, and the delivery ratio, median of --reps runs.

    python bench/bench_zenoh_topology.py [--drones 50] [--procs 1 2 4 8] [--seconds 8] [--reps 3]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import statistics
import time

import zenoh

STATE_BYTES = 66 + 9 * 8
BASE_PORT = 26100


def _config(mode: str, listen: list[str], connect: list[str]) -> zenoh.Config:
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("listen/endpoints", json.dumps(listen))
    c.insert_json5("connect/endpoints", json.dumps(connect))
    return c


def _session(role: int, topology: str) -> zenoh.Session:
    for _ in range(50):  # the hub (role 0) may not listen yet
        try:
            return _open(role, topology)
        except zenoh.ZError:
            time.sleep(0.1)
    return _open(role, topology)


def _open(role: int, topology: str) -> zenoh.Session:
    hub = f"tcp/127.0.0.1:{BASE_PORT}"
    if topology == "router":
        return zenoh.open(_config("router", [hub], []) if role == 0 else _config("client", [], [hub]))
    me = f"tcp/127.0.0.1:{BASE_PORT + role}"
    return zenoh.open(_config("peer", [me], [] if role == 0 else [hub]))


def _worker(role: int, topology: str, n: int, k: int, seconds: float, start_at: float, out: mp.Queue) -> None:
    s = _session(role, topology)
    got = [0]

    def on_sample(_sample: zenoh.Sample) -> None:
        got[0] += 1

    subs = [] if role == 0 else [s.declare_subscriber("bench/drone/*/state", on_sample),
                                 s.declare_subscriber("bench/truth", on_sample)]
    time.sleep(max(0.0, start_at - time.time()))
    c0, puts = time.process_time(), 0
    t_end = time.time() + seconds
    if role == 0:
        pub, payload, period = s.declare_publisher("bench/truth"), bytes(12 + 24 * n), 0.02
        while time.time() < t_end:
            pub.put(payload)
            puts += 1
            time.sleep(period)
    else:
        ids = range(role - 1, n, k)
        pubs = [s.declare_publisher(f"bench/drone/{i}/state") for i in ids]
        payload = bytes(STATE_BYTES)
        while time.time() < t_end:
            for p in pubs:
                p.put(payload)
                puts += 1
            time.sleep(0.05)
    time.sleep(0.5)
    cpu = time.process_time() - c0
    out.put((role, cpu, puts, got[0]))
    time.sleep(1.0)  # keep the session (a router's clients depend on it) until every worker has reported
    for sub in subs:
        sub.undeclare()
    s.close()


def one(topology: str, n: int, k: int, seconds: float) -> dict:
    ctx = mp.get_context("spawn")  # a Zenoh runtime does not survive fork
    q: mp.Queue = ctx.Queue()
    start_at = time.time() + 4.0
    ps = [ctx.Process(target=_worker, args=(r, topology, n, k, seconds, start_at, q)) for r in range(k + 1)]
    for p in ps:
        p.start()
    res = [q.get(timeout=seconds + 30) for _ in ps]
    for p in ps:
        p.join(timeout=10)
    cpu = sum(r[1] for r in res)
    truth_puts = next(r[2] for r in res if r[0] == 0)
    state_puts = sum(r[2] for r in res if r[0] != 0)
    delivered = sum(r[3] for r in res)
    expected = k * (truth_puts + state_puts)  # every host subscribes to all states (own included) and the truth
    return {"cpu_pct": 100 * cpu / seconds, "us_per_sample": 1e6 * cpu / max(delivered, 1),
            "delivery": delivered / max(expected, 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--drones", type=int, default=50)
    ap.add_argument("--procs", type=int, nargs="+", default=[1, 2, 4, 8])
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--reps", type=int, default=3)
    a = ap.parse_args()
    print(f"| K hosts | topology | CPU, % of one core | CPU us per delivered sample | delivery | ({a.drones} drones, "
          f"{time.strftime('%Y-%m-%d')}) |\n|---|---|---|---|---|---|")
    for k in a.procs:
        for topo in ("peer", "router"):
            runs = [one(topo, a.drones, k, a.seconds) for _ in range(a.reps)]
            med = {f: statistics.median(r[f] for r in runs) for f in runs[0]}
            print(f"| {k} | {topo} | {med['cpu_pct']:.1f} | {med['us_per_sample']:.1f} | {med['delivery']:.3f} | |",
                  flush=True)


if __name__ == "__main__":
    main()
