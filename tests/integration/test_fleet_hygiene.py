"""Process hygiene and hostile input (issue 12), with real processes, UDP and Zenoh:

- a stale state file (its supervisor pid now names another process: the start time differs) is
  taken over by `fleet up` with a warning; a live fleet on the same port still refuses;
- `fleet down` finds orphaned hosts (supervisor killed with SIGKILL while a host could not act on
  its death signal) by /proc even with the state file gone, and leaves no `fleet host` process;
- a garbage flood on the fleet's Zenoh keys is dropped, counted and logged as at most one summary
  line per second per reason, and `gcs status --json` shows the counts (bus and MAVLink);
- a companion that hears no truth while the radio needs it is FAILED, not READY.
"""

from __future__ import annotations

import json
import os
import random
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import pytest

from fleet.launcher import find_orphans, proc_start_time
from tests.integration.fleetflow import Swarm

pytestmark = pytest.mark.integration


def _state_path(fleet: str, base: int) -> Path:
    return Path(tempfile.gettempdir()) / f"swarm-sitl-fleet-{fleet}-{base}.json"


def _fleet_hosts(fleet: str) -> list[int]:
    """Every live `fleet host` process of this fleet (any parent), by /proc cmdline."""
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            argv = (d / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"fleet.cli" in argv and b"host" in argv and fleet.encode() in argv and proc_start_time(int(d.name)):
            out.append(int(d.name))
    return out


def _sim(procs, n: int, base: int, fleet: str, run_dir: Path, *extra: str):
    sim = procs.start("sitl", "-m", "simulator.cli", "run", "--drones", str(n), "--base-port", str(base),
                      "--fleet", fleet, "--out", str(run_dir), *extra)
    procs.wait_log(sim, "sitl:", 30)
    return sim


def _up(procs, name: str, n: int, base: int, fleet: str, run_dir: Path, *extra: str):
    return procs.start(name, "-m", "fleet.cli", "up", "--drones", str(n), "--controller", "consensus",
                       "--base-port", str(base), "--fleet", fleet, "--run-dir", str(run_dir), *extra)


def test_stale_state_file_is_taken_over_and_a_live_fleet_still_refuses(procs, mav_base_port, tmp_path):
    base, fleet = mav_base_port, f"stale{mav_base_port}"
    path = _state_path(fleet, base)
    # a supervisor pid that is alive (this test) but not the process that wrote the file
    path.write_text(json.dumps({"supervisor_pid": os.getpid(), "supervisor_start": 1, "hosts": {}}))
    try:
        _sim(procs, 2, base, fleet, tmp_path / "run")
        up = _up(procs, "fleet", 2, base, fleet, tmp_path / "run")
        procs.wait_log(up, "companions up", 90)
        log = procs.log(up)
        assert "warning: taking over the stale state file" in log, log
        state = json.loads(path.read_text())
        assert state["supervisor_pid"] == up.pid and state["supervisor_start"] == proc_start_time(up.pid)
        assert all(h["start"] == proc_start_time(h["pid"]) for h in state["hosts"].values())
        second = subprocess.run([sys.executable, "-m", "fleet.cli", "up", "--drones", "2", "--controller", "consensus",
                                 "--base-port", str(base), "--fleet", fleet, "--run-dir", str(tmp_path / "run2")],
                                capture_output=True, text=True, timeout=60, env=procs.env)
        assert second.returncode == 2 and "already up" in second.stderr, second.stderr
        r = subprocess.run([sys.executable, "-m", "fleet.cli", "down", "--base-port", str(base), "--fleet", fleet],
                           capture_output=True, text=True, timeout=60, env=procs.env)
        assert r.returncode == 0 and "stopped" in r.stdout, r.stdout + r.stderr
        up.wait(10)
        assert not path.exists() and not _fleet_hosts(fleet)
    finally:
        path.unlink(missing_ok=True)


def test_fleet_down_stops_orphans_after_supervisor_sigkill(procs, mav_base_port, tmp_path):
    base, fleet = mav_base_port + 10, f"orphan{mav_base_port}"
    path = _state_path(fleet, base)
    try:
        _sim(procs, 3, base, fleet, tmp_path / "run")
        # hosts without their parent-death signal: what a host that could not act on it (or a
        # supervisor older than PR_SET_PDEATHSIG) leaves behind when its supervisor is SIGKILLed
        procs.env = {**procs.env, "SWARM_TEST_NO_PDEATHSIG": "1"}
        up = _up(procs, "fleet", 3, base, fleet, tmp_path / "run", "--procs", "3")
        procs.wait_log(up, "companions up", 90)
        hosts = sorted(h["pid"] for h in json.loads(path.read_text())["hosts"].values())
        assert hosts == sorted(_fleet_hosts(fleet)) and len(hosts) == 3
        assert find_orphans(fleet, base) == []  # their supervisor is alive
        os.kill(up.pid, signal.SIGKILL)
        up.wait(5)
        time.sleep(1.0)
        assert sorted(_fleet_hosts(fleet)) == hosts  # orphans, still flying
        assert find_orphans(fleet, base) == hosts
        path.unlink()  # not even a state file: fleet down finds the orphans by /proc
        t0 = time.monotonic()
        r = subprocess.run([sys.executable, "-m", "fleet.cli", "down", "--base-port", str(base), "--fleet", fleet],
                           capture_output=True, text=True, timeout=60, env=procs.env)
        assert r.returncode == 0 and "orphaned companion host" in r.stdout, r.stdout + r.stderr
        assert not _fleet_hosts(fleet), "a fleet host survived fleet down"
        assert time.monotonic() - t0 < 8
        r = subprocess.run([sys.executable, "-m", "fleet.cli", "down", "--base-port", str(base), "--fleet", fleet],
                           capture_output=True, text=True, timeout=60, env=procs.env)
        assert r.returncode == 1 and "no running fleet" in r.stderr  # nothing left to stop
    finally:
        path.unlink(missing_ok=True)


FLOOD_S = 5.0
_BAD_LINE = re.compile(r"dropped (?P<n>\d+) bad (?P<source>\w+) message\(s\).*?\((?P<reason>\w+); \d+ so far\)")
FLOOD_SCRIPT = r"""
import os, random, sys, time
from swarm_wire.zenoh_session import open_session
from swarm_wire.ports import GCS_SLOT_BASE, zenoh_config
base, fleet, n, secs = int(sys.argv[1]), sys.argv[2], int(sys.argv[3]), float(sys.argv[4])
s = open_session(zenoh_config(base, GCS_SLOT_BASE + 5))
time.sleep(1.0)
keys = {"mission": f"swarm/{fleet}/mission", "state": f"swarm/{fleet}/drone/0/state", "truth": f"swarm/{fleet}/truth",
        "stats": f"swarm/{fleet}/drone/1/stats", "ack": f"swarm/{fleet}/drone/0/mission_ack"}
pubs = {k: s.declare_publisher(v) for k, v in keys.items()}
rng = random.Random(7)
count = dict.fromkeys(keys, 0)
t_end = time.monotonic() + secs
while time.monotonic() < t_end:
    for k, p in pubs.items():
        p.put(bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 64))))
        count[k] += 1
    time.sleep(0.001)
time.sleep(0.5)
print(" ".join(f"{k}={v}" for k, v in count.items()), flush=True)
s.close()
"""


def test_garbage_flood_is_counted_and_log_lines_are_rate_limited(procs, mav_base_port, zenoh_env, tmp_path):
    base, fleet, n = mav_base_port + 20, f"flood{mav_base_port}", 2
    run = tmp_path / "run"
    _sim(procs, n, base, fleet, run)
    up = _up(procs, "fleet", n, base, fleet, run)
    procs.wait_log(up, "companions up", 90)
    host_log = run / "logs" / "host_0.log"
    before = len(host_log.read_text().splitlines())
    # garbage MAVLink to drone 0's endpoint too: its reject counters must show in gcs status
    rng = random.Random(3)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        for _ in range(300):
            tx.sendto(bytes([0xFD]) + bytes(rng.getrandbits(8) for _ in range(40)), ("127.0.0.1", base))
    flood = subprocess.run([sys.executable, "-c", FLOOD_SCRIPT, str(base), fleet, str(n), str(FLOOD_S)],
                           capture_output=True, text=True, timeout=60, env=zenoh_env)
    assert flood.returncode == 0, flood.stderr
    sent = {k: int(v) for k, v in (kv.split("=") for kv in flood.stdout.split())}
    assert sent["mission"] > 500, sent
    time.sleep(1.5)  # the last summaries (flush once a second)
    assert up.poll() is None and "exited" not in procs.log(up), procs.log(up)
    lines = host_log.read_text().splitlines()[before:]
    bad = [m for m in map(_BAD_LINE.search, lines) if m]
    per_reason = Counter((m["source"], m["reason"]) for m in bad)
    # at most one line per second per reason (+1: the first message of a reason is logged at once)
    assert bad and max(per_reason.values()) <= FLOOD_S + 3, per_reason
    assert len(lines) < 200, f"{len(lines)} log lines during the flood"
    logged = Counter()
    for m in bad:
        logged[m["source"]] += int(m["n"])
    print(f"flood: sent {sent}; {len(lines)} host log lines, {len(bad)} bad-input lines, per reason "
          f"{dict(per_reason)}, logged counts {dict(logged)}")
    swarm = Swarm(base, fleet, n, zenoh_env)
    rows = swarm.status()
    print("status rejected:", [(r["id"], r["rejected_mavlink"], r["rejected_bus"], r["rejected"]) for r in rows])
    assert len(rows) == n
    for r in rows:
        assert r["companion"] and r["rejected_bus"] is not None, r
        rej = r["rejected"]["bus"]
        mission = sum(rej.get("mission", {}).values())
        assert 0 < mission <= sent["mission"], (rej, sent)
        assert sum(rej.get("state", {}).values()) > 0 and sum(rej.get("truth", {}).values()) > 0, rej
        assert r["rejected_bus"] == sum(sum(v.values()) for v in rej.values())
    # every rejected message is in exactly one log line (host 0 hosts both drones: same counts)
    assert {src: sum(v.values()) for src, v in rows[0]["rejected"]["bus"].items()} == dict(logged), (logged, rows[0])
    garbage = ("bad_crc", "parse_errors", "unknown_msgid")
    assert rows[0]["rejected_mavlink"] > 0 and any(rows[0]["rejected"]["mavlink"].get(k) for k in garbage), rows[0]
    assert not any(rows[1]["rejected"]["mavlink"].get(k) for k in garbage), rows[1]
    # and the companions still answer a real mission command
    r = swarm.gcs("mission", "stop")
    assert r.returncode == 0, r.stdout + r.stderr


def test_companion_without_truth_is_failed_not_ready(procs, mav_base_port, zenoh_env, tmp_path):
    base, fleet, n = mav_base_port + 30, f"blind{mav_base_port}", 2
    run = tmp_path / "run"
    _sim(procs, n, base, fleet, run, "--no-truth")
    procs.env = {**procs.env, "SWARM_LINK_CHECK_S": "2"}
    t0 = time.monotonic()
    up = _up(procs, "fleet", n, base, fleet, run, "--range", "50")
    assert up.wait(60) == 1
    log = procs.log(up)
    assert "FAILED" in log and "ground truth" in log and "not ready" in log, log
    host = (run / "logs" / "host_0.log").read_text()
    assert "retrying the Zenoh link" in host and "READY" not in host, host
    assert time.monotonic() - t0 < 40
    assert not _fleet_hosts(fleet)
