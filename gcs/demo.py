"""`gcs demo flock|race|formation`: simulator + fleet + mission + report, in one command.

Starts `sitl run --out RUN_DIR` and `fleet up --run-dir RUN_DIR` as subprocesses (each in its own
process group), arms, takes off, starts the mission (acknowledged), flies --duration seconds of
sim time, stops the mission, lands, saves the bus counters, stops everything it started (also on
Ctrl-C, SIGTERM and errors) and writes the report. See docs/gcs.md.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fleet.launcher import host_pids, read_state, state_file
from fleet.scenario import find_scenario, write_scenario_record
from gcs.target import FleetTarget

# mission -> (scenario file, built-in mission name for `gcs mission start`)
MISSIONS: dict[str, tuple[str, str]] = {
    "flock": ("flock50.toml", "flock"),
    "race": ("race_single.toml", "race"),
    "formation": ("formation.toml", "formation"),
}
DEFAULT_TAKEOFF_ALT_M = 10.0
HEARTBEAT_TIMEOUT_S = 30.0
STALL_TIMEOUT_S = 20.0  # sim time must advance at least this often (wall s)


class DemoError(RuntimeError):
    """A demo step failed; the message says which and where the logs are."""


# ---- processes ---------------------------------------------------------------------------
@dataclass
class Child:
    """A subprocess in its own process group, logging to a file."""

    name: str
    proc: subprocess.Popen
    log: Path

    def alive(self) -> bool:
        return self.proc.poll() is None

    def tail(self, n: int = 15) -> str:
        try:
            return "\n".join(self.log.read_text(errors="replace").splitlines()[-n:])
        except OSError:
            return "(no log)"

    def send(self, sig: int) -> None:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.proc.pid, sig)

    def stop(self, first: int = signal.SIGINT, grace_s: float = 15.0) -> int | None:
        """first signal, then SIGTERM after grace_s, then SIGKILL; returns the exit code."""
        for sig, wait in ((first, grace_s), (signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
            if not self.alive():
                break
            self.send(sig)
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.proc.wait(timeout=wait)
        return self.proc.poll()


def start_child(name: str, args: list[str], log: Path, env: dict[str, str] | None = None,
                stdin_text: str | None = None) -> Child:
    """`python -u ARGS` in its own session, output to log; stdin_text, if given, is written to its stdin."""
    log.parent.mkdir(parents=True, exist_ok=True)
    fh = log.open("w")
    try:
        p = subprocess.Popen([sys.executable, "-u", *args], stdout=fh, stderr=subprocess.STDOUT,
                             stdin=subprocess.DEVNULL if stdin_text is None else subprocess.PIPE,
                             start_new_session=True, env=env)
    finally:
        fh.close()
    if stdin_text is not None and p.stdin is not None:
        with contextlib.suppress(BrokenPipeError):  # a child that died at once: _check_children says so
            p.stdin.write(stdin_text.encode())
        with contextlib.suppress(BrokenPipeError):
            p.stdin.close()
    return Child(name, p, log)


def _kill_companions(pids: list[int]) -> None:
    """Companions left behind by a supervisor that died: their own process groups."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        alive = []
        for pid in pids:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(pid, sig)
                alive.append(pid)
        if not alive:
            return
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline and any(Path(f"/proc/{p}").exists() for p in alive):
            time.sleep(0.1)


class _Terminated(BaseException):
    """SIGTERM to the demo: unwind like Ctrl-C so everything is stopped."""


def _reach_args(t: FleetTarget, host_flag: str) -> list[str]:
    """The flags that give a demo's simulator or fleet the GCS's way to reach them (router, TLS, signing)."""
    out = [] if t.sim_host == "127.0.0.1" else [host_flag, t.sim_host]
    for ep in t.zenoh_connect:
        out += ["--zenoh-connect", ep]
    if t.zenoh_tls:
        out += ["--zenoh-tls", t.zenoh_tls]
    if t.signing_key is not None:
        raise DemoError("a demo started here cannot hand its signing key on: start `sitl run --signing-key` and "
                        "`fleet up --signing-key` by hand and use `gcs demo --attach --signing-key FILE`")
    return out


