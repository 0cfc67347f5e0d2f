"""Start, supervise and stop the companion hosts of a fleet.

`FleetLauncher.up()` splits the N drones into K contiguous groups and starts one `fleet host`
process per group (K = N is one process per drone, full isolation; the default is chosen for the
machine, `default_procs`). Each host logs to RUN_DIR/logs/host_<first id>.log, one
`[companion i] ...` line prefix per hosted drone. Each host gets the resolved companion settings on
its stdin and reports each drone READY (once it heard the simulator's truth and a neighbour) or
FAILED (with what it lacks: fleet/host.py `_check_links`) on a status pipe (fleet/supervision.py);
`up()` waits until every drone is READY or FAILED, or its host died, or the timeout passed.
Hosts share the supervisor's session (so one CFS autogroup with the simulator, not one each) but
have their own process groups, and die with the supervisor (PR_SET_PDEATHSIG). `check()` reports
a crashed host with its exit code and last log lines and keeps the others flying. `down()` stops
them all (SIGTERM, then SIGKILL).

The state file (/tmp/swarm-sitl-fleet-<fleet>-<base port>.json) lets `fleet down` in another
terminal find the supervisor and its hosts. Every pid in it comes with its start time (field 22
of /proc/<pid>/stat), so a pid the kernel has since given to another process is not mistaken for
ours: a state file whose supervisor is gone is stale, and `fleet up` takes it over with a
warning. `fleet down` also finds orphans without any state file: `fleet host` processes of that
fleet and base port whose supervisor (`--parent-pid`) is no longer their parent (`find_orphans`).

`fleet restart --drone I` (`request_restart`) asks the running supervisor to restart the host that
hosts drone I: it drops a request file beside the state file, the supervisor (which polls for it
every 0.5 s) stops that host if it still runs, writes a marker line into its log and starts it
again as its own child (same arguments, the log and the companion records appended), and records
the new pid in the state file; `fleet restart` then waits until the state file shows that host
(its restart id) READY. The restarted host learns the running mission from its peers (fleet/host.py).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from fleet.presence import EXIT_BUS_LOST
from fleet.supervision import StatusReader, host_failed, host_ready

EXIT_SIM_LOST = 5  # = fleet.host.EXIT_SIM_LOST (not imported: the launcher stays light)
EXIT_MEANING = {3: "a drone never answered at start-up", 4: "a drone heard no truth or neighbour over Zenoh",
                EXIT_SIM_LOST: "lost the simulator", EXIT_BUS_LOST: "lost the Zenoh bus",
                -signal.SIGKILL: "killed by SIGKILL"}
RESTART_MARKER = "=== fleet restart {id}: host of {drones} restarted (pid {pid}) ==="


def state_file(fleet: str, base_port: int) -> Path:
    return Path(tempfile.gettempdir()) / f"swarm-sitl-fleet-{fleet}-{base_port}.json"


def restart_requests(fleet: str, base_port: int) -> list[Path]:
    """Pending `fleet restart` request files of that fleet and port (beside the state file)."""
    p = state_file(fleet, base_port)
    return sorted(p.parent.glob(f"{p.stem}.restart-*.json"))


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


def split_drones(ids: list[int], procs: int) -> list[list[int]]:
    """Contiguous, nearly equal groups of the drone ids (sorted), one per host."""
    ids = sorted(ids)
    procs = max(1, min(procs, len(ids)))
    q, r = divmod(len(ids), procs)
    out, i = [], 0
    for k in range(procs):
        m = q + (1 if k < r else 0)
        out.append(ids[i:i + m])
        i += m
    return out


def ids_arg(ids: list[int]) -> str:
    return f"{ids[0]}-{ids[-1]}" if len(ids) > 1 else str(ids[0])


# ---- processes: pids with their start times, orphans -------------------------------------------
def proc_start_time(pid: int) -> int | None:
    """Start time of a live (non-zombie) process in clock ticks since boot (/proc/<pid>/stat field
    22), or None. A pid plus its start time names one process for good: pids are reused."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    if fields[0] in ("Z", "X"):
        return None
    return int(fields[19])  # fields[0] is field 3 (state)


def proc_ppid(pid: int) -> int | None:
    try:
        return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
    except (OSError, IndexError, ValueError):
        return None


def is_running(pid: int, start_time: int | None) -> bool:
    """pid is alive and is still the process that started at start_time (None: any start time)."""
    st = proc_start_time(pid)
    return st is not None and (start_time is None or st == start_time)


