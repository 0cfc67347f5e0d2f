"""Simulator-only cost benchmarks (not tests).

  python bench/bench_sim_tick.py step --drones 50 [--att pid|belbic|eso] [--seconds 5] [--reps 3]
      Simulation.step() + autopilot for N hovering drones in OFFBOARD (one SET_ATTITUDE_TARGET per
      drone per 20 ms control tick through Autopilot.set_attitude_target, as the batch runner does),
      no sockets: wall ms per simulated second (500 physics steps + 50 control ticks), median of reps.
  python bench/bench_sim_tick.py lockstep --drones 50 [--seconds 10]
      `sitl run --lockstep --no-truth` with an instant fleet: one process with N raw UDP sockets
      answers every LOCAL_POSITION_NED at once with a SET_ATTITUDE_TARGET stamped with its time, so
      only the simulator's cost is measured. Reports wall ms per 20 ms tick and simulator CPU ms per
      tick (from /proc).
  python bench/bench_sim_tick.py realtime --drones 50 [--world scenarios/flock50.toml] [--seconds 20]
      `sitl run` in real time (its world, tlogs in --out, truth on Zenoh) with the same instant
      fleet, every drone switched to OFFBOARD after take-off (as a mission does): the simulator's
      CPU in % of one core, without the companion hosts competing for the cores (goal 6 of issue
      11 measures it inside the full fleet: bench_fleet.py run).
  --profile (step): cProfile of one run, top 25 by tottime.

Prints one JSON line per run. Ports: --base-port (default 39300).
"""

from __future__ import annotations

import argparse
import cProfile
import json
import os
import pstats
import select
import socket
import statistics
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_sitl import cpu_s, stop

ATT = {"pid": 0, "belbic": 1, "eso": 2}


# ---- step ----------------------------------------------------------------------------------------

def hover_sim(n: int, att: int, seed: int = 0, batch: bool = False):
    """N drones airborne in OFFBOARD with hover setpoints streaming; returns (sim, tick function).

    batch: setpoints through Autopilot.set_attitude_targets (one vectorised call per tick) instead
    of one set_attitude_target call per drone."""
    from simulator.sim import Simulation

    sim = Simulation(n, seed=seed)
    ap = sim.autopilot
    for i in range(n):
        ap.set_param(i, "ATT_CTRL", float(att))
        ap.arm(i)
        ap.takeoff(i, 5.0)
    thr = float(sim.airframe.hover_thrust_01)
    q = (1.0, 0.0, 0.0, 0.0)
    idx = np.arange(n)
    qs = np.tile(np.array(q), (n, 1))
    rates = np.zeros((n, 3))

    def tick() -> None:
        t = sim.t_s
        if batch:
            ap.set_attitude_targets(idx, t, 7, qs, rates, thr)
        else:
            for i in range(n):
                ap.set_attitude_target(i, t, 7, q, (0.0, 0.0, 0.0), thr)
        for _ in range(10):
            sim.step()

    while sim.t_s < 8.0:  # take off, stream setpoints, enter OFFBOARD
        tick()
        if 6.0 < sim.t_s < 6.1:
            for i in range(n):
                ap.set_mode(i, 6, 0)
    assert np.all(ap.mode == 5), ap.mode
    return sim, tick


def bench_step(a: argparse.Namespace) -> list[dict]:
    out = []
    for n in a.drones:
        sim, tick = hover_sim(n, ATT[a.att], batch=a.batch_setpoints)
        if a.profile:
            prof = cProfile.Profile()
            prof.runcall(lambda f=tick: [f() for _ in range(int(a.seconds * 50))])
            pstats.Stats(prof).sort_stats("tottime").print_stats(25)
            continue
        per_s = []
        for _ in range(a.reps):
            w0 = time.perf_counter()
            for _ in range(int(a.seconds * 50)):
                tick()
            per_s.append((time.perf_counter() - w0) / a.seconds * 1e3)
        out.append({"bench": "sim_step", "drones": n, "att": a.att, "batch_setpoints": a.batch_setpoints,
                    "ms_per_sim_s": round(statistics.median(per_s), 2),
                    "runs": [round(x, 2) for x in per_s], "ceiling_rtf": round(1e3 / statistics.median(per_s), 1)})
    return out


# ---- lockstep ------------------------------------------------------------------------------------

_LPN = 32  # LOCAL_POSITION_NED


def _lpn_times(data: bytes) -> list[int]:
    """time_boot_ms of every LOCAL_POSITION_NED frame in a datagram (MAVLink 2, unsigned)."""
    out = []
    k, n = 0, len(data)
    while k + 12 <= n:
        if data[k] != 253:
            break
        plen = data[k + 1]
        signed = data[k + 2] & 1
        mid = data[k + 7] | (data[k + 8] << 8) | (data[k + 9] << 16)
        if mid == _LPN:
            out.append(int.from_bytes(data[k + 10 : k + 10 + min(plen, 4)].ljust(4, b"\x00"), "little"))
        k += 12 + plen + (13 if signed else 0)
    return out


