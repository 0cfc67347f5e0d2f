"""Start, supervise and stop one companion process per drone.

`FleetLauncher.up()` starts N `fleet companion` processes (each its own OS process, MAVLink link
and Zenoh session), logs each to RUN_DIR/logs/companion_<id>.log, and waits until every one has
printed READY (or died, or the timeout passed). `supervise()` reports a crashed companion with its
exit code and last log lines and keeps the others flying. `down()` stops them all (SIGTERM, then
SIGKILL). A state file lets `fleet down` in another terminal find the supervisor.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path


def state_file(fleet: str, base_port: int) -> Path:
    return Path(tempfile.gettempdir()) / f"swarm-sitl-fleet-{fleet}-{base_port}.json"


def tail(path: Path, lines: int = 10) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return "(no log)"


@dataclass
class FleetLauncher:
    n_drones: int
    companion_args: list[str]  # arguments shared by every `fleet companion` (without --id)
    run_dir: Path
    fleet: str = "default"
    base_port: int = 14540
    procs: dict[int, subprocess.Popen] = field(default_factory=dict)
    reported: set[int] = field(default_factory=set)

    @property
    def log_dir(self) -> Path:
        return self.run_dir / "logs"

    def log_path(self, i: int) -> Path:
        return self.log_dir / f"companion_{i}.log"

    def up(self, timeout_s: float = 60.0, progress: Callable[[int, int], None] | None = None,
           should_stop: Callable[[], bool] | None = None) -> list[int]:
        """Start all companions; returns the ids that did not become ready (empty on success).

        Stops waiting early when should_stop() turns true (a Ctrl-C during start-up).
        """
        self.log_dir.mkdir(parents=True, exist_ok=True)
        for i in range(self.n_drones):
            log = self.log_path(i).open("w")
            record = self.run_dir / "companions" / f"drone_{i}.jsonl"
            cmd = [sys.executable, "-u", "-m", "fleet.cli", "companion", "--id", str(i), "--record", str(record),
                   *self.companion_args]
            self.procs[i] = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                             start_new_session=True)
            log.close()
        self.write_state()
        deadline = time.monotonic() + timeout_s
        pending = set(self.procs)
        while pending and time.monotonic() < deadline and not (should_stop is not None and should_stop()):
            for i in sorted(pending):
                if "READY" in tail(self.log_path(i), 50) or self.procs[i].poll() is not None:
                    pending.discard(i)
            if progress is not None:
                progress(self.n_drones - len(pending), self.n_drones)
            time.sleep(0.2)
        failed = sorted(pending | {i for i, p in self.procs.items() if p.poll() is not None})
        return failed

    def write_state(self) -> None:
        state_file(self.fleet, self.base_port).write_text(json.dumps(
            {"supervisor_pid": os.getpid(), "run_dir": str(self.run_dir),
             "companions": {str(i): p.pid for i, p in self.procs.items()}}))

    def check(self) -> list[str]:
        """Messages for companions that died since the last check (exit code, last log lines)."""
        out = []
        for i, p in self.procs.items():
            code = p.poll()
            if code is not None and i not in self.reported:
                self.reported.add(i)
                out.append(f"companion {i} exited with code {code}; last log lines:\n{tail(self.log_path(i))}")
        return out

    def alive(self) -> list[int]:
        return [i for i, p in self.procs.items() if p.poll() is None]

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
        for cpid in state.get("companions", {}).values():
            try:
                os.killpg(int(cpid), signal.SIGTERM)
            except ProcessLookupError:
                pass
        path.unlink(missing_ok=True)
        return f"supervisor {pid} was not running; stopped its companions"
    deadline = time.monotonic() + timeout_s
    while path.exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    return f"fleet {fleet!r} stopped" if not path.exists() else f"supervisor {pid} did not stop within {timeout_s} s"
