"""Full-SITL fleet benchmarks (not tests): simulator + companion hosts, closed loop, airborne.

  python bench/bench_fleet.py run --drones 50 [--lockstep] [--procs K] [--scenario flock50] --seconds 20
      `sitl run` + `fleet up --procs K` (hover on the empty world, or a scenario's controller and
      world), armed, taken off, mission started; then measures over --seconds of wall time: the
      real-time factor, CPU of the simulator and of all hosts (% of one core, and ms of CPU per
      drone per sim second), the fleet's total RSS (simulator + hosts), setpoint age at the
      autopilot (p50/p99), lockstep timeouts, collisions, and the calibration loop's time before
      and after (bench_sitl.calibration_s: how loaded the shared machine was).
  python bench/bench_fleet.py curve [--sizes 1 10 25 50 100] [--seconds 15] [--out FILE.json]
      RTF against N for full SITL lockstep, full SITL real time and the batch runner (hover), each
      with CPU per drone, in one run; prints a markdown table (BENCHMARKS.md "RTF against N").

Prints one JSON line per run. Ports: --base-port (default 39500) and SWARM_ZENOH_BASE_PORT.
Run under `flock /tmp/swarm-bench.lock` on a shared machine.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_sitl import calibration_s, clients, cpu_s, gcs, pump, start, stop


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return 0.0


def fleet_run(drones: int, lockstep: bool, procs: int | None, scenario: str | None, seconds: float,
              base_port: int, env: dict, tmp: Path, fleet_args: tuple[str, ...] = ()) -> dict:
    from fleet.scenario import find_scenario

    fleet = f"bench{os.getpid()}"
    calib0 = calibration_s()
    world = ["--world", str(find_scenario(scenario))] if scenario else ["--world", "empty"]
    cmd = [sys.executable, "-m", "simulator.cli", "run", "--drones", str(drones), *world, "--base-port",
           str(base_port), "--fleet", fleet, "--out", str(tmp)]
    if lockstep:
        cmd.append("--lockstep")
    sim = start(cmd, tmp / "sitl.log", env)
    up = None
    try:
        time.sleep(3)
        ctrl = ["--scenario", str(find_scenario(scenario))] if scenario else ["--controller", "hover"]
        fcmd = [sys.executable, "-m", "fleet.cli", "up", "--drones", str(drones), *ctrl, "--base-port",
                str(base_port), "--fleet", fleet, "--run-dir", str(tmp), "--timeout", "300"]
        if procs:
            fcmd += ["--procs", str(procs)]
        fcmd += list(fleet_args)
        w_up = time.monotonic()
        up = start(fcmd, tmp / "fleet.log", env)
        deadline = time.monotonic() + 300
        while "companions up" not in (tmp / "fleet.log").read_text():
            if time.monotonic() > deadline or up.poll() is not None:
                raise RuntimeError("fleet did not come up: " + (tmp / "fleet.log").read_text()[-2000:])
            time.sleep(0.2)
        startup_s = time.monotonic() - w_up
        gcs(["arm", "--timeout", "30"], base_port, drones, fleet, env)
        if not scenario:
            gcs(["takeoff", "5", "--timeout", "30"], base_port, drones, fleet, env)
            time.sleep(8)
        mission = "hover" if not scenario else str(find_scenario(scenario))
        gcs(["mission", "start", mission, "--timeout", "60"], base_port, drones, fleet, env)
        cs = clients(base_port, 1)
        pump(cs, 4.0)
        state = json.loads(Path(tempfile.gettempdir(), f"swarm-sitl-fleet-{fleet}-{base_port}.json").read_text())
        host_pids = [int(h["pid"]) for h in state["hosts"].values()]
        c0 = {p: cpu_s(p) for p in host_pids}
        s0, w0 = cpu_s(sim.pid), time.monotonic()
        last0 = pump(cs, 1.0)
        last = pump(cs, seconds)
        w1 = time.monotonic()
        sim_cpu = (cpu_s(sim.pid) - s0) / (w1 - w0)
        host_cpu = sum(cpu_s(p) - c0[p] for p in host_pids) / (w1 - w0)
        rss = rss_mb(sim.pid) + sum(rss_mb(p) for p in host_pids)
        if 0 not in last0 or 0 not in last:
            raise RuntimeError("no LOCAL_POSITION_NED from drone 0 in the measuring windows")
        rtf = (last[0] - last0[0]) / (w1 - w0 - 1.0)
    finally:
        if up is not None:
            stop(up)
        stop(sim)
    m = json.loads((tmp / "sim_metrics.json").read_text())
    calib1 = calibration_s()
    per_drone_ms = 1000.0 * (sim_cpu + host_cpu) / max(rtf, 1e-9) / drones  # CPU ms per drone per sim second
    return {"bench": "fleet_run", "drones": drones, "lockstep": lockstep, "procs": len(host_pids),
            "scenario": scenario or "hover", "rtf": round(rtf, 3), "startup_s": round(startup_s, 1),
            "sim_cpu_pct_of_core": round(100 * sim_cpu, 1), "hosts_cpu_pct_of_core": round(100 * host_cpu, 1),
            "cpu_ms_per_drone_per_sim_s": round(per_drone_ms, 2), "rss_total_mb": round(rss, 0),
            "setpoint_age_ms": m.get("setpoint_age_ms"), "setpoint_age_mission_ms": m.get("setpoint_age_mission_ms"),
            "lockstep_timeouts": m.get("lockstep_timeouts"),
            "collisions": m.get("collisions"), "calibration_s": [calib0, calib1]}


def batch_run(drones: int, seconds: float) -> dict:
    from fleet.batch import BatchRunner, apply_overrides
    from fleet.scenario import parse_scenario

    sc = parse_scenario({"fleet": {"n_drones": drones, "duration_s": seconds, "seed": 0, "rate_hz": 50.0},
                         "world": {"kind": "empty"},
                         # no radio, as crazyflow's hover (the separation layer would need the bus)
                         "controller": {"name": "hover", "params": {"separation": False}}})
    sc, runner = apply_overrides(sc, {"physics_hz": 500.0})
    br = BatchRunner(sc, drones, 0, runner, 2.0, 0.1)
    br.takeoff()
    br.start_mission()
    w0, c0, t0 = time.perf_counter(), time.process_time(), br.sim.t_s
    br.run_mission(seconds)
    w1, c1 = time.perf_counter(), time.process_time()
    rtf = (br.sim.t_s - t0) / (w1 - w0)
    return {"bench": "batch", "drones": drones, "rtf": round(rtf, 3),
            "cpu_ms_per_drone_per_sim_s": round(1000.0 * (c1 - c0) / (br.sim.t_s - t0) / drones, 2)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("what", choices=["run", "curve"])
    ap.add_argument("--drones", type=int, default=10)
    ap.add_argument("--sizes", type=int, nargs="+", default=[1, 10, 25, 50, 100])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--lockstep", action="store_true")
    ap.add_argument("--procs", type=int, default=None)
    ap.add_argument("--scenario", default=None, help="scenario name/file (its world and controller); default hover")
    ap.add_argument("--base-port", type=int, default=39500)
    ap.add_argument("--out", type=Path, default=None, help="curve: also write the rows as JSON here")
    ap.add_argument("--fleet-arg", action="append", default=[], help="extra `fleet up` argument (repeatable)")
    a = ap.parse_args()
    env = dict(os.environ)
    env.setdefault("SWARM_ZENOH_BASE_PORT", "57000")
    rows = []
    if a.what == "run":
        with tempfile.TemporaryDirectory() as d:
            rows.append(fleet_run(a.drones, a.lockstep, a.procs, a.scenario, a.seconds, a.base_port, env, Path(d),
                                  tuple(a.fleet_arg)))
    else:
        for n in a.sizes:
            for lockstep in (True, False):
                with tempfile.TemporaryDirectory() as d:
                    rows.append(fleet_run(n, lockstep, a.procs, a.scenario, a.seconds, a.base_port, env, Path(d),
                                          tuple(a.fleet_arg)))
                print(json.dumps(rows[-1]), flush=True)
            rows.append(batch_run(n, min(a.seconds, 10.0)))
            print(json.dumps(rows[-1]), flush=True)
    date = time.strftime("%Y-%m-%d")
    for r in rows:
        r["date"] = date
    if a.what == "run":
        print(json.dumps(rows[0]))
    else:
        print("\n| N | SITL lockstep RTF | CPU ms/drone/sim s | SITL real-time RTF | CPU ms/drone/sim s | "
              "batch RTF | CPU ms/drone/sim s |\n|---|---|---|---|---|---|---|")
        for n in a.sizes:
            ls, rt, b = (next(r for r in rows if r["drones"] == n and r["bench"] == kind and r.get("lockstep") == lk)
                         for kind, lk in (("fleet_run", True), ("fleet_run", False), ("batch", None)))
            print(f"| {n} | {ls['rtf']} | {ls['cpu_ms_per_drone_per_sim_s']} | {rt['rtf']} | "
                  f"{rt['cpu_ms_per_drone_per_sim_s']} | {b['rtf']} | {b['cpu_ms_per_drone_per_sim_s']} |")
        if a.out:
            a.out.parent.mkdir(parents=True, exist_ok=True)
            a.out.write_text(json.dumps(rows, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
