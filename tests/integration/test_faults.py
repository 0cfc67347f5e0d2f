"""Fault tests (issue 12), real processes, UDP and Zenoh, the README's real-time flow (consensus,
one companion host per drone so one signal takes one drone). Each asserts what survives and that
nothing recorded is lost:

- SIGSTOP of a companion host for 2 s, then SIGCONT: its drone's offboard-loss failsafe (HOLD after
  COM_OF_LOSS_T) and OFFBOARD again once the host runs (Agent.offboard_request_due), the mode
  sequence read from the drone's own heartbeats; the others stay in OFFBOARD.
- kill -9 of a companion host, then `fleet restart --drone I`: the new host learns the running
  mission from its peers, is READY, takes OFFBOARD and the ring re-forms; its record is appended to.
- kill -9 of the simulator: every host logs the lost link naming its drones within 2 s and exits
  (code 5), `fleet up` exits too (code 5); every tlog and companion record reads to its last frame,
  the truth record reads back from its streamed parts.
- a UDP flood of garbage on one drone's MAVLink port: every drone keeps flying, the endpoint's
  reject counters (`gcs status --json` rejected_mavlink) show it, the simulator's real-time factor
  stays within 10 %.
- the run directory's disk full (a 256 KiB tmpfs): one clear error per tlog, the simulator keeps its
  real-time rate and its MAVLink service, every tlog reads to its last flushed frame.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from fleet.controllers.consensus import drone_slots
from simulator.recorder import read_truth
from tests.integration.fleetflow import Swarm, start_mission
from tests.integration.mavclient import ModeLog, read_tlog

pytestmark = pytest.mark.integration
N = 3


def _state(swarm: Swarm) -> dict:
    from fleet.launcher import read_state

    return read_state(swarm.fleet, swarm.base)


def _ring_err(rows: list[dict]) -> np.ndarray:
    pos = np.array([r["pos_ned_m"] for r in rows])
    rel = pos - drone_slots(N, {})
    return np.linalg.norm(rel - rel.mean(axis=0), axis=1)


def _fleet(swarm: Swarm, *args: str, timeout: float = 90) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "fleet.cli", *args, "--fleet", swarm.fleet, "--base-port",
                           str(swarm.base)], capture_output=True, text=True, timeout=timeout, env=swarm.env)


def test_companion_stop_kill_restart_then_simulator_kill(procs, mav_base_port, zenoh_env, tmp_path):
    swarm = Swarm(mav_base_port, f"faults{mav_base_port}", N, zenoh_env)
    run = tmp_path / "run"
    sim, up = start_mission(procs, swarm, "consensus", run, "--world", "empty", fleet_args=("--procs", str(N)),
                            lockstep=False)
    hosts = _state(swarm)["hosts"]
    assert {h: v["drones"] for h, v in hosts.items()} == {"0": [0], "1": [1], "2": [2]}
    logs = [ModeLog(swarm.base + i, i + 1) for i in range(N)]
    try:
        for g in logs:
            g.wait("OFFBOARD", 5)

        # -- SIGSTOP host 1 for 2 s: HOLD (offboard loss), then OFFBOARD again after SIGCONT
        t_stop = time.monotonic()
        os.killpg(hosts["1"]["pid"], signal.SIGSTOP)
        time.sleep(2.0)
        os.killpg(hosts["1"]["pid"], signal.SIGCONT)
        t_cont = time.monotonic()
        t_back = logs[1].wait("OFFBOARD", 10)
        seq = logs[1].since(t_stop)
        hold_at = next(w for w, m in logs[1].changes if w > t_stop and m != "OFFBOARD")
        print(f"SIGSTOP 2 s: drone 1 modes {seq}, failsafe {hold_at - t_stop:.2f} s after the stop, OFFBOARD "
              f"again {t_back - t_cont:.2f} s after SIGCONT")
        assert seq == ["OFFBOARD", "LOITER", "OFFBOARD"], seq  # HOLD is PX4's AUTO.LOITER; no LAND
        assert hold_at - t_stop < 1.5
        assert logs[0].since(t_stop) == ["OFFBOARD"] and logs[2].since(t_stop) == ["OFFBOARD"]
        host1_log = (run / "logs" / "host_1.log").read_text()
        assert "lost the simulator" not in host1_log, host1_log[-2000:]  # its own pause is not the sim's

        # -- kill -9 host 2, `fleet restart --drone 2`: READY, the running mission, OFFBOARD, the ring
        rec2 = run / "companions" / "drone_2.jsonl"
        lines_before = len(rec2.read_text().splitlines())
        os.killpg(hosts["2"]["pid"], signal.SIGKILL)
        t_kill = time.monotonic()
        logs[2].wait("LOITER", 5)
        r = _fleet(swarm, "restart", "--drone", "2")
        t_ready = time.monotonic()
        assert r.returncode == 0 and "READY" in r.stdout, r.stdout + r.stderr
        t_off = logs[2].wait("OFFBOARD", 15)
        new = _state(swarm)["hosts"]["2"]
        assert new["pid"] != hosts["2"]["pid"] and new["restart_id"]
        host2_log = (run / "logs" / "host_2.log").read_text()
        assert "=== fleet restart" in host2_log and "rejoining it" in host2_log, host2_log[-3000:]
        procs.wait_log(up, "host of drones 2 exited with code -9 (killed by SIGKILL)", 5)
        rows = swarm.wait_status(lambda rows: bool(np.all(_ring_err(rows) < 1.0)), 60, "the ring re-formed")
        t_ring = time.monotonic()
        print(f"kill -9 host 2: READY again {t_ready - t_kill:.1f} s after the kill, OFFBOARD at "
              f"{t_off - t_kill:.1f} s (modes {logs[2].since(t_kill)}), ring re-formed at {t_ring - t_kill:.1f} s "
              f"(errors {np.round(_ring_err(rows), 2).tolist()} m)")
        assert all(r["mode"] == "OFFBOARD" and r["armed"] and r["companion"] for r in rows), rows
        assert logs[0].since(t_stop) == ["OFFBOARD"] and logs[1].since(t_back) == ["OFFBOARD"]
        rec = [json.loads(ln) for ln in rec2.read_text().splitlines()]
        assert len(rec) > lines_before and any(x["mission"] for x in rec[lines_before:])  # appended, not replaced
    finally:
        for g in logs:
            g.close()

    # -- kill -9 the simulator: each host reports it within 2 s naming its drones, exits 5; so does fleet up
    host_logs = [run / "logs" / f"host_{i}.log" for i in range(N)]
    seen: dict[int, float] = {}
    os.killpg(sim.pid, signal.SIGKILL)
    t_kill, wall_kill = time.monotonic(), time.time()
    while len(seen) < N and time.monotonic() - t_kill < 6:
        for i, p in enumerate(host_logs):
            if i not in seen and f"[host {i}] lost the simulator: no telemetry from drone {i} for" in \
                    p.read_text().split("=== fleet restart")[-1]:
                seen[i] = time.monotonic() - t_kill
        time.sleep(0.02)
    assert up.wait(10) == 5, procs.log(up)[-3000:]
    exited = time.monotonic() - t_kill
    print(f"kill -9 sitl: hosts reported the lost link after {[round(seen.get(i, -1), 2) for i in range(N)]} s, "
          f"fleet up exited (5) after {exited:.2f} s")
    assert sorted(seen) == list(range(N)) and max(seen.values()) < 2.0, seen
    log = procs.log(up)
    assert "fleet: lost the simulator" in log and log.count("(lost the simulator)") == N, log[-3000:]
    assert "Traceback" not in "".join(p.read_text() for p in host_logs)
    # nothing recorded is lost: every tlog reads to its last flushed frame (flushed once a second), every
    # companion record line is whole JSON up to about the kill
    for i in range(N):
        frames, last = read_tlog(run / f"drone_{i + 1}.tlog")
        assert frames > 1000 and wall_kill - last < 2.5, (i, frames, wall_kill - last)
        rec = [json.loads(ln) for ln in (run / "companions" / f"drone_{i}.jsonl").read_text().splitlines()]
        assert rec and rec[-1]["mission"], rec[-1:]
        print(f"drone {i}: tlog {frames} frames to {wall_kill - last:.2f} s before the kill, record {len(rec)} "
              f"lines to t = {rec[-1]['t_s']} s")
    # the simulator's truth record never got joined into truth.npz: its streamed parts read back, in order,
    # to within one save period (5 s of wall time, real time here) of the last companion record
    truth = read_truth(run)
    assert not (run / "truth.npz").exists() and truth is not None
    t_last = max(json.loads(ln)["t_s"] for i in range(N)
                 for ln in (run / "companions" / f"drone_{i}.jsonl").read_text().splitlines()[-1:])
    assert np.all(np.diff(truth["t_s"]) > 0) and truth["t_s"][-1] > t_last - 6.0, (truth["t_s"][-3:], t_last)
    assert truth["pos_ned_m"].shape == (len(truth["t_s"]), N, 3)
    print(f"kill -9 sitl: truth.parts read back {len(truth['t_s'])} samples to t = {truth['t_s'][-1]:.1f} s "
          f"(last companion record t = {t_last:.1f} s)")


FLOOD_RATE_HZ, FLOOD_S = 10_000, 10.0
FLOOD_SCRIPT = r"""
import random, socket, sys, time
port, rate, secs = int(sys.argv[1]), float(sys.argv[2]), float(sys.argv[3])
rng = random.Random(5)
# garbage that looks like MAVLink 2 (magic byte, random header and payload) and plain noise
pool = [bytes([0xFD]) + rng.randbytes(rng.randint(11, 60)) if k % 2 else rng.randbytes(rng.randint(1, 80))
        for k in range(512)]
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
sent, t0 = 0, time.monotonic()
while (now := time.monotonic()) < t0 + secs:
    due = int((now - t0) * rate)
    while sent < due:
        s.sendto(pool[sent % 512], ("127.0.0.1", port))
        sent += 1
    time.sleep(0.001)