def bench_instant_fleet(a: argparse.Namespace, n: int, realtime: bool = False) -> dict:
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink.dialects.v20 import ardupilotmega as M

    from simulator.mavlink.framing import Encoder, Parser

    env = dict(os.environ)
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "sitl.log"
        fh = log.open("w")
        mode = ["--world", a.world, "--out", str(Path(tmp) / "run")] if realtime else ["--lockstep", "--no-truth"]
        sim = subprocess.Popen([sys.executable, "-m", "simulator.cli", "run", "--drones", str(n), *mode,
                                "--base-port", str(a.base_port)], stdout=fh, stderr=subprocess.STDOUT,
                               env=env, start_new_session=True)
        fh.close()
        socks = []
        try:
            deadline = time.monotonic() + 60
            while "pid" not in log.read_text():
                if time.monotonic() > deadline or sim.poll() is not None:
                    raise RuntimeError(log.read_text())
                time.sleep(0.2)
            encs = []
            for i in range(n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
                s.connect(("127.0.0.1", a.base_port + i))
                s.setblocking(False)
                socks.append(s)
                encs.append(Encoder(Parser(None, srcSystem=200, srcComponent=191)))
            hb = [e.pack(M.MAVLink_heartbeat_message, (0, 18, 8, 0, 0, 3)) for e in encs]
            for i, s in enumerate(socks):
                s.send(hb[i])
            time.sleep(0.5)
            for i, s in enumerate(socks):  # arm and take off (real time pacing until the first answer)
                s.send(encs[i].pack(M.MAVLink_command_long_message,
                                    (1, 0, 0, 0, 0, 0, 0, M.MAV_CMD_COMPONENT_ARM_DISARM, i + 1, 1, 0)))
                s.send(encs[i].pack(M.MAVLink_command_long_message,
                                    (0, 0, 0, 0, 0, 0, 5.0, M.MAV_CMD_NAV_TAKEOFF, i + 1, 1, 0)))
            sat = struct.Struct("<I4f4fBBB")  # SET_ATTITUDE_TARGET wire order (without extensions)
            last_t = [0] * n
            fd_of = {s.fileno(): i for i, s in enumerate(socks)}
            poller = select.poll()
            for s in socks:
                poller.register(s.fileno(), select.POLLIN)

            def answer_loop(seconds: float) -> None:
                end = time.monotonic() + seconds
                next_hb = 0.0
                while time.monotonic() < end:
                    if time.monotonic() > next_hb:
                        next_hb = time.monotonic() + 1.0
                        for i, s in enumerate(socks):
                            s.send(hb[i])
                    for fd, _ in poller.poll(100):
                        i = fd_of[fd]
                        s = socks[i]
                        while True:
                            try:
                                data = s.recv(65535)
                            except BlockingIOError:
                                break
                            for t_ms in _lpn_times(data):
                                last_t[i] = max(last_t[i], t_ms)
                                payload = sat.pack(t_ms, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.5, i + 1, 1, 7)
                                s.send(encs[i]._frame(82, M.MAVLink_set_attitude_target_message.crc_extra, payload))

            answer_loop(8.0)  # take off and settle in lockstep
            if realtime:  # then fly the setpoints, as a swarm mission does (all drones OFFBOARD)
                for i, s in enumerate(socks):
                    s.send(encs[i].pack(M.MAVLink_command_long_message,
                                        (1, 6, 0, 0, 0, 0, 0, M.MAV_CMD_DO_SET_MODE, i + 1, 1, 0)))
                answer_loop(2.0)
            c0, w0, t0, f0 = cpu_s(sim.pid), time.monotonic(), max(last_t), time.process_time()
            answer_loop(a.seconds)
            c1, w1, t1, f1 = cpu_s(sim.pid), time.monotonic(), max(last_t), time.process_time()
            ticks = (t1 - t0) / 20.0
            if ticks <= 0:
                raise RuntimeError("no ticks advanced: " + log.read_text()[-2000:])
            if realtime:
                return {"bench": "sim_realtime", "drones": n, "world": a.world, "seconds": a.seconds,
                        "sim_cpu_pct_of_core": round(100 * (c1 - c0) / (w1 - w0), 1),
                        "fake_fleet_cpu_pct_of_core": round(100 * (f1 - f0) / (w1 - w0), 1),
                        "rtf": round((t1 - t0) / 1e3 / (w1 - w0), 3)}
            return {"bench": "sim_lockstep", "drones": n, "ticks": int(ticks),
                    "wall_ms_per_tick": round((w1 - w0) / ticks * 1e3, 3),
                    "sim_cpu_ms_per_tick": round((c1 - c0) / ticks * 1e3, 3),
                    "fake_fleet_cpu_ms_per_tick": round((f1 - f0) / ticks * 1e3, 3),
                    "rtf": round((t1 - t0) / 1e3 / (w1 - w0), 3)}
        finally:
            for s in socks:
                s.close()
            stop(sim)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("what", choices=["step", "lockstep", "realtime"])
    ap.add_argument("--drones", type=int, nargs="+", default=[50])
    ap.add_argument("--att", choices=sorted(ATT), default="pid")
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--profile", action="store_true")
    ap.add_argument("--batch-setpoints", action="store_true",
                    help="step: setpoints through Autopilot.set_attitude_targets (one call per tick)")
    ap.add_argument("--world", default="scenarios/flock50.toml", help="realtime: the world or scenario file")
    ap.add_argument("--base-port", type=int, default=39300)
    a = ap.parse_args()
    if a.what == "step":
        rows = bench_step(a)
    else:
        rows = []
        rt = a.what == "realtime"
        key = "sim_cpu_pct_of_core" if rt else "wall_ms_per_tick"
        for n in a.drones:
            runs = sorted((bench_instant_fleet(a, n, realtime=rt) for _ in range(a.reps)), key=lambda r: r[key])
            med = dict(runs[len(runs) // 2])
            med["runs_" + key] = [r[key] for r in runs]
            if not rt:
                med["runs_sim_cpu_ms_per_tick"] = [r["sim_cpu_ms_per_tick"] for r in runs]
            rows.append(med)
    for r in rows:
        r["date"] = time.strftime("%Y-%m-%d")
        print(json.dumps(r), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