class _AttachedWatch:
    """The drones whose companion the simulator has heard (its barrier status, swarm_wire/barrier.py)."""

    def __init__(self, target: FleetTarget) -> None:
        from swarm_wire.barrier import barrier_key

        self.session = target.open_zenoh_or_raise()
        self._attached: frozenset[int] = frozenset()
        self._sub = self.session.declare_subscriber(barrier_key(target.fleet), self._on_sample)

    def _on_sample(self, sample: Any) -> None:  # Zenoh thread
        from swarm_wire.barrier import decode_barrier

        st = decode_barrier(sample.payload.to_bytes())
        if st is not None:
            self._attached = st.attached

    def attached(self) -> frozenset[int]:
        return self._attached

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._sub.undeclare()
            self.session.close()


# ---- the demo ----------------------------------------------------------------------------
@dataclass
class DemoOptions:
    mission: str = "flock"
    drones: int | None = None
    duration_s: float | None = None
    out: Path | None = None
    dropout: float | None = None
    lockstep: bool = True
    base_port: int = 14540
    fleet: str = "default"
    seed: int | None = None
    scenario: str | None = None  # override the mission's scenario file
    takeoff_alt_m: float | None = None
    report: bool = True
    quiet: bool = False
    procs: int | None = None  # companion host processes (None: fleet up's default)
    view: str | None = None  # "native" | "web": `gcs view` beside the demo
    # attach: fly the mission on a simulator and fleet already running, started by hand on any hosts
    # (`sitl run --lockstep --hold`, `fleet up`): nothing is started or stopped, readiness comes from
    # the simulator's barrier status over Zenoh; target says how to reach them
    attach: bool = False
    target: FleetTarget | None = None

    @property
    def fleet_target(self) -> FleetTarget:
        return self.target if self.target is not None else FleetTarget(self.base_port, self.fleet)


