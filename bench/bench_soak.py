"""Soak benchmark (not a test): a lockstep fleet flown for a long time with random companion-host
kills and restarts (issue 12).

    python bench/bench_soak.py [--drones 20] [--procs 4] [--sim-minutes 120] [--kill-every-s 180]

`sitl run --lockstep` + `fleet up --procs K --controller hover`, armed, taken off, hover mission
started; then every --kill-every-s of sim time one random host (seeded) is killed with SIGKILL and
brought back with `fleet restart --drone I`; its drones that are still armed rejoin the mission with
the restarted companion, and the ones the loss failsafe has landed meanwhile are armed and taken off
again once they are on the ground. Measures: process crashes (a supervisor or a
host that exited without being killed, a simulator that stopped), RSS of every process sampled
each sim minute and its growth from the 10th sim minute to the end (processes alive for both),
restart times, lockstep timeouts and collisions, and whether every tlog and truth.npz reads back.
Prints one JSON line. Run under `flock /tmp/swarm-bench.lock`; ports from --base-port and
SWARM_ZENOH_BASE_PORT.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_fleet import rss_mb
from bench_sitl import clients, gcs, pump, start, stop
from pymavlink import mavutil


def _host_drones(state: dict) -> dict[int, tuple[int, list[int]]]:
    """host id -> (pid, drone ids) from the fleet's state file."""
    return {int(h): (int(v["pid"]), [int(d) for d in v["drones"]]) for h, v in state["hosts"].items()}


def _tlog_frames(path: Path, check_last: int = 200) -> int:
    """Frames of a tlog if it reads to its end (-1 if not): the (timestamp, MAVLink 2 frame) records
    walked by their length fields, the last `check_last` frames decoded by pymavlink (a full pymavlink
    read of a 2 h, 12 MB-per-20-min log takes minutes per drone)."""
    data = path.read_bytes()
    starts, i = [], 0
    while i + 8 + 12 <= len(data):
        if data[i + 8] == 253:
            end = i + 8 + 12 + data[i + 9] + (13 if data[i + 10] & 1 else 0)
        elif data[i + 8] == 254:  # MAVLink 1
            end = i + 8 + 8 + data[i + 9]
        else:
            return -1
        if end > len(data):
            break  # a truncated last record: what was flushed before it counts
        starts.append(i)
        i = end
    tail = path.with_suffix(".tail.tlog")
    tail.write_bytes(data[starts[-check_last]:i] if starts else b"")
    mlog = mavutil.mavlink_connection(str(tail), dialect="ardupilotmega")
    good = 0
    while (m := mlog.recv_match()) is not None:
        good += m.get_type() != "BAD_DATA"
    mlog.close()
    tail.unlink()
    return len(starts) if good == min(check_last, len(starts)) else -1


def _status_rows(base: int, n: int, fleet: str, env: dict) -> dict[int, dict]:
    """drone id -> its `gcs status --json` row ({} if the status could not be read)."""
    st = subprocess.run([sys.executable, "-m", "gcs.cli", "status", "--json", "--drones", str(n), "--base-port",
                         str(base), "--fleet", fleet], env=env, capture_output=True, text=True, timeout=60)
    try:
        rows = json.loads(st.stdout)
        rows = rows.get("drones", rows) if isinstance(rows, dict) else rows
        return {int(r["id"]): r for r in rows}
    except (ValueError, AttributeError, KeyError, TypeError):
        return {}


def _states(base: int, n: int, fleet: str, env: dict) -> dict[int, tuple[str, str]]:
    """drone id -> (state word, mode) from `gcs status --json` ({} if the status could not be read)."""
    return {i: (str(r.get("state")), str(r.get("mode"))) for i, r in _status_rows(base, n, fleet, env).items()}


