"""SITL benchmark (not a test): the simulator process's CPU with every endpoint streaming.

  python bench/bench_sitl.py cpu --drones 50 --seconds 20
      `sitl run` with N drones in real time, one MAVLink client per drone (so every endpoint
      streams its default telemetry), CPU of the simulator process (% of one core).
  (closed loops with companion hosts: bench/bench_fleet.py)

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
from pymavlink import mavutil

CLK = os.sysconf("SC_CLK_TCK")


def cpu_s(pid: int) -> float:
    """utime + stime of a process (s), from /proc."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK


def calibration_s() -> float:
    """Wall seconds of `for i in range(10_000_000): s += i` run at module level (as `python -c`
    runs it: the figure BENCHMARKS.md quotes) here and now: how fast this shared machine is at the
    moment (0.8-0.97 s on a quiet evening, 1.1-1.9 s on a loaded one); quote it with a CPU figure."""
    t0 = time.perf_counter()
    exec("s = 0\nfor i in range(10_000_000):\n    s += i", {})
    return round(time.perf_counter() - t0, 2)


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


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("what", choices=["cpu"])
    ap.add_argument("--drones", type=int, default=10)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--base-port", type=int, default=39000)
    a = ap.parse_args()
    env = dict(os.environ)
    env.setdefault("SWARM_ZENOH_BASE_PORT", "56000")
    with tempfile.TemporaryDirectory() as d:
        res = bench_cpu(a, env, Path(d))
    res["date"] = time.strftime("%Y-%m-%d")
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