def _flag(argv: list[str], name: str, default: str | None = None) -> str | None:
    for k, a in enumerate(argv):
        if a == name and k + 1 < len(argv):
            return argv[k + 1]
        if a.startswith(name + "="):
            return a.split("=", 1)[1]
    return default


def find_orphans(fleet: str, base_port: int) -> list[int]:
    """This user's `fleet host` processes of that fleet and base port whose supervisor is gone: started
    with `--parent-pid P` (by `fleet up`) but P is no longer their parent. Found by /proc cmdlines, so
    it needs no state file."""
    from swarm_wire.ports import DEFAULT_FLEET, DEFAULT_MAVLINK_BASE_PORT

    out = []
    me = os.getpid()
    for d in Path("/proc").iterdir():
        if not d.name.isdigit() or int(d.name) == me:
            continue
        try:
            if d.stat().st_uid != os.getuid():
                continue
            argv = (d / "cmdline").read_bytes().decode(errors="replace").split("\0")
        except OSError:
            continue
        if "fleet.cli" not in argv or "host" not in argv[argv.index("fleet.cli") + 1:argv.index("fleet.cli") + 2]:
            continue
        parent = _flag(argv, "--parent-pid")
        if parent is None or _flag(argv, "--fleet", DEFAULT_FLEET) != fleet:
            continue
        if _flag(argv, "--base-port", str(DEFAULT_MAVLINK_BASE_PORT)) != str(base_port):
            continue
        pid = int(d.name)
        if proc_ppid(pid) != int(parent) and proc_start_time(pid) is not None:
            out.append(pid)
    return sorted(out)


def stop_pids(pids: list[int], grace_s: float = 5.0) -> list[int]:
    """SIGTERM each (its process group when it leads one, as hosts do), SIGKILL what is left after
    grace_s; returns the pids that were signalled. Start times are taken first so a reused pid is
    never waited for or killed."""
    started = {p: proc_start_time(p) for p in pids}
    started = {p: st for p, st in started.items() if st is not None}

    def signal_(pid: int, sig: int) -> None:
        if not is_running(pid, started[pid]):
            return
        try:
            if os.getpgid(pid) == pid:
                os.killpg(pid, sig)
            else:
                os.kill(pid, sig)
        except (ProcessLookupError, PermissionError):
            pass

    for p in started:
        signal_(p, signal.SIGTERM)
        signal_(p, signal.SIGCONT)  # a stopped orphan must run to act on its SIGTERM
    deadline = time.monotonic() + grace_s
    while any(is_running(p, st) for p, st in started.items()) and time.monotonic() < deadline:
        time.sleep(0.05)
    for p in started:
        signal_(p, signal.SIGKILL)
    return sorted(started)


def read_state(fleet: str, base_port: int) -> dict | None:
    """The state file as a dict; None when missing; {} when unreadable (a stale, broken file)."""
    path = state_file(fleet, base_port)
    try:
        d = json.loads(path.read_text())
        return d if isinstance(d, dict) else {}
    except FileNotFoundError:
        return None
    except (OSError, ValueError):
        return {}


def supervisor_running(state: dict) -> bool:
    """The state file's supervisor is alive and the very process that wrote it (pid + start time;
    a file from before start times were recorded matches on the pid alone)."""
    try:
        pid = int(state["supervisor_pid"])
    except (KeyError, TypeError, ValueError):
        return False
    st = state.get("supervisor_start")
    return is_running(pid, None if st is None else int(st))


def recorded_hosts(state: dict) -> list[int]:
    """Host pids of a state file that are still the processes it recorded."""
    out = []
    for h in (state.get("hosts") or {}).values():
        try:
            pid, st = int(h["pid"]), h.get("start")
        except (KeyError, TypeError, ValueError):
            continue
        if is_running(pid, None if st is None else int(st)):
            out.append(pid)
    return out


