"""SITL benchmarks (not tests): simulator CPU, lockstep and real-time closed loops with companions.

  python bench/bench_sitl.py cpu --drones 50 --seconds 20
      `sitl run` with N drones in real time, one MAVLink client per drone (so every endpoint
      streams its default telemetry), CPU of the simulator process (% of one core).
  python bench/bench_sitl.py loop --drones 10 [--lockstep] --seconds 30 [--controller hover]
      simulator + N `fleet companion` processes (hover) airborne in OFFBOARD: achieved real-time
      factor, setpoint age at the autopilot (p50/p99), CPU per companion.

Prints one JSON line per run. Ports: --base-port (default 39000) and SWARM_ZENOH_BASE_PORT.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

CLK = os.sysconf("SC_CLK_TCK")


def cpu_s(pid: int) -> float:
    """utime + stime of a process (s), from /proc."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK


def start(cmd: list[str], log: Path, env: dict) -> subprocess.Popen:
    fh = log.open("w")
    p = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, env=env, start_new_session=True)
    fh.close()
    return p


def stop(p: subprocess.Popen) -> None:
    if p.poll() is None:
        os.killpg(p.pid, signal.SIGINT)
        try:
            p.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()


def clients(base: int, n: int) -> list:
    cs = [mavutil.mavlink_connection(f"udpout:127.0.0.1:{base + i}", source_system=255, source_component=190)
          for i in range(n)]
    return cs


def pump(cs: list, seconds: float) -> dict[int, float]:
    """Keep clients alive (1 Hz heartbeat), drain them; returns last sim time per drone (s)."""
    last: dict[int, float] = {}
    end = time.monotonic() + seconds
    next_hb = 0.0
    while time.monotonic() < end:
        if time.monotonic() >= next_hb:
            next_hb = time.monotonic() + 1.0
            for c in cs:
                c.mav.heartbeat_send(6, 8, 0, 0, 0)
        for k, c in enumerate(cs):
            while True:
                m = c.recv_match(blocking=False)
                if m is None:
                    break
                if m.get_type() == "LOCAL_POSITION_NED":
                    last[k] = m.time_boot_ms / 1000.0
        time.sleep(0.005)
    return last


def gcs(args: list[str], base: int, n: int, fleet: str, env: dict) -> None:
    subprocess.run([sys.executable, "-m", "gcs.cli", *args, "--drones", str(n), "--base-port", str(base),
                    "--fleet", fleet], env=env, check=True, capture_output=True, timeout=120)


def bench_cpu(a: argparse.Namespace, env: dict, tmp: Path) -> dict:
    sim = start([sys.executable, "-m", "simulator.cli", "run", "--drones", str(a.drones), "--base-port",
                 str(a.base_port), "--no-truth"], tmp / "sitl.log", env)
    try:
        time.sleep(4)
        cs = clients(a.base_port, a.drones)
        pump(cs, 3.0)
        c0, w0 = cpu_s(sim.pid), time.monotonic()
        last0 = pump(cs, 0.5)
        last = pump(cs, a.seconds)
        c1, w1 = cpu_s(sim.pid), time.monotonic()
        sim_dt = (max(last.values()) - max(last0.values())) if last and last0 else float("nan")
        return {"bench": "sitl_cpu", "drones": a.drones, "wall_s": round(w1 - w0, 2),
                "sim_cpu_pct_of_core": round(100 * (c1 - c0) / (w1 - w0), 1),
                "rtf": round(sim_dt / (w1 - w0), 3)}
    finally:
        stop(sim)


def bench_loop(a: argparse.Namespace, env: dict, tmp: Path) -> dict:
    fleet = f"bench{os.getpid()}"
    cmd = [sys.executable, "-m", "simulator.cli", "run", "--drones", str(a.drones), "--base-port", str(a.base_port),
           "--fleet", fleet, "--out", str(tmp)]
    if a.lockstep:
        cmd.append("--lockstep")
    sim = start(cmd, tmp / "sitl.log", env)
    up = None
    try:
        time.sleep(4)
        up = start([sys.executable, "-m", "fleet.cli", "up", "--drones", str(a.drones), "--controller", a.controller,
                    "--base-port", str(a.base_port), "--fleet", fleet, "--run-dir", str(tmp),
                    "--timeout", "300"], tmp / "fleet.log", env)
        deadline = time.monotonic() + 300
        while "companions up" not in (tmp / "fleet.log").read_text():
            if time.monotonic() > deadline or up.poll() is not None:
                raise RuntimeError("fleet did not come up: " + (tmp / "fleet.log").read_text()[-2000:])
            time.sleep(0.5)
        gcs(["arm", "--timeout", "30"], a.base_port, a.drones, fleet, env)
        gcs(["takeoff", "5", "--timeout", "30"], a.base_port, a.drones, fleet, env)
        time.sleep(12)
        gcs(["mission", "start", a.controller, "--timeout", "30"], a.base_port, a.drones, fleet, env)
        cs = clients(a.base_port, 1)
        pump(cs, 3.0)
        comp_pids = [int(p) for p in json.loads(Path(tempfile.gettempdir(), f"swarm-sitl-fleet-{fleet}-"
                                                     f"{a.base_port}.json").read_text())["companions"].values()]
        c0 = {p: cpu_s(p) for p in comp_pids}
        s0, w0 = cpu_s(sim.pid), time.monotonic()
        last0 = pump(cs, 1.0)
        last = pump(cs, a.seconds)
        w1 = time.monotonic()
        sim_cpu = (cpu_s(sim.pid) - s0) / (w1 - w0)
        comp_cpu = sorted((cpu_s(p) - c0[p]) / (w1 - w0) for p in comp_pids)
        if 0 not in last0 or 0 not in last:
            raise RuntimeError("no LOCAL_POSITION_NED from drone 0 in the measuring windows")
        rtf = (last[0] - last0[0]) / (w1 - w0 - 1.0)  # sim time between the two windows' last samples
    finally:
        if up is not None:
            stop(up)
        stop(sim)
    m = json.loads((tmp / "sim_metrics.json").read_text())
    return {"bench": "sitl_loop", "drones": a.drones, "lockstep": a.lockstep, "controller": a.controller,
            "rtf": round(rtf, 3), "sim_cpu_pct_of_core": round(100 * sim_cpu, 1),
            "companion_cpu_pct_median": round(100 * comp_cpu[len(comp_cpu) // 2], 1),
            "setpoint_age_ms": m.get("setpoint_age_ms"), "lockstep_timeouts": m.get("lockstep_timeouts"),
            "collisions": m.get("collisions")}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("what", choices=["cpu", "loop"])
    ap.add_argument("--drones", type=int, default=10)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--lockstep", action="store_true")
    ap.add_argument("--controller", default="hover")
    ap.add_argument("--base-port", type=int, default=39000)
    a = ap.parse_args()
    env = dict(os.environ)
    env.setdefault("SWARM_ZENOH_BASE_PORT", "56000")
    with tempfile.TemporaryDirectory() as d:
        res = bench_cpu(a, env, Path(d)) if a.what == "cpu" else bench_loop(a, env, Path(d))
    res["date"] = time.strftime("%Y-%m-%d")
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