@dataclass
class Demo:
    opt: DemoOptions
    children: list[Child] = field(default_factory=list)
    companion_pids: list[int] = field(default_factory=list)
    run: dict[str, Any] = field(default_factory=dict)
    clock: Any = None  # gcs.clock.SimClock while a lockstep demo runs (the simulator's clock is held)

    def __post_init__(self) -> None:
        from rich.console import Console

        from fleet.scenario import load_scenario, with_overrides

        o = self.opt
        if o.mission not in MISSIONS:
            raise ValueError(f"unknown demo {o.mission!r}; one of {', '.join(MISSIONS)}")
        sc_file, self.mission_name = MISSIONS[o.mission]
        self.scenario_path = find_scenario(o.scenario or sc_file).resolve()
        # read and validated here, once for the whole process tree, with this demo's flags applied: the
        # children get this resolved scenario (sitl and the viewer its document on stdin, the fleet its
        # companion settings), and RUN_DIR/scenario.json keeps it for `gcs report`
        sc = load_scenario(self.scenario_path)  # ScenarioError (ValueError) names the bad key
        flags = {"fleet.n_drones": o.drones or None, "fleet.duration_s": o.duration_s or None,
                 "fleet.seed": o.seed, "fleet.dropout": o.dropout}
        self.sc = with_overrides(sc, {k: v for k, v in flags.items() if v is not None})
        self.n = self.sc.fleet.n_drones
        self.duration_s = self.sc.fleet.duration_s
        self.seed = self.sc.fleet.seed
        self.dropout = self.sc.fleet.dropout
        self.run_dir = (o.out or Path("runs") / f"demo-{o.mission}-{time.strftime('%Y%m%d-%H%M%S')}").resolve()
        self.console = Console(stderr=True, quiet=o.quiet)

    # -- bookkeeping -------------------------------------------------------------------------
    def _write_run(self, **kw: Any) -> None:
        self.run.update(kw)
        (self.run_dir / "run.json").write_text(json.dumps(self.run, indent=2) + "\n", encoding="utf-8")

    def _check_children(self) -> None:
        for c in self.children:
            if not c.alive():
                raise DemoError(f"{c.name} exited with code {c.proc.returncode}; last lines of {c.log}:\n{c.tail()}")

    def _progress(self):
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

        return Progress(SpinnerColumn(), TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                        TimeElapsedColumn(), console=self.console, transient=False)

    # -- steps -------------------------------------------------------------------------------
    def start_sim(self) -> None:
        o = self.opt
        args = ["-m", "simulator.cli", "run", "--drones", str(self.n), "--world", "-", "--out", str(self.run_dir),
                "--base-port", str(o.base_port), "--fleet", o.fleet, "--seed", str(self.seed)]
        if o.lockstep:
            args += ["--lockstep", "--hold"]  # the clock starts held: every phase change at a defined sim time
        args += _reach_args(o.fleet_target, "--host")
        # the resolved scenario on stdin: sitl takes its [world] (wind included) and [autopilot] tables
        self.children.append(start_child("sitl", args, self.run_dir / "logs" / "sitl.log",
                                         stdin_text=json.dumps(self.sc.document())))

    def start_fleet(self) -> None:
        o = self.opt
        state = state_file(o.fleet, o.base_port)
        if state.exists():
            raise DemoError(f"a fleet {o.fleet!r} on base port {o.base_port} is already up ({state}): "
                            "`fleet down` it or use another --base-port/--fleet")
        from fleet.supervision import resolve_settings

        # the scenario this demo parsed, resolved once: `fleet up` and its hosts do not read the file again
        settings = resolve_settings(self.sc)
        args = ["-m", "fleet.cli", "up", "--settings-stdin", "--run-dir", str(self.run_dir), "--base-port",
                str(o.base_port), "--fleet", o.fleet, "--timeout", str(60.0 + 2.0 * self.n)]
        if o.procs is not None:
            args += ["--procs", str(o.procs)]
        args += _reach_args(o.fleet_target, "--sim-host")
        self.children.append(start_child("fleet", args, self.run_dir / "logs" / "fleet.log",
                                         stdin_text=json.dumps(settings)))

    def wait_startup(self) -> None:
        from fleet.supervision import ready_in_state

        n = self.n
        with self._progress() as prog:
            t_sim = prog.add_task("simulator: heartbeats", total=n)
            with self.opt.fleet_target.links(range(n)) as links:
                deadline = time.monotonic() + HEARTBEAT_TIMEOUT_S
                for ln in links:
                    ln.send_heartbeat()
                while True:
                    self._check_children()
                    links.poll(0.1)
                    got = sum(ln.state.heartbeat_wall_s > 0 for ln in links)
                    prog.update(t_sim, completed=got)
                    if got == n:
                        break
                    if time.monotonic() > deadline:
                        silent = [ln.drone_id for ln in links if ln.state.heartbeat_wall_s == 0]
                        where = (f"sitl log: {self.children[0].log}" if self.children
                                 else links.heartbeat_error(silent[0], HEARTBEAT_TIMEOUT_S))
                        raise DemoError(f"no heartbeat from drone(s) {silent} after {HEARTBEAT_TIMEOUT_S:g} s "
                                        f"({where})")
            if not self.opt.attach:
                self.start_fleet()
            t_fl = prog.add_task("fleet: companions READY", total=n)
            deadline = time.monotonic() + 60.0 + 2.0 * n
            ready: set[int] = set()
            attached = _AttachedWatch(self.opt.fleet_target) if self.opt.attach else None
            while len(ready) < n:
                self._check_children()
                if attached is not None:
                    ready = set(attached.attached()) & set(range(n))
                else:
                    ready = ready_in_state(read_state(self.opt.fleet, self.opt.base_port) or {}) & set(range(n))
                prog.update(t_fl, completed=len(ready))
                if time.monotonic() > deadline:
                    missing = sorted(set(range(n)) - ready)
                    where = ("their hosts' logs: is `fleet up` running with this --fleet and --base-port?"
                             if attached is not None else f"logs in {self.run_dir / 'logs'}")
                    raise DemoError(f"companion(s) {missing} not READY after {60.0 + 2.0 * n:g} s ({where})")
                time.sleep(0.2)
            if attached is not None:
                attached.close()
        with contextlib.suppress(ValueError, KeyError, TypeError):
            self.companion_pids = host_pids(read_state(self.opt.fleet, self.opt.base_port) or {})

    def _command(self, links: Any, cmd: int, params: tuple[float, ...], what: str) -> None:
        from gcs.commands import run_command

        res = run_command(links, cmd, params, timeout_s=10.0)
        bad = [r for r in res if not r.ok]
        if bad:
            why = ", ".join(f"{r.drone_id} ({r.status}{': ' + r.reason if r.reason else ''})" for r in bad)
            raise DemoError(f"{what} failed on drone(s) {why}")

    def takeoff(self) -> None:
        """Arm and take off every landed drone, wait until all hold at altitude.

        Lockstep: the simulator's clock is held (`sitl run --hold`), so arm and takeoff take effect
        at t = 0; the clock then runs in 1 s slices (released with hold_at_t_s) and the check is
        made while it is held: the takeoff ends at the same sim time run after run."""
        from gcs import commands as c
        from simulator.autopilot import modes

        alt = float(self.opt.takeoff_alt_m or self.sc.world.params.get("takeoff_alt_m", DEFAULT_TAKEOFF_ALT_M))
        with self.opt.fleet_target.links(range(self.n)) as links:
            if links.wait_heartbeats(10.0):
                raise DemoError("drones stopped sending heartbeats before takeoff")
            links.wait_until(lambda: all(ln.state.pos_ned_m is not None and ln.state.landed_state is not None
                                         for ln in links), 3.0)

            def on_ground(ln: Any) -> bool:
                if ln.state.landed_state is not None:
                    return ln.state.landed_state == 1  # MAV_LANDED_STATE_ON_GROUND
                return ln.state.pos_ned_m is None or -ln.state.pos_ned_m[2] < 0.3

            ground = [ln.drone_id for ln in links if on_ground(ln)]
            unarmed = [ln.drone_id for ln in links if not ln.state.armed]
            if unarmed:
                self._command(links.subset(unarmed), c.MAV_CMD_COMPONENT_ARM_DISARM, (1.0, 0.0), "arm")
            if not ground:
                self.console.print(f"demo: all {self.n} drones start in the air (armed, holding): no takeoff")
                return
            sub = links.subset(ground)
            self._command(sub, c.MAV_CMD_NAV_TAKEOFF, (0.0, 0.0, 0.0, math.nan, math.nan, math.nan, alt), "takeoff")
            hold = modes.MODE_NAMES["HOLD"]

            def done() -> int:
                return sum(1 for ln in sub if ln.state.pos_ned_m is not None and -ln.state.pos_ned_m[2] >= 0.9 * alt
                           and modes.decode_custom_mode(ln.state.custom_mode) == hold)

            with self._progress() as prog:
                task = prog.add_task(f"takeoff to {alt:g} m", total=len(ground))
                limit_s = 60.0 + alt * 3.0  # sim s (lockstep) or wall s
                if self.clock is not None:
                    t0 = self.clock.status().t_s
                    while True:
                        t_held = self.clock.run_until(self.clock.status().t_s + 1.0, self._check_children)
                        links.poll(0.3)  # the held state, streamed again while held
                        prog.update(task, completed=done())
                        if done() == len(ground):
                            break
                        if t_held - t0 > limit_s:
                            raise DemoError(f"takeoff: only {done()} of {len(ground)} drones at {alt:g} m in HOLD "
                                            f"after {t_held - t0:.0f} s of sim time")
                    return
                deadline = time.monotonic() + limit_s
                while True:
                    self._check_children()
                    links.poll(0.05)
                    prog.update(task, completed=done())
                    if done() == len(ground):
                        break
                    if time.monotonic() > deadline:
                        raise DemoError(f"takeoff: only {done()} of {len(ground)} drones at {alt:g} m in HOLD")

    def mission(self) -> None:
        """Start the mission (acknowledged by every drone), fly duration_s of sim time.

        Lockstep: sent while the clock is held at t, scheduled to start at the next tick t + 0.02 s,
        and the clock is released to hold again at exactly start + duration_s."""
        from gcs.mission import build_command, send_mission

        o = self.opt
        clock = {"t": -1.0}

        def on_msg(ln: Any, msg: Any) -> None:
            if msg.get_type() == "LOCAL_POSITION_NED":
                clock["t"] = msg.time_boot_ms / 1000.0

        with o.fleet_target.links([0]) as links:  # drone 0's sim clock only (others would cost CPU)
            links.links[0].handlers.append(on_msg)
            links.wait_until(lambda: clock["t"] >= 0, 5.0)
            start_t = None
            if self.clock is not None:
                from simulator.runner import LOCKSTEP_TICK_S

                start_t = round(self.clock.status().t_s + LOCKSTEP_TICK_S, 6)
            cmd = build_command("start", self.mission_name, start_t_s=start_t)
            acks = send_mission(cmd, o.fleet_target, self.n, timeout_s=15.0)
            bad = [i for i in range(self.n) if i not in acks or not acks[i].ok]
            if bad:
                why = "; ".join(f"{i}: {acks[i].reason if i in acks else 'no ack'}" for i in bad[:10])
                raise DemoError(f"mission start not acknowledged by drone(s) {bad}: {why}")
            links.poll(0.05)
            t0 = clock["t"] if start_t is None else start_t
            self._write_run(mission_start_t_s=round(t0, 3))
            self.console.print(f"demo: mission {self.mission_name!r} started at t = {t0:.2f} s (sim), {self.n} drones")
            with self._progress() as prog:
                task = prog.add_task(f"mission ({self.duration_s:g} s sim)", total=round(self.duration_s))

                def show() -> None:
                    self._check_children()
                    links.poll(0.0)
                    prog.update(task, completed=max(0, min(round(self.duration_s), int(clock["t"] - t0))))

                if self.clock is not None:
                    t_end = self.clock.run_until(t0 + self.duration_s, show, stall_s=STALL_TIMEOUT_S)
                    prog.update(task, completed=round(self.duration_s))
                    self._write_run(mission_end_t_s=round(t_end, 3))
                    return
                last_t, last_wall = clock["t"], time.monotonic()
                while clock["t"] - t0 < self.duration_s:
                    links.poll(0.1)
                    show()
                    if clock["t"] > last_t:
                        last_t, last_wall = clock["t"], time.monotonic()
                    elif time.monotonic() - last_wall > STALL_TIMEOUT_S:
                        raise DemoError(f"sim time stuck at {last_t:.2f} s for {STALL_TIMEOUT_S:g} s")
            self._write_run(mission_end_t_s=round(clock["t"], 3))

    def finish(self) -> None:
        """Mission stop, bus stats, land (commands acknowledged; touchdown is not awaited)."""
        from gcs import commands as c
        from gcs.mission import build_command, send_mission
        o = self.opt
        acks = send_mission(build_command("stop"), o.fleet_target, self.n, timeout_s=10.0)
        if len(acks) < self.n:
            self.console.print(f"[yellow]demo: mission stop acknowledged by {len(acks)} of {self.n} drones")
        save_bus_stats(self.run_dir / "bus_stats.json", o.fleet_target, self.n)
        with o.fleet_target.links(range(self.n)) as links:
            links.wait_heartbeats(5.0)
            res = c.run_command(links, c.MAV_CMD_NAV_LAND, (0.0, 0.0, 0.0, math.nan, math.nan, math.nan, math.nan),
                                timeout_s=5.0)
            n_ok = sum(r.ok for r in res)
            self.console.print(f"demo: land accepted by {n_ok} of {self.n} drones")

    def stop_all(self) -> None:
        """Stop the fleet (it puts the drones in HOLD), then the simulator (it writes its files)."""
        for ch in reversed(self.children):
            first = signal.SIGTERM if ch.name == "fleet" else signal.SIGINT
            code = ch.stop(first, grace_s=15.0 if ch.name == "sitl" else 10.0)
            if ch.name == "fleet":
                if code is None or code < 0:
                    _kill_companions(self.companion_pids)
                with contextlib.suppress(ValueError, KeyError, TypeError):
                    if int((read_state(self.opt.fleet, self.opt.base_port) or {})["supervisor_pid"]) == ch.proc.pid:
                        state_file(self.opt.fleet, self.opt.base_port).unlink(missing_ok=True)
        self.children.clear()

    def start_view(self) -> None:
        """`gcs view` as a child (not checked by _check_children: a viewer that fails never stops the demo);
        it saves the live stream, neighbour links included, to RUN_DIR/live.rrd."""
        o = self.opt
        if not o.view:
            return
        args = ["-m", "gcs.cli", "view", "--fleet", o.fleet, "--base-port", str(o.base_port), "--drones", str(self.n),
                "--scenario", "-", "--save", str(self.run_dir / "live.rrd")]
        if o.view == "web":
            args.append("--web")
        self.viewer: Child | None = start_child("view", args, self.run_dir / "logs" / "view.log",
                                                stdin_text=json.dumps(self.sc.document()))
        deadline = time.monotonic() + 20.0
        while time.monotonic() < deadline and self.viewer.alive():
            lines = [ln for ln in self.viewer.tail(20).splitlines() if ln.startswith("view:")]
            if any("Ctrl-C to stop" in ln for ln in lines):
                for ln in lines:
                    self.console.print(f"demo: {ln}")
                return
            time.sleep(0.2)
        self.console.print(f"[yellow]demo: the viewer did not start (log {self.viewer.log}):\n{self.viewer.tail(5)}")

    def stop_view(self) -> None:
        viewer, self.viewer = getattr(self, "viewer", None), None
        if viewer is not None:
            viewer.stop(signal.SIGINT, grace_s=5.0)

    def execute(self) -> Path:
        """The whole demo; returns the run directory. Stops every child on any exit."""
        self.run_dir.mkdir(parents=True, exist_ok=True)
        o = self.opt
        write_scenario_record(self.run_dir, self.sc)
        self._write_run(mission=o.mission, scenario=self.sc.name, scenario_file=str(self.scenario_path),
                        n_drones=self.n, duration_s=self.duration_s, seed=self.seed, dropout=self.dropout,
                        range_m=self.sc.fleet.range_m, lockstep=o.lockstep, base_port=o.base_port, fleet=o.fleet,
                        mission_start_t_s=None, mission_end_t_s=None, started=time.strftime("%Y-%m-%dT%H:%M:%S"))
        old = signal.getsignal(signal.SIGTERM)
        old_int = signal.getsignal(signal.SIGINT)

        def on_term(signum, frame):
            raise _Terminated()

        signal.signal(signal.SIGTERM, on_term)
        # Ctrl-C must stop the demo even when it was started with SIGINT ignored (a background job of a
        # non-interactive shell inherits SIG_IGN, and Python then never raises KeyboardInterrupt)
        signal.signal(signal.SIGINT, signal.default_int_handler)
        try:
            self.console.print(f"demo: {o.mission} with {self.n} drones, {self.duration_s:g} s sim, "
                               f"run directory {self.run_dir}")
            if not o.attach:
                self.start_sim()
                self.start_view()
            self.wait_startup()
            if o.lockstep:
                from gcs.clock import SimClock

                self.clock = SimClock(o.fleet_target, on_error=DemoError)
            self.takeoff()
            self.mission()
            self.finish()
        finally:
            if self.clock is not None:
                with contextlib.suppress(Exception):
                    self.clock.close()
                self.clock = None
            with contextlib.suppress(_Terminated, KeyboardInterrupt):
                self.stop_view()
                self.stop_all()
            signal.signal(signal.SIGTERM, old)
            signal.signal(signal.SIGINT, old_int)
        return self.run_dir


