"""Start, supervise and stop the companion hosts of a fleet.

`FleetLauncher.up()` splits the N drones into K contiguous groups and starts one `fleet host`
process per group (K = N is one process per drone, full isolation; the default is chosen for the
machine, `default_procs`). Each host logs to RUN_DIR/logs/host_<first id>.log, one
`[companion i] ...` line prefix per hosted drone, and `up()` waits until every drone has printed
READY (or its host died, or the timeout passed). Hosts share the supervisor's session (so one
CFS autogroup with the simulator, not one each) but have their own process groups, and die with
the supervisor (PR_SET_PDEATHSIG). `supervise()` reports a crashed host with its exit code and
last log lines and keeps the others flying. `down()` stops them all (SIGTERM, then SIGKILL). A
state file lets `fleet down` in another terminal find the supervisor.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

_READY = re.compile(r"^\[companion (\d+)\] READY", re.MULTILINE)


def state_file(fleet: str, base_port: int) -> Path:
    return Path(tempfile.gettempdir()) / f"swarm-sitl-fleet-{fleet}-{base_port}.json"


def tail(path: Path, lines: int = 10) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return "(no log)"


def default_procs(n_drones: int) -> int:
    """Companion hosts for n drones on this machine: one per core beside the simulator's, never
    more than the drones. On 2 cores that is one host, measured faster than two (lockstep flock50:
    RTF 1.00 vs 0.81, BENCHMARKS.md "Companion hosts"): in lockstep the simulator and the hosts
    take turns, and one host batches all 50 controllers and waits for no peer."""
    return max(1, min(n_drones, (os.cpu_count() or 2) - 1))


def split_drones(n_drones: int, procs: int) -> list[list[int]]:
    """Contiguous, nearly equal groups of drone ids, one per host."""
    procs = max(1, min(procs, n_drones))
    q, r = divmod(n_drones, procs)
    out, i = [], 0
    for k in range(procs):
        m = q + (1 if k < r else 0)
        out.append(list(range(i, i + m)))
        i += m
    return out


def ids_arg(ids: list[int]) -> str:
    return f"{ids[0]}-{ids[-1]}" if len(ids) > 1 else str(ids[0])


def ready_drones(log_dir: Path) -> set[int]:
    """Drones whose companion printed READY in any host log of log_dir."""
    out: set[int] = set()
    for p in log_dir.glob("host_*.log"):
        try:
            out.update(int(m) for m in _READY.findall(p.read_text(errors="replace")))
        except OSError:
            pass
    return out


@dataclass
class FleetLauncher:
    n_drones: int
    companion_args: list[str]  # arguments shared by every `fleet host` (without --ids)
    run_dir: Path
    fleet: str = "default"
    base_port: int = 14540
    procs_per_fleet: int | None = None  # K hosts (None: default_procs)
    procs: dict[int, subprocess.Popen] = field(default_factory=dict)  # host id (first drone) -> process
    groups: dict[int, list[int]] = field(default_factory=dict)  # host id -> hosted drone ids
    reported: set[int] = field(default_factory=set)

    @property
    def log_dir(self) -> Path:
        return self.run_dir / "logs"

    def log_path(self, host_id: int) -> Path:
        return self.log_dir / f"host_{host_id}.log"

    def up(self, timeout_s: float = 60.0, progress: Callable[[int, int], None] | None = None,
           should_stop: Callable[[], bool] | None = None) -> list[int]:
        """Start all hosts; returns the drone ids that did not become ready (empty on success).

        Stops waiting early when should_stop() turns true (a Ctrl-C during start-up).
        """
        self.log_dir.mkdir(parents=True, exist_ok=True)
        k = self.procs_per_fleet or default_procs(self.n_drones)
        for ids in split_drones(self.n_drones, k):
            h = ids[0]
            self.groups[h] = ids
            log = self.log_path(h).open("w")
            cmd = [sys.executable, "-u", "-m", "fleet.cli", "host", "--ids", ids_arg(ids),
                   "--record-dir", str(self.run_dir / "companions"), "--parent-pid", str(os.getpid()),
                   "--fleet-wait", str(max(5.0, timeout_s - 5.0)),
                   *self.companion_args]
            self.procs[h] = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                             process_group=0)
            log.close()
        self.write_state()
        deadline = time.monotonic() + timeout_s
        pending = set(range(self.n_drones))
        while pending and time.monotonic() < deadline and not (should_stop is not None and should_stop()):
            pending -= ready_drones(self.log_dir)
            for h, p in self.procs.items():
                if p.poll() is not None:
                    pending -= set(self.groups[h])
            if progress is not None:
                progress(self.n_drones - len(pending), self.n_drones)
            if pending:
                time.sleep(0.2)
        dead = {i for h, p in self.procs.items() if p.poll() is not None for i in self.groups[h]}
        return sorted(pending | dead)

    def write_state(self) -> None:
        state_file(self.fleet, self.base_port).write_text(json.dumps(
            {"supervisor_pid": os.getpid(), "run_dir": str(self.run_dir),
             "hosts": {str(h): {"pid": p.pid, "drones": self.groups[h]} for h, p in self.procs.items()}}))

    def check(self) -> list[str]:
        """Messages for hosts that died since the last check (exit code, drones, last log lines)."""
        out = []
        for h, p in self.procs.items():
            code = p.poll()
            if code is not None and h not in self.reported:
                self.reported.add(h)
                out.append(f"host of drones {ids_arg(self.groups[h])} exited with code {code}; last log lines:\n"
                           f"{tail(self.log_path(h))}")
        return out

    def alive(self) -> list[int]:
        return [h for h, p in self.procs.items() if p.poll() is None]

    def down(self, grace_s: float = 5.0) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass
        deadline = time.monotonic() + grace_s
        for p in self.procs.values():
            try:
                p.wait(timeout=max(0.05, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                try:
                    os.killpg(p.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                p.wait(timeout=5)
        try:
            state_file(self.fleet, self.base_port).unlink()
        except FileNotFoundError:
            pass


def host_pids(state: dict) -> list[int]:
    """The host process ids recorded in a fleet state file."""
    return [int(h["pid"]) for h in state.get("hosts", {}).values()]


def stop_from_state(fleet: str, base_port: int, timeout_s: float = 10.0) -> str:
    """`fleet down`: ask the supervisor of a running `fleet up` to stop; returns a status line."""
    path = state_file(fleet, base_port)
    if not path.exists():
        raise FileNotFoundError(f"no running fleet {fleet!r} on base port {base_port} ({path} not found)")
    state = json.loads(path.read_text())
    pid = int(state["supervisor_pid"])
    try:
        os.kill(pid, signal.SIGTERM)
    except ProcessLookupError:
        # supervisor gone: stop orphans directly
        for cpid in host_pids(state):
            try:
                os.killpg(cpid, signal.SIGTERM)
            except ProcessLookupError:
                pass
        path.unlink(missing_ok=True)
        return f"supervisor {pid} was not running; stopped its companion hosts"
    deadline = time.monotonic() + timeout_s
    while path.exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    return f"fleet {fleet!r} stopped" if not path.exists() else f"supervisor {pid} did not stop within {timeout_s} s"