def take_over_stale(fleet: str, base_port: int) -> str | None:
    """`fleet up`: None when no fleet holds the state file or it is stale (then it is removed and its
    orphans stopped; a warning is printed), else the error text (a live fleet holds it)."""
    state = read_state(fleet, base_port)
    path = state_file(fleet, base_port)
    if state is not None and supervisor_running(state):
        return (f"a fleet {fleet!r} on base port {base_port} is already up (supervisor pid "
                f"{state['supervisor_pid']}, {path}); run `fleet down` first")
    orphans = sorted(set(find_orphans(fleet, base_port)) | set(recorded_hosts(state or {})))
    if state is not None:
        print(f"fleet: warning: taking over the stale state file {path} (its supervisor pid "
              f"{state.get('supervisor_pid', '?')} is not running)", file=sys.stderr, flush=True)
        path.unlink(missing_ok=True)
    if orphans:
        print(f"fleet: warning: stopping orphaned companion host(s) of fleet {fleet!r} on base port {base_port}: "
              f"pid(s) {orphans}", file=sys.stderr, flush=True)
        stop_pids(orphans)
    return None


def _wait_or_kill(p: subprocess.Popen, timeout_s: float) -> None:
    """Wait up to timeout_s for p to exit, then SIGKILL its process group."""
    try:
        p.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        try:
            os.killpg(p.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        p.wait(timeout=5)


@dataclass
class FleetLauncher:
    n_drones: int
    companion_args: list[str]  # arguments shared by every `fleet host` (without --ids)
    settings: dict  # the resolved companion settings (fleet.supervision.resolve_settings), to each host's stdin
    run_dir: Path
    fleet: str = "default"
    base_port: int = 14540
    procs_per_fleet: int | None = None  # K hosts (None: default_procs)
    drone_ids: list[int] | None = None  # the drones this launcher hosts (None: all; a fleet on several computers)
    procs: dict[int, subprocess.Popen] = field(default_factory=dict)  # host id (first drone) -> process
    groups: dict[int, list[int]] = field(default_factory=dict)  # host id -> hosted drone ids
    reported: set[int] = field(default_factory=set)
    status: dict[int, StatusReader] = field(default_factory=dict)  # host id -> its status pipe
    failures: dict[int, str] = field(default_factory=dict)  # drone -> why its companion FAILED
    restarts: dict[int, str] = field(default_factory=dict)  # host id -> id of its latest `fleet restart`
    fleet_wait_s: float = 55.0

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
        mine = sorted(self.drone_ids) if self.drone_ids is not None else list(range(self.n_drones))
        k = self.procs_per_fleet or default_procs(len(mine))
        self.fleet_wait_s = max(5.0, timeout_s - 5.0)
        for ids in split_drones(mine, k):
            self.groups[ids[0]] = ids
            self._spawn(ids[0])
        self.write_state()
        deadline = time.monotonic() + timeout_s
        pending = set(mine)
        while pending and time.monotonic() < deadline and not (should_stop is not None and should_stop()):
            self.poll_status()
            pending -= self.ready() | set(self.failures)
            for h, p in self.procs.items():
                if p.poll() is not None:
                    pending -= set(self.groups[h])
            if progress is not None:
                progress(len(mine) - len(pending), len(mine))
            if pending:
                time.sleep(0.2)
        self.poll_status()
        dead = {i for h, p in self.procs.items() if p.poll() is not None for i in self.groups[h]}
        return sorted(pending | dead | set(self.failures))

    def _spawn(self, h: int, marker: str | None = None) -> None:
        """Start host h (its log truncated; appended to after `marker`, a restart's log line) with the
        settings on its stdin and a fresh status pipe."""
        ids = self.groups[h]
        status_r, status_w = os.pipe()
        cmd = [sys.executable, "-u", "-m", "fleet.cli", "host", "--ids", ids_arg(ids),
               "--record-dir", str(self.run_dir / "companions"), "--parent-pid", str(os.getpid()),
               "--fleet-wait", str(self.fleet_wait_s), "--settings-stdin", "--status-fd", str(status_w),
               *self.companion_args]
        try:
            with self.log_path(h).open("w" if marker is None else "a") as log:
                p = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.PIPE,
                                     process_group=0, pass_fds=(status_w,))
                if marker is not None:  # before the host's first line: it has not imported numpy yet
                    log.write(marker.format(pid=p.pid) + "\n")
                    log.flush()
        finally:
            os.close(status_w)
        assert p.stdin is not None
        try:
            p.stdin.write(json.dumps(self.settings).encode())
            p.stdin.close()
        except BrokenPipeError:  # the host died at once: check() reports it
            pass
        if h in self.status:
            self.status[h].close()
        self.status[h] = StatusReader(status_r)
        self.procs[h] = p

    def poll_status(self) -> bool:
        """Read every host's status pipe; when a drone turned READY or FAILED, record it in the state
        file (what `fleet restart` and `gcs demo` wait on) and return True."""
        changed = False
        for reader in self.status.values():
            changed |= reader.poll()
            self.failures.update(reader.failed)
        if changed:
            self.write_state()
        return changed

    def ready(self) -> set[int]:
        """Drones whose current host incarnation reported READY."""
        return {i for r in self.status.values() for i in r.ready}

    def restart_host(self, h: int, request_id: str, grace_s: float = 5.0) -> None:
        """Stop host h if it still runs (SIGTERM + SIGCONT, SIGKILL after grace_s), then start it again
        with the same arguments; its log and records are appended to, the state file updated."""
        p = self.procs.get(h)
        if p is not None and p.poll() is None:
            for sig in (signal.SIGTERM, signal.SIGCONT):
                try:
                    os.killpg(p.pid, sig)
                except ProcessLookupError:
                    pass
            _wait_or_kill(p, grace_s)
        self._spawn(h, RESTART_MARKER.format(id=request_id, drones=ids_arg(self.groups[h]), pid="{pid}"))
        self.restarts[h] = request_id
        self.reported.discard(h)
        self.write_state()

    def serve_restarts(self) -> list[str]:
        """Act on pending `fleet restart` requests (the supervisor's loop calls this); returns log lines."""
        out = []
        for path in restart_requests(self.fleet, self.base_port):
            try:
                req = json.loads(path.read_text())
                rid, drone = str(req["id"]), int(req["drone"])
            except (OSError, ValueError, KeyError, TypeError):
                req = None
            path.unlink(missing_ok=True)
            if req is None:
                out.append(f"ignored an unreadable restart request {path.name}")
                continue
            h = next((h for h, ids in self.groups.items() if drone in ids), None)
            if h is None:
                out.append(f"restart request {rid}: no host hosts drone {drone}")
                continue
            self.restart_host(h, rid)
            out.append(f"restarted the host of {ids_arg(self.groups[h])} for drone {drone} "
                       f"(pid {self.procs[h].pid}, request {rid})")
        return out

    def exit_codes(self) -> dict[int, int]:
        """Exit codes of the hosts that have exited (host id -> code)."""
        return {h: p.returncode for h, p in self.procs.items() if p.poll() is not None}

    def write_state(self) -> None:
        path = state_file(self.fleet, self.base_port)
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(json.dumps(
            {"supervisor_pid": os.getpid(), "supervisor_start": proc_start_time(os.getpid()),
             "fleet": self.fleet, "base_port": self.base_port, "run_dir": str(self.run_dir),
             "n_drones": self.n_drones,
             "hosts": {str(h): {"pid": p.pid, "start": proc_start_time(p.pid), "drones": self.groups[h],
                                "ready": sorted(self.status[h].ready),
                                "failed": {str(i): w for i, w in sorted(self.status[h].failed.items())},
                                **({"restart_id": self.restarts[h]} if h in self.restarts else {})}
                       for h, p in self.procs.items()}}))
        tmp.replace(path)  # atomic: a reader never sees half a file

    def check(self) -> list[str]:
        """Messages for hosts that died since the last check (exit code, drones, last log lines)."""
        out = []
        for h, p in self.procs.items():
            code = p.poll()
            if code is not None and h not in self.reported:
                self.reported.add(h)
                why = f" ({EXIT_MEANING[code]})" if code in EXIT_MEANING else ""
                out.append(f"host of drones {ids_arg(self.groups[h])} exited with code {code}{why}; last log lines:\n"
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
            _wait_or_kill(p, max(0.05, deadline - time.monotonic()))
        state = read_state(self.fleet, self.base_port)
        if state is not None and state.get("supervisor_pid") == os.getpid():  # only our own file
            state_file(self.fleet, self.base_port).unlink(missing_ok=True)


def fleet_drones(state: dict) -> list[int]:
    """The drone ids all hosts of a fleet state file host (sorted; [] for a broken file)."""
    try:
        return sorted({int(i) for h in state.get("hosts", {}).values() for i in h.get("drones", [])})
    except (AttributeError, TypeError, ValueError):
        return []


def fleet_size(state: dict) -> int | None:
    """The size of the whole fleet a state file's `fleet up` is part of (it may host only some drones)."""
    try:
        return int(state["n_drones"])
    except (KeyError, TypeError, ValueError):
        ids = fleet_drones(state)
        return max(ids) + 1 if ids else None


def host_pids(state: dict) -> list[int]:
    """The host process ids recorded in a fleet state file."""
    return [int(h["pid"]) for h in state.get("hosts", {}).values()]


def stop_from_state(fleet: str, base_port: int, timeout_s: float = 10.0) -> str:
    """`fleet down`: ask the supervisor of a running `fleet up` to stop, then stop any orphaned host
    of that fleet and base port (with no state file, a stale one, or one the supervisor left
    behind); returns a status line. FileNotFoundError when there was nothing to stop."""
    path = state_file(fleet, base_port)
    state = read_state(fleet, base_port)
    parts = []
    if state is not None and supervisor_running(state):
        pid = int(state["supervisor_pid"])
        st = proc_start_time(pid)
        try:
            os.kill(pid, signal.SIGTERM)
        except ProcessLookupError:
            pass
        deadline = time.monotonic() + timeout_s
        while is_running(pid, st) and time.monotonic() < deadline:
            time.sleep(0.1)
        if is_running(pid, st):
            return f"supervisor {pid} did not stop within {timeout_s:g} s"
        parts.append(f"fleet {fleet!r} stopped")
    elif state is not None:
        parts.append(f"supervisor {state.get('supervisor_pid', '?')} was not running; removed its stale state file")
    orphans = sorted(set(find_orphans(fleet, base_port)) | set(recorded_hosts(state or {})))
    if orphans:
        stop_pids(orphans)
        parts.append(f"stopped {len(orphans)} orphaned companion host(s) (pid(s) {orphans})")
    read_after = read_state(fleet, base_port)
    if read_after is not None and not supervisor_running(read_after):
        path.unlink(missing_ok=True)
    if not parts:
        raise FileNotFoundError(f"no running fleet {fleet!r} on base port {base_port} ({path} not found, "
                                "no orphaned companion host)")
    return "; ".join(parts)


class RestartError(RuntimeError):
    """`fleet restart` could not restart the host (no running fleet, unknown drone, not READY)."""


def request_restart(fleet: str, base_port: int, drone: int, timeout_s: float = 60.0,
                    poll_s: float = 0.1) -> str:
    """`fleet restart --drone I`: have the running supervisor restart the host of drone I and wait
    until every drone of that host is READY again; returns a status line, RestartError otherwise."""
    state = read_state(fleet, base_port)
    if not state or not supervisor_running(state):
        raise RestartError(f"no running `fleet up` for fleet {fleet!r} on base port {base_port} "
                           f"({state_file(fleet, base_port)}); `fleet restart` needs its supervisor")
    hosts = state.get("hosts") or {}
    h = next((k for k, v in hosts.items() if drone in (v.get("drones") or [])), None)
    if h is None:
        raise RestartError(f"drone {drone} is not in fleet {fleet!r} (hosts: "
                           f"{ {k: v.get('drones') for k, v in hosts.items()} })")
    rid = uuid.uuid4().hex[:10]
    req = state_file(fleet, base_port)
    req = req.with_name(f"{req.stem}.restart-{rid}.json")
    tmp = req.with_suffix(".tmp")
    tmp.write_text(json.dumps({"id": rid, "drone": int(drone)}))
    tmp.replace(req)
    log = Path(state.get("run_dir", ".")) / "logs" / f"host_{h}.log"
    drones = [int(i) for i in hosts[h]["drones"]]
    deadline = time.monotonic() + timeout_s
    pid = None
    try:
        while time.monotonic() < deadline:
            now = read_state(fleet, base_port) or {}
            entry = (now.get("hosts") or {}).get(h) or {}
            if entry.get("restart_id") == rid:
                pid = int(entry["pid"])
                failed = host_failed(entry)
                if failed:
                    raise RestartError(f"drone(s) {sorted(failed)} FAILED after the restart: "
                                       f"{next(iter(failed.values()))}")
                if host_ready(entry) >= set(drones):
                    return f"host of {ids_arg(drones)} restarted (pid {pid}): READY"
                if proc_start_time(pid) is None:
                    raise RestartError(f"the restarted host (pid {pid}) exited before READY; last log lines:\n"
                                       f"{tail(log)}")
            elif not supervisor_running(state):
                raise RestartError("the supervisor exited before acting on the restart request")
            time.sleep(poll_s)
    finally:
        req.unlink(missing_ok=True)
    if pid is None:
        raise RestartError(f"the supervisor did not act on the restart request within {timeout_s:g} s")
    raise RestartError(f"drone(s) {drones} not READY within {timeout_s:g} s of the restart; last log lines:\n"
                       f"{tail(log)}")