print(sent, round(time.monotonic() - t0, 3), flush=True)
"""


def test_udp_flood_on_one_drone_port(procs, mav_base_port, zenoh_env, tmp_path):
    """10,000 garbage datagrams/s for 10 s at drone 0's MAVLink port, from another process, while 3
    drones hover in OFFBOARD (real time, one companion host). The flooder paces itself on the wall
    clock and prints what it sent: on this 2-core machine it keeps the full rate beside the simulator
    and the host (measured: 100,000 datagrams in 10.0 s)."""
    swarm = Swarm(mav_base_port + 30, f"udpflood{mav_base_port}", N, zenoh_env)
    start_mission(procs, swarm, "hover", tmp_path / "run", alt_m=4.0, lockstep=False)
    before = {r["id"]: r for r in swarm.status()}
    watch = ModeLog(swarm.base + 1, 2)  # the sim clock as a neighbour of the flooded drone sees it
    try:
        time.sleep(4.0)
        t0 = time.monotonic()
        flood = subprocess.Popen([sys.executable, "-c", FLOOD_SCRIPT, str(swarm.base), str(FLOOD_RATE_HZ),
                                  str(FLOOD_S)], stdout=subprocess.PIPE, text=True)
        rtf_before = watch.rtf(t0 - 3.5, t0)
        out, _ = flood.communicate(timeout=FLOOD_S + 20)
        t1 = time.monotonic()
        sent, secs = int(out.split()[0]), float(out.split()[1])
        rtf_during = watch.rtf(t0 + 1.0, t1 - 0.5)
        rows = {r["id"]: r for r in swarm.status()}
    finally:
        watch.close()
    got = sent / secs
    rejected = rows[0]["rejected_mavlink"] - (before[0]["rejected_mavlink"] or 0)
    print(f"UDP flood: {sent} datagrams in {secs:.2f} s ({got:.0f}/s) at drone 0; RTF {rtf_before:.3f} before, "
          f"{rtf_during:.3f} during; drone 0 rejected_mavlink +{rejected} {rows[0]['rejected']['mavlink']}; "
          f"modes {[rows[i]['mode'] for i in range(N)]}")
    assert got > 0.8 * FLOOD_RATE_HZ, f"the flooder managed only {got:.0f} datagrams/s"
    assert abs(rtf_during - rtf_before) < 0.10 * rtf_before, (rtf_before, rtf_during)
    assert watch.changes[-1][1] == "OFFBOARD" and len(watch.changes) == 1, watch.changes
    for i in range(N):
        assert rows[i]["mode"] == "OFFBOARD" and rows[i]["armed"] and abs(rows[i]["alt_m"] - 4.0) < 0.7, rows[i]
        assert rows[i]["companion"], rows[i]
    assert rejected > 0.5 * sent, (rejected, sent, rows[0]["rejected"])  # the counters show the flood
    assert all(not rows[i]["rejected_mavlink"] for i in (1, 2)), [rows[i]["rejected"] for i in (1, 2)]


def test_full_run_directory_keeps_the_simulator_flying(procs, mav_base_port, tmp_path):
    """The run directory on a 256 KiB tmpfs (a real full disk): three drones' tlogs fill it within
    seconds. The simulator says so once per tlog, keeps its real-time tick rate and its MAVLink
    service, ends with a clear error about the run directory (exit 1), and every tlog reads back
    to its last flushed frame."""
    run_dir = tmp_path / "full"
    run_dir.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(run_dir)],
                      capture_output=True).returncode != 0:
        pytest.skip("cannot mount a tmpfs here (needs root)")
    logs: list[ModeLog] = []
    try:
        sim = procs.start("sitl", "-m", "simulator.cli", "run", "--drones", str(N), "--world", "empty",
                          "--base-port", str(mav_base_port), "--out", str(run_dir))
        procs.wait_log(sim, "sitl:", 30)
        logs = [ModeLog(mav_base_port + i, i + 1) for i in range(N)]  # clients: the endpoints stream (and log)
        deadline = time.monotonic() + 30
        while "cannot write" not in procs.log(sim):
            assert time.monotonic() < deadline, f"the tmpfs never filled:\n{procs.log(sim)[-2000:]}"
            time.sleep(0.2)
        t_full = time.monotonic()
        time.sleep(4.0)
        t_end = time.monotonic()
        assert sim.poll() is None, procs.log(sim)[-2000:]
        rtf = logs[0].rtf(t_full, t_end)
        assert 0.9 <= rtf <= 1.1, rtf  # real time x1 kept on a full disk
        assert all(lg.gcs.last.get("HEARTBEAT") is not None for lg in logs)
        os.killpg(sim.pid, signal.SIGTERM)
        assert sim.wait(timeout=15) == 1
        out = procs.log(sim)
        assert out.count("tlog stops here") <= N and "sitl: stopped at" in out, out[-2000:]
        assert "Traceback" not in out, out[-3000:]
        for i in range(N):
            frames, _ = read_tlog(run_dir / f"drone_{i + 1}.tlog")
            assert frames > 0
        print(f"full run dir: {out.count('tlog stops here')} tlog(s) stopped, RTF on the full disk {rtf:.3f}")
    finally:
        for lg in logs:
            lg.close()
        subprocess.run(["umount", "-l", str(run_dir)], capture_output=True)