def save_bus_stats(path: Path, target: FleetTarget, n: int) -> dict[str, Any]:
    """fleet.bus.bus.collect_stats of every companion into path ({"drones": {id: stats}, "totals": ...})."""
    from gcs.status import bus_stats

    fleet = target.fleet
    session = target.open_zenoh()
    try:
        stats = bus_stats(session, fleet, n, timeout_s=2.0)
    finally:
        if session is not None:
            with contextlib.suppress(Exception):
                session.close()
    totals: dict[str, float] = {}  # (ints stay ints)
    for d in stats.values():
        for k, v in (d.get("totals") or {}).items():
            if isinstance(v, int | float):
                totals[k] = totals.get(k, 0) + v
    out = {"fleet": fleet, "n_drones": n, "answered": sorted(stats), "totals": totals,
           "delivery_ratio": (totals.get("delivered", 0) / totals["sent"]) if totals.get("sent") else None,
           "drones": {str(k): v for k, v in sorted(stats.items())}}
    path.write_text(json.dumps(out, indent=2) + "\n", encoding="utf-8")
    return out


def run_demo(opt: DemoOptions) -> tuple[Path, dict[str, Any] | None]:
    """Run the demo and (unless opt.report is False) the report; returns (run dir, metrics)."""
    demo = Demo(opt)
    run_dir = demo.execute()
    metrics = None
    if opt.attach and not (run_dir / "truth.npz").exists() and not (run_dir / "truth.parts").exists():
        demo.console.print(f"demo: no report: the simulator keeps its records on its own host (`sitl run --out`); "
                           f"put them in {run_dir} and run `gcs report {run_dir}`")
    elif opt.report:
        from gcs.report import write_report

        metrics = write_report(run_dir)
    return run_dir, metrics