def _wait_altitude(drones: list[int], alt_m: float, base: int, n: int, fleet: str, env: dict,
                   timeout_s: float = 120.0) -> bool:
    """Until each of `drones` is above alt_m (the hover mission holds where it starts, so it must not
    start before the takeoff climbed; `gcs takeoff` returns at the command's ack)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        rows = _status_rows(base, n, fleet, env)
        if all((rows.get(d, {}).get("alt_m") or 0.0) >= alt_m for d in drones):
            return True
        time.sleep(0.5)
    return False


def _wait_settled(drones: list[int], base: int, n: int, fleet: str, env: dict,
                  timeout_s: float = 120.0) -> tuple[float | None, list[int]]:
    """After a host restart: wall seconds until each of `drones` is on the ground (LANDED or
    DISARMED: the loss failsafe landed it) or flying OFFBOARD again (still armed, it rejoined the
    mission with its restarted companion), and the ones on the ground; (None, those) after timeout_s."""
    w = time.monotonic()
    while True:
        rows = _states(base, n, fleet, env)
        grounded = [d for d in drones if rows.get(d, ("", ""))[0] in ("LANDED", "DISARMED")]
        rejoined = [d for d in drones if rows.get(d, ("", "")) == ("FLYING", "OFFBOARD")]
        if len(grounded) + len(rejoined) == len(drones):
            return round(time.monotonic() - w, 1), grounded
        if time.monotonic() - w > timeout_s:
            return None, grounded
        time.sleep(1.0)


def soak(a: argparse.Namespace, env: dict, out: Path) -> dict:
    from fleet.launcher import read_state

    fleet, base, n = f"soak{os.getpid()}", a.base_port, a.drones
    rng = random.Random(a.seed)
    sim = start([sys.executable, "-m", "simulator.cli", "run", "--drones", str(n), "--world", "empty", "--lockstep",
                 "--base-port", str(base), "--fleet", fleet, "--out", str(out)], out / "sitl.log", env)
    up = None
    result: dict = {"bench": "soak", "drones": n, "procs": a.procs, "sim_minutes": a.sim_minutes,
                    "kill_every_s": a.kill_every_s, "kills": 0, "restart_s": [],
                    "settle_s": [], "rejoined_flying": 0, "rejoin_errors": 0}
    rss: dict[str, list[tuple[float, float]]] = {}
    try:
        time.sleep(3)
        up = start([sys.executable, "-m", "fleet.cli", "up", "--drones", str(n), "--controller", "hover",
                    "--procs", str(a.procs), "--base-port", str(base), "--fleet", fleet, "--run-dir", str(out),
                    "--timeout", "300"], out / "fleet.log", env)
        deadline = time.monotonic() + 300
        while "companions up" not in (out / "fleet.log").read_text():
            if time.monotonic() > deadline or up.poll() is not None:
                raise RuntimeError("fleet did not come up: " + (out / "fleet.log").read_text()[-2000:])
            time.sleep(0.5)
        gcs(["arm", "--timeout", "30"], base, n, fleet, env)
        gcs(["takeoff", "5", "--timeout", "30"], base, n, fleet, env)
        if not _wait_altitude(list(range(n)), 4.0, base, n, fleet, env):
            raise RuntimeError("the drones did not climb to 4 m after `gcs takeoff 5`")
        gcs(["mission", "start", "hover", "--timeout", "60"], base, n, fleet, env)
        cs = clients(base, 1)
        t_end_s = 60.0 * a.sim_minutes
        t_s = pump(cs, 2.0).get(0, 0.0)
        next_kill, next_rss, wall0 = t_s + a.kill_every_s, t_s, time.monotonic()
        while t_s < t_end_s:
            t_s = pump(cs, 1.0).get(0, t_s)
            if sim.poll() is not None or up.poll() is not None:
                raise RuntimeError(f"sitl exited {sim.poll()}, fleet up exited {up.poll()}")
            hosts = _host_drones(read_state(fleet, base))
            if t_s >= next_rss:
                next_rss += 60.0
                for name, pid in [("sim", sim.pid), ("supervisor", up.pid)] + [(f"host{h}:{p}", p)
                                                                              for h, (p, _) in hosts.items()]:
                    try:
                        rss.setdefault(name, []).append((t_s, rss_mb(pid)))
                    except OSError:
                        pass
            if t_s >= next_kill:
                next_kill += a.kill_every_s
                h = rng.choice(sorted(hosts))
                pid, drones = hosts[h]
                os.kill(pid, signal.SIGKILL)
                result["kills"] += 1
                w = time.monotonic()
                r = subprocess.run([sys.executable, "-m", "fleet.cli", "restart", "--drone", str(drones[0]),
                                    "--fleet", fleet, "--base-port", str(base)], env=env, capture_output=True,
                                   text=True, timeout=120)
                result["restart_s"].append(round(time.monotonic() - w, 1) if r.returncode == 0 else None)
                settled_s, grounded = _wait_settled(drones, base, n, fleet, env)
                result["settle_s"].append(settled_s)
                result["rejoined_flying"] += len(drones) - len(grounded)
                sel = ",".join(str(d) for d in grounded)
                for cmd in [] if not grounded else (["arm", "--timeout", "30"], ["takeoff", "5", "--timeout", "30"]):
                    try:
                        subprocess.run([sys.executable, "-m", "gcs.cli", *cmd, "--drone", sel, "--drones", str(n),
                                        "--base-port", str(base), "--fleet", fleet], env=env, check=True,
                                       capture_output=True, timeout=120)
                    except (subprocess.CalledProcessError, subprocess.TimeoutExpired):
                        result["rejoin_errors"] += 1
        result["wall_s"] = round(time.monotonic() - wall0, 1)
        states = _states(base, n, fleet, env)
        result["flying_at_end"] = sum(1 for v in states.values() if v[0] == "FLYING") if states else None
        result["rtf"] = round(t_s / result["wall_s"], 3)
        for c in cs:
            c.close()
    finally:
        if up is not None:
            stop(up)
        stop(sim)
    fleet_log = (out / "fleet.log").read_text(errors="replace")
    result["unexpected_exits"] = sum(1 for line in fleet_log.splitlines()
                                     if "exited with code" in line and "SIGKILL" not in line)
    result["sim_exit"] = sim.returncode
    growth = {}
    for name, pts in rss.items():
        at10 = [r for t, r in pts if t >= 600.0]
        if len(at10) >= 2:
            growth[name] = round(100.0 * (at10[-1] - at10[0]) / at10[0], 1)
    result["rss_growth_pct_after_10_min"] = growth
    result["rss_mb_end"] = {k: round(v[-1][1], 0) for k, v in rss.items()}
    result["rss_mb_every_10_min"] = {k: [round(r) for t, r in rss[k] if round(t) % 600 < 60]
                                     for k in ("sim", "supervisor") if k in rss}
    m = json.loads((out / "sim_metrics.json").read_text())
    result.update(lockstep_timeouts=m.get("lockstep_timeouts"), collisions=m.get("collisions"))
    with np.load(out / "truth.npz", allow_pickle=True) as z:
        result["truth_samples"] = int(len(z["t_s"]))
        flying = z["armed"] & (-z["pos_ned_m"][:, :, 2] > 1.0)
        result["drones_above_1m_median"] = float(np.median(flying.sum(axis=1)))
    frames = [_tlog_frames(p) for p in sorted(out.glob("drone_*.tlog"))]
    result["tlogs_readable"] = f"{sum(f > 0 for f in frames)}/{len(frames)}"
    result["tlog_frames_total"] = sum(max(f, 0) for f in frames)
    result["date"] = time.strftime("%Y-%m-%d")
    return result


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--drones", type=int, default=20)
    ap.add_argument("--procs", type=int, default=4)
    ap.add_argument("--sim-minutes", type=float, default=120.0)
    ap.add_argument("--kill-every-s", type=float, default=180.0, help="sim seconds between host kills")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--base-port", type=int, default=15500)
    ap.add_argument("--out", type=Path, default=None, help="run directory (default: a temporary one)")
    a = ap.parse_args()
    env = dict(os.environ)
    if a.out is not None:
        a.out.mkdir(parents=True, exist_ok=True)
        print(json.dumps(soak(a, env, a.out)))
    else:
        with tempfile.TemporaryDirectory() as tmp:
            print(json.dumps(soak(a, env, Path(tmp))))
    return 0


if __name__ == "__main__":
    sys.exit(main())
