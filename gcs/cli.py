"""`gcs`: the ground-station CLI (status, watch, vehicle commands, parameters, missions).

Every subcommand takes --base-port, --drones and --fleet with the same defaults as `sitl run`
and `fleet up`. Exit codes: 0 all selected drones succeeded, 1 some drone refused or did not
answer, 2 bad arguments. See docs/gcs.md.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path

from gcs.link import GcsError, LinkSet
from gcs.target import LOOPBACK, target_from_args
from simulator.argtypes import finite_float, port, positive_float, positive_int

DEFAULT_BASE_PORT = 14540
DEFAULT_FLEET = "default"
HEARTBEAT_TIMEOUT_S = 5.0


# ---- argument types ----------------------------------------------------------------------
def parse_selection(spec: str, n: int) -> list[int]:
    """`all`, `ID`, `A-B` or a comma list of those -> sorted drone ids, each in 0..n-1."""
    ids: set[int] = set()
    for part in spec.split(","):
        part = part.strip().lower()
        if part == "all":
            ids.update(range(n))
            continue
        try:
            if "-" in part:
                a, b = (int(x) for x in part.split("-", 1))
                if a > b:
                    raise ValueError
                ids.update(range(a, b + 1))
            else:
                ids.add(int(part))
        except ValueError:
            raise ValueError(f"--drone {spec!r}: expected ID, A-B, all or a comma list of those") from None
    bad = sorted(i for i in ids if not 0 <= i < n)
    if bad:
        raise ValueError(f"--drone {spec!r}: drone id(s) {bad} outside 0..{n - 1} (--drones {n})")
    return sorted(ids)


# ---- parser ------------------------------------------------------------------------------
def _common() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(add_help=False)
    g = p.add_argument_group("fleet selection")
    g.add_argument("--base-port", type=port, default=DEFAULT_BASE_PORT,
                   help=f"MAVLink base port: drone i on UDP base+i (default {DEFAULT_BASE_PORT})")
    g.add_argument("--drones", type=positive_int, default=None,
                   help="number of drones in the fleet (default: the running `fleet up`'s, else the simulator's "
                        "from its truth stream, else 1)")
    g.add_argument("--fleet", default=DEFAULT_FLEET, help=f"fleet name on the Zenoh bus (default {DEFAULT_FLEET!r})")
    _reach(g)
    p.set_defaults(fleet_sized=True)  # main() fills in --drones when it was left out
    return p


def _reach(g: argparse._ActionsContainer) -> None:
    """How the GCS reaches a fleet on other hosts (docs/deploy.md)."""
    g.add_argument("--sim-host", default=LOOPBACK, metavar="ADDR",
                   help=f"the simulator's address (its `sitl run --host`; default {LOOPBACK})")
    g.add_argument("--signing-key", type=Path, default=None, metavar="FILE",
                   help="MAVLink 2 signing key file (the simulator's --signing-key): commands are signed")
    g.add_argument("--zenoh-connect", action="append", default=[], metavar="ENDPOINT",
                   help="the fleet's Zenoh router (e.g. tls/HOST:7447), repeatable; default: the loopback mesh")
    g.add_argument("--zenoh-tls", default=None, metavar="DIR",
                   help="TLS identity for the router: the directory `fleet keys` wrote (ca.pem, gcs.pem, gcs.key)")


def resolve_fleet_size(args: argparse.Namespace) -> None:
    """`--drones` left out: the size of the running fleet (`fleet up`'s state file for this fleet and base
    port), else the simulator's (its truth stream on Zenoh), else 1 with a warning. The README's
    `gcs status` / `gcs arm` after `fleet up --drones 5` then mean all 5 drones, not drone 0 alone."""
    if args.drones is not None:
        return
    from fleet.launcher import fleet_size, read_state, supervisor_running
    from gcs.status import simulator_size

    state = read_state(args.fleet, args.base_port)
    n = fleet_size(state) if state and supervisor_running(state) else None
    if n is None:
        n = simulator_size(target_from_args(args))
    if n is None:
        print(f"gcs: warning: no running fleet {args.fleet!r} on base port {args.base_port} and no truth stream "
              "from a simulator: drone 0 only (give --drones N)", file=sys.stderr, flush=True)
        n = 1
    args.drones = n


def _select(p: argparse.ArgumentParser) -> None:
    p.add_argument("--drone", default="all", metavar="ID|all|A-B",
                   help="which drones (default all); comma lists allowed, e.g. 0,2-4")


def _timeout(p: argparse.ArgumentParser, default: float, what: str) -> None:
    p.add_argument("--timeout", type=positive_float, default=default,
                   help=f"seconds to wait for {what} (default {default:g})")


def build_parser() -> argparse.ArgumentParser:
    common = _common()
    ap = argparse.ArgumentParser(prog="gcs", description="swarm-sitl ground station")
    sub = ap.add_subparsers(dest="cmd", required=True, metavar="COMMAND")

    p = sub.add_parser("status", parents=[common], help="one row per drone: mode, armed, position, bus")
    p.add_argument("--json", action="store_true", help="print a JSON list of objects (fields: docs/gcs.md)")
    _select(p)
    p.set_defaults(func=cmd_status)

    p = sub.add_parser("watch", parents=[common], help="live status table with swarm figures (Ctrl-C exits)")
    p.add_argument("--rate", type=positive_float, default=2.0, help="refresh rate in Hz (default 2)")
    p.add_argument("--wait", action="store_true",
                   help="keep watching when every link is lost (default: exit 1 once no drone has sent "
                        "anything for 1.5 s, e.g. the simulator died)")
    _select(p)
    p.set_defaults(func=cmd_watch)

    for name, help_ in (("arm", "arm the motors"), ("disarm", "disarm the motors"), ("land", "land in place"),
                        ("rtl", "return to launch")):
        p = sub.add_parser(name, parents=[common], help=help_)
        _select(p)
        _timeout(p, 5.0, "the COMMAND_ACKs")
        if name in ("arm", "disarm"):
            p.add_argument("--force", action="store_true", help="force (param2 = 21196), skips checks")
        p.set_defaults(func=cmd_vehicle)

    p = sub.add_parser("takeoff", parents=[common], help="take off to ALT metres above home")
    p.add_argument("alt", type=positive_float, nargs="?", default=None, metavar="ALT",
                   help="altitude in m (default: the autopilot's takeoff altitude)")
    _select(p)
    _timeout(p, 5.0, "the COMMAND_ACKs")
    p.set_defaults(func=cmd_vehicle)

    from gcs.commands import SETTABLE_MODES

    p = sub.add_parser("mode", parents=[common], help="set the flight mode")
    p.add_argument("mode_name", metavar="NAME", help=f"one of {', '.join(SETTABLE_MODES)}")
    _select(p)
    _timeout(p, 5.0, "the COMMAND_ACKs")
    p.set_defaults(func=cmd_vehicle)

    p = sub.add_parser("param", help="read or write an autopilot parameter")
    psub = p.add_subparsers(dest="param_cmd", required=True, metavar="get|set")
    g = psub.add_parser("get", parents=[common], help="PARAM_REQUEST_READ")
    g.add_argument("name", metavar="NAME")
    _select(g)
    _timeout(g, 3.0, "PARAM_VALUE")
    g.set_defaults(func=cmd_param)
    s = psub.add_parser("set", parents=[common], help="PARAM_SET; non-zero exit when the drone keeps another value")
    s.add_argument("name", metavar="NAME")
    s.add_argument("value", type=finite_float, metavar="VALUE")
    _select(s)
    _timeout(s, 3.0, "PARAM_VALUE")
    s.set_defaults(func=cmd_param)

    from gcs.mission import BUILTIN_MISSIONS

    p = sub.add_parser("mission", help="start or stop the fleet's mission over Zenoh")
    msub = p.add_subparsers(dest="mission_cmd", required=True, metavar="start|stop")
    m = msub.add_parser("start", parents=[common], help="start a mission; every companion must acknowledge")
    m.add_argument("mission", metavar="NAME|FILE", help=f"built-in ({', '.join(BUILTIN_MISSIONS)}) or scenario TOML")
    m.add_argument("--at", dest="start_t_s", type=_sim_time, default=None, metavar="T",
                   help="start at sim time T (s) instead of at once: with `sitl run --hold` the same seed then "
                        "flies the same mission run after run")
    _timeout(m, 10.0, "every drone's ack")
    m.set_defaults(func=cmd_mission)
    m = msub.add_parser("stop", parents=[common], help="stop the mission (drones hold)")
    _timeout(m, 10.0, "every drone's ack")
    m.set_defaults(func=cmd_mission)
    _add_run_commands(sub, common)
    _add_plan_commands(sub, common)
    return ap


def _latitude(s: str) -> float:
    v = finite_float(s)
    if not -90.0 <= v <= 90.0:
        raise argparse.ArgumentTypeError(f"latitude must be in [-90, 90], got {s}")
    return v


def _longitude(s: str) -> float:
    v = finite_float(s)
    if not -180.0 <= v <= 180.0:
        raise argparse.ArgumentTypeError(f"longitude must be in [-180, 180], got {s}")
    return v


def _offset_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("per-drone offsets (one plan/point for several drones; docs/gcs.md)")
    x = g.add_mutually_exclusive_group()
    x.add_argument("--offset", choices=("home", "none"), default=None,
                   help="home: each drone flies it around its own home (the default for several drones); "
                        "none: the file's coordinates as they are (the default for one drone)")
    x.add_argument("--spacing-m", metavar="NORTH,EAST", default=None,
                   help="drone with id i is moved by i * (NORTH, EAST) metres")
    x.add_argument("--offset-m", metavar="ID:NORTH,EAST", action="append", default=None,
                   help="metres for one drone id (repeatable; drones not named: 0)")


def _offset_spec(args: argparse.Namespace):  # gcs.plan_commands.OffsetSpec
    from gcs.plan_commands import OffsetSpec, parse_explicit, parse_ne

    if args.spacing_m is not None:
        return OffsetSpec("spacing", spacing_ne_m=parse_ne(args.spacing_m, "--spacing-m"))
    if args.offset_m:
        return OffsetSpec("explicit", explicit_ne_m=parse_explicit(args.offset_m))
    return OffsetSpec(args.offset or "auto")


def _add_plan_commands(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    """plan upload|download|start|resume|pause|clear and goto (docs/gcs.md)."""
    p = sub.add_parser("plan", help="QGroundControl .plan files and the MAVLink mission protocol")
    psub = p.add_subparsers(dest="plan_cmd", required=True, metavar="upload|download|start|resume|pause|clear")
    u = psub.add_parser("upload", parents=[common], help="upload a .plan (mission, geofence, rally points)")
    u.add_argument("file", metavar="FILE.plan", help="QGC plan; with {id} in the name: one file per drone")
    _select(u)
    _offset_options(u)
    _timeout(u, 1.0, "each protocol step (5 retries)")
    u.set_defaults(func=cmd_plan)
    d = psub.add_parser("download", parents=[common], help="download mission, geofence and rally points to a .plan")
    d.add_argument("out", metavar="OUT.plan", help="output file ({id} or _<id> per drone when several)")
    d.add_argument("--drone", default="0", metavar="ID|all|A-B", help="which drone(s) (default 0)")
    _timeout(d, 1.0, "each protocol step (5 retries)")
    d.set_defaults(func=cmd_plan)
    s = psub.add_parser("start", parents=[common],
                        help="MAV_CMD_MISSION_START: AUTO.MISSION from the first item (PX4 arms the vehicle)")
    s.add_argument("--from", dest="first_seq", type=int, default=0, metavar="SEQ",
                   help="first mission item (default 0)")
    _select(s)
    _timeout(s, 5.0, "the COMMAND_ACKs")
    s.set_defaults(func=cmd_plan)
    r = psub.add_parser("resume", parents=[common], help="DO_SET_MODE AUTO.MISSION: continue at the current item")
    _select(r)
    _timeout(r, 5.0, "the COMMAND_ACKs")
    r.set_defaults(func=cmd_plan)
    q = psub.add_parser("pause", parents=[common], help="DO_SET_MODE AUTO.LOITER (HOLD): stop and hold in place")
    _select(q)
    _timeout(q, 5.0, "the COMMAND_ACKs")
    q.set_defaults(func=cmd_plan)
    c = psub.add_parser("clear", parents=[common], help="MISSION_CLEAR_ALL")
    c.add_argument("--type", dest="mission_types", choices=("all", "mission", "fence", "rally"), default="all",
                   help="which list (default all three)")
    _select(c)
    _timeout(c, 1.0, "each MISSION_ACK (5 retries)")
    c.set_defaults(func=cmd_plan)

    g = sub.add_parser("goto", parents=[common], help="MAV_CMD_DO_REPOSITION to LAT LON ALT (QGC's go to location)")
    g.add_argument("lat", type=_latitude, metavar="LAT", help="latitude, degrees")
    g.add_argument("lon", type=_longitude, metavar="LON", help="longitude, degrees")
    g.add_argument("alt", type=finite_float, metavar="ALT", help="metres above each drone's home (--amsl: AMSL)")
    g.add_argument("--amsl", action="store_true", help="ALT is above mean sea level")
    _select(g)
    _offset_options(g)
    _timeout(g, 5.0, "the COMMAND_ACKs")
    g.set_defaults(func=cmd_goto)


def _probability(s: str) -> float:
    v = finite_float(s)
    if not 0.0 <= v <= 1.0:
        raise argparse.ArgumentTypeError(f"must be in [0, 1], got {v}")
    return v


def _add_run_commands(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    """demo, record, report, trials (docs/gcs.md)."""
    from gcs.demo import MISSIONS

    p = sub.add_parser("demo", help="simulator + fleet + mission + report in one command")
    p.add_argument("mission", nargs="?", default="flock", choices=sorted(MISSIONS),
                   help="which paper's mission (default flock: the 50-drone experiment)")
    p.add_argument("--drones", type=positive_int, default=None, help="number of drones (default: the scenario's)")
    p.add_argument("--duration", type=positive_float, default=None,
                   help="mission length in sim seconds (default: the scenario's)")
    p.add_argument("--out", type=Path, default=None, help="run directory (default runs/demo-<mission>-<time>)")
    p.add_argument("--dropout", type=_probability, default=None, help="radio loss probability (default: scenario's)")
    p.add_argument("--realtime", action="store_true",
                   help="run in real time instead of lockstep (the default: the simulator waits for every "
                        "companion each 20 ms tick, so results do not depend on how fast this machine is)")
    p.add_argument("--base-port", type=port, default=DEFAULT_BASE_PORT, help="MAVLink base port (default 14540)")
    p.add_argument("--fleet", default=DEFAULT_FLEET, help="fleet name (default 'default')")
    p.add_argument("--seed", type=int, default=None, help="seed for spawn, noise and radio (default: scenario's)")
    p.add_argument("--scenario", default=None, help="scenario file or name instead of the mission's own")
    p.add_argument("--takeoff-alt", type=positive_float, default=None, help="takeoff altitude in m")
    p.add_argument("--procs", type=positive_int, default=None,
                   help="companion host processes (default: fleet up's, one per core beside the simulator's)")
    p.add_argument("--no-report", action="store_true", help="do not write the report at the end")
    p.add_argument("--view", nargs="?", const="native", choices=("native", "web"), default=None,
                   help="open the live 3-D view beside the demo (`gcs view`; web: the local web viewer)")
    p.add_argument("--attach", action="store_true",
                   help="fly the mission on a simulator (`sitl run --lockstep --hold`) and fleet already running, "
                        "on this or other hosts: start and stop nothing (docs/deploy.md)")
    _reach(p)
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("record", parents=[common], help="record a tlog per drone (GCS side) and the bus counters")
    p.add_argument("run_dir", type=Path, metavar="RUN_DIR")
    p.add_argument("--duration", type=positive_float, default=None, help="wall seconds (default: until Ctrl-C)")
    _select(p)
    p.set_defaults(func=cmd_record)

    p = sub.add_parser("report", help="metrics.json, PNG plots and report.md from a run directory")
    p.add_argument("run_dir", type=Path, metavar="RUN_DIR")
    p.add_argument("--out", type=Path, default=None, help="where to write (default RUN_DIR)")
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("view", help="live 3-D view of a running fleet, or replay of RUN_DIR (Rerun)")
    p.add_argument("run_dir", type=Path, nargs="?", default=None, metavar="RUN_DIR|FILE.rrd",
                   help="replay this run (writes RUN_DIR/run.rrd when missing); without it: live over Zenoh")
    p.add_argument("--web", action="store_true", help="serve the web viewer on 127.0.0.1 and print its URL "
                   "(default: the native viewer; the web one when there is no display)")
    p.add_argument("--base-port", type=port, default=DEFAULT_BASE_PORT, help="MAVLink base port (default 14540)")
    p.add_argument("--fleet", default=DEFAULT_FLEET, help=f"fleet name (default {DEFAULT_FLEET!r})")
    p.add_argument("--drones", type=positive_int, default=None, help="fleet size (default: the simulator's)")
    p.add_argument("--scenario", default=None,
                   help="scenario file or name, or - (a JSON scenario document on stdin): rings, obstacles, "
                        "plan, slots")
    p.add_argument("--save", type=Path, default=None, metavar="FILE.rrd", help="also write the live stream here")
    p.add_argument("--duration", type=positive_float, default=None, help="wall seconds (default: until Ctrl-C)")
    p.add_argument("--grpc-port", type=port, default=9876, help="the viewer's gRPC port (default 9876)")
    p.add_argument("--web-port", type=port, default=9090, help="the web viewer's HTTP port (default 9090)")
    p.add_argument("--screenshot", type=Path, default=None, metavar="FILE.png",
                   help="native viewer: save a PNG of its window once it has drawn the swarm, then close it "
                        "(needs a display; on a headless machine run under xvfb-run)")
    p.set_defaults(func=cmd_view)

    p = sub.add_parser("trials", help="Monte Carlo trials of a scenario (batch runner by default)")
    p.add_argument("scenario", metavar="SCENARIO", help="scenario TOML file or name (e.g. flock50)")
    p.add_argument("--trials", type=positive_int, default=10, help="number of trials (default 10)")
    p.add_argument("--seed", type=int, default=0, help="trial k uses seed S+k (default 0)")
    p.add_argument("--workers", type=positive_int, default=None, help="parallel workers (default: CPU count)")
    p.add_argument("--out", type=Path, default=None, help="output directory (default runs/trials-<name>-<time>)")
    p.add_argument("--drones", type=positive_int, default=None, help="drones per trial (default: scenario's)")
    p.add_argument("--duration", type=positive_float, default=None, help="mission sim seconds (default: scenario's)")
    p.add_argument("--dropout", type=_probability, default=None, help="radio loss probability override")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="batch override (fleet.X, world.X, controller.params.X, autopilot.X), repeatable")
    p.add_argument("--sitl", action="store_true", help="full SITL in lockstep per trial (sequential)")
    p.add_argument("--sweep", action="store_true",
                   help="race scenarios: the paper's Fig. 1 sweep, one trial per (eta, zeta, rho) on seed S")
    p.add_argument("--compare", action="store_true",
                   help="race scenarios with --sitl: also fly the same seeds in the batch runner, write compare.json")
    p.add_argument("--base-port", type=port, default=DEFAULT_BASE_PORT, help="MAVLink base port for --sitl")
    p.add_argument("--fleet", default=DEFAULT_FLEET, help="fleet name for --sitl")
    p.set_defaults(func=cmd_trials)


# ---- output ------------------------------------------------------------------------------
def _console():
    from rich.console import Console

    return Console(highlight=False, width=None if sys.stdout.isatty() else 160)


def _err(msg: str) -> None:
    print(f"gcs: error: {msg}", file=sys.stderr, flush=True)


def _print_results(title: str, results: list) -> int:  # list[DroneResult]
    """Per-drone result lines; returns the exit code (1 if any failed)."""
    con = _console()
    for r in sorted(results, key=lambda r: r.drone_id):
        colour = "green" if r.ok else "red"
        val = "" if r.value is None else f" = {r.value:g}"
        why = f" - {r.reason}" if r.reason else ""
        con.print(f"drone {r.drone_id}: {title} [{colour}]{r.status}[/{colour}]{val}{why}")
    bad = [r for r in results if not r.ok]
    if bad:
        _err(f"{title}: {len(bad)} of {len(results)} drone(s) failed: {', '.join(str(r.drone_id) for r in bad)}")
        return 1
    return 0


def _with_links(args: argparse.Namespace, action: Callable[[LinkSet], list]) -> list:
    """Open links to the selected drones, wait for heartbeats, run action on the online ones."""
    from gcs.commands import DroneResult

    ids = parse_selection(args.drone, args.drones)
    with target_from_args(args).links(ids) as links:
        silent = links.wait_heartbeats(HEARTBEAT_TIMEOUT_S)
        out = [DroneResult(i, False, "NO_HEARTBEAT", links.heartbeat_error(i, HEARTBEAT_TIMEOUT_S)) for i in silent]
        online = [i for i in ids if i not in silent]
        if online:
            out += action(links.subset(online))
    return out


# ---- commands ----------------------------------------------------------------------------
def cmd_vehicle(args: argparse.Namespace) -> int:
    from gcs import commands as c

    params: tuple[float, ...]  # COMMAND_LONG param1.. (missing ones are sent as 0)
    if args.cmd in ("arm", "disarm"):
        cmd, params = c.MAV_CMD_COMPONENT_ARM_DISARM, (1.0 if args.cmd == "arm" else 0.0,
                                                       21196.0 if args.force else 0.0)
    elif args.cmd == "takeoff":
        alt = math.nan if args.alt is None else args.alt
        cmd, params = c.MAV_CMD_NAV_TAKEOFF, (0.0, 0.0, 0.0, math.nan, math.nan, math.nan, alt)
    elif args.cmd == "land":
        cmd, params = c.MAV_CMD_NAV_LAND, (0.0, 0.0, 0.0, math.nan, math.nan, math.nan, math.nan)
    elif args.cmd == "rtl":
        cmd, params = c.MAV_CMD_NAV_RETURN_TO_LAUNCH, ()
    else:
        cmd, params = c.MAV_CMD_DO_SET_MODE, c.mode_params(args.mode_name)
    title = args.cmd if args.cmd != "mode" else f"mode {args.mode_name.upper()}"
    results = _with_links(args, lambda links: c.run_command(links, cmd, params, timeout_s=args.timeout))
    return _print_results(title, results)


def cmd_param(args: argparse.Namespace) -> int:
    from gcs import commands as c

    name = args.name.upper()
    if not 0 < len(name) <= 16:
        raise ValueError(f"parameter name {args.name!r} must be 1..16 characters")
    if args.param_cmd == "get":
        results = _with_links(args, lambda links: c.param_get(links, name, args.timeout))
        return _print_results(name, results)
    results = _with_links(args, lambda links: c.param_set(links, name, args.value, args.timeout))
    return _print_results(f"set {name} {args.value:g}", results)


def cmd_status(args: argparse.Namespace) -> int:
    from gcs.status import gather, table

    ids = parse_selection(args.drone, args.drones)
    target = target_from_args(args)
    with target.links(ids) as links:
        silent = links.wait_heartbeats(HEARTBEAT_TIMEOUT_S)
        rows = gather(links, target, args.drones)
        for i in silent:
            _err(links.heartbeat_error(i, HEARTBEAT_TIMEOUT_S))
    if args.json:
        print(json.dumps(rows, indent=2), flush=True)
    else:
        _console().print(table(rows, target.describe()))
    return 1 if silent else 0


def cmd_watch(args: argparse.Namespace) -> int:
    from rich.console import Group
    from rich.live import Live
    from rich.text import Text

    from gcs.status import LINK_LOST_S, StatsPoller, link_lost, row, swarm_figures, table

    ids = parse_selection(args.drone, args.drones)
    target = target_from_args(args)
    poller = StatsPoller(target, args.drones)
    period = 1.0 / args.rate
    title = target.describe()

    def f(v: float | None, unit: str) -> str:
        return "-" if v is None else f"{v:.2f} {unit}"

    def alerts_text(links: LinkSet, now: float) -> Text:
        """The last 5 CRITICAL-or-worse STATUSTEXTs of all drones (a crash, as it happens)."""
        items = sorted((t, ln.drone_id, text) for ln in links for (t, _sev, text) in ln.alerts)[-5:]
        out = Text()
        for t, i, text in items:
            stamp = time.strftime("%H:%M:%S", time.localtime(time.time() - (now - t)))
            out.append(f"\n{stamp} drone {i}: {text}", style="bold red")
        return out

    try:
        with target.links(ids) as links, Live(console=_console(), auto_refresh=False) as live:
            from gcs.rejects import LinkCounters

            counters, next_counters = LinkCounters(links), 0.0  # MAVLink reject counts, every 2 s
            for ln in links:
                ln.send_heartbeat()
            while True:
                if time.monotonic() >= next_counters:
                    counters.request()
                    next_counters = time.monotonic() + 2.0
                t_end = time.monotonic() + period
                n_alerts = sum(len(ln.alerts) for ln in links)
                was_lost = {ln.drone_id for ln in links if link_lost(ln)}
                while time.monotonic() < t_end:  # redraw early on a new alert or a newly lost link
                    links.poll(0.02)
                    if (sum(len(ln.alerts) for ln in links) != n_alerts
                            or {ln.drone_id for ln in links if link_lost(ln)} != was_lost):
                        break
                now = time.monotonic()
                rows = [row(ln, poller.stats, now, counters) for ln in links]
                fig = swarm_figures(rows)
                live_n = sum(r["state"] not in ("OFFLINE", "LOST") for r in rows)
                lost = [r["id"] for r in rows if r["state"] == "LOST"]
                crashed = [r["id"] for r in rows if r["state"] == "CRASHED"]
                summary = Text(f"{live_n}/{len(rows)} online, {sum(r['companion'] for r in rows)} companion(s); "
                               f"min distance {f(fig['min_distance_m'], 'm')}, "
                               f"velocity spread {f(fig['velocity_spread_mps'], 'm/s')}   (Ctrl-C to exit)")
                if crashed:
                    summary.append(f"\ncrashed: drone(s) {crashed}", style="bold red")
                if lost:
                    summary.append(f"\nlink lost: drone(s) {lost} (nothing received for {LINK_LOST_S:g} s)",
                                   style="bold red")
                live.update(Group(table(rows, title), summary, alerts_text(links, now)), refresh=True)
                if lost and live_n == 0 and not args.wait:
                    live.stop()
                    _err(f"link lost to every drone that was online ({lost}): no MAVLink from udp "
                         f"{args.base_port}.. for {LINK_LOST_S:g} s - did `sitl run` stop? (--wait keeps watching)")
                    return 1
    except KeyboardInterrupt:
        return 0
    finally:
        poller.close()


def cmd_mission(args: argparse.Namespace) -> int:
    from gcs.mission import build_command, send_mission

    cmd = build_command(args.mission_cmd, getattr(args, "mission", ""), getattr(args, "start_t_s", None))
    acks = send_mission(cmd, target_from_args(args), args.drones, args.timeout)
    con = _console()
    what = f"mission {args.mission_cmd}" + (f" {cmd.mission}" if cmd.mission else "")
    bad = []
    for i in range(args.drones):
        a = acks.get(i)
        if a is None:
            bad.append(i)
            con.print(f"drone {i}: {what} [red]NO ACK[/red] after {args.timeout:g} s - is `fleet up` running "
                      f"with --fleet {args.fleet} --base-port {args.base_port}?")
        elif a.ok:
            con.print(f"drone {i}: {what} [green]ok[/green]")
        else:
            bad.append(i)
            con.print(f"drone {i}: {what} [red]refused[/red] - {a.reason or 'no reason given'}")
    if bad:
        _err(f"{what}: {len(bad)} of {args.drones} drone(s) refused or did not answer")
        return 1
    return 0


def cmd_plan(args: argparse.Namespace) -> int:
    from gcs import plan_commands as pc

    ids = parse_selection(args.drone, args.drones)
    con = _console()
    if args.plan_cmd == "upload":
        spec = _offset_spec(args)
        if "{id}" not in args.file:
            from gcs.plan import load_plan

            for w in load_plan(args.file).warnings:  # bad files fail here (exit 2), before any link
                con.print(f"[yellow]plan: warning: {w}")

        def up(links: LinkSet) -> list:
            plans = pc.plans_for(args.file, list(links.links), spec, links)
            return pc.upload(links, plans, args.timeout)

        return _print_results(f"plan upload {args.file}", _with_links(args, up))
    if args.plan_cmd == "download":
        got: dict = {}

        def down(links: LinkSet) -> list:
            plans, results = pc.download(links, args.timeout)
            got.update(plans)
            return results

        results = _with_links(args, down)
        for path in pc.write_download(got, args.out, ids):
            con.print(f"plan download: wrote {path}")
        for p in got.values():
            for w in p.warnings:
                con.print(f"[yellow]plan: warning: {w}")
        return _print_results("plan download", results)
    if args.plan_cmd == "start":
        if args.first_seq < 0:
            raise ValueError(f"--from {args.first_seq}: must be >= 0")
        return _print_results("plan start", _with_links(args, lambda ln: pc.start(ln, args.first_seq, args.timeout)))
    if args.plan_cmd in ("resume", "pause"):
        sub_mode = pc.PX4_SUB_MISSION if args.plan_cmd == "resume" else pc.PX4_SUB_LOITER
        return _print_results(f"plan {args.plan_cmd}",
                              _with_links(args, lambda ln: pc.set_auto_mode(ln, sub_mode, args.timeout)))
    from gcs.plan import FENCE, MISSION, RALLY

    types = {"all": (MISSION, FENCE, RALLY), "mission": (MISSION,), "fence": (FENCE,), "rally": (RALLY,)}
    return _print_results(f"plan clear {args.mission_types}",
                          _with_links(args, lambda ln: pc.clear(ln, types[args.mission_types], args.timeout)))


def cmd_goto(args: argparse.Namespace) -> int:
    from gcs import plan_commands as pc

    spec = _offset_spec(args)
    parse_selection(args.drone, args.drones)  # bad selections exit 2 before any link
    results = _with_links(args, lambda ln: pc.goto(ln, args.lat, args.lon, args.alt, args.amsl, spec, args.timeout))
    return _print_results(f"goto {args.lat:.7f} {args.lon:.7f} {args.alt:g}{' AMSL' if args.amsl else ''}", results)


def _sim_time(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (math.isfinite(v) and v >= 0):
        raise argparse.ArgumentTypeError(f"sim time must be >= 0, got {text!r}")
    return v


def cmd_demo(args: argparse.Namespace) -> int:
    from gcs.demo import DemoError, DemoOptions, run_demo

    opt = DemoOptions(mission=args.mission, drones=args.drones, duration_s=args.duration, out=args.out,
                      dropout=args.dropout, lockstep=not args.realtime, base_port=args.base_port, fleet=args.fleet,
                      seed=args.seed, scenario=args.scenario, takeoff_alt_m=args.takeoff_alt,
                      report=not args.no_report, procs=args.procs, view=args.view, attach=args.attach,
                      target=target_from_args(args))
    try:
        run_dir, metrics = run_demo(opt)
    except DemoError as exc:
        _err(f"demo: {exc}")
        return 1
    con = _console()
    con.print(f"demo: run directory {run_dir}")
    if metrics is not None:
        keys = ("n_drones", "duration_s", "collisions", "min_distance_m", "consensus_time_s",
                "velocity_error_final_mps", "kcf_error_final_m", "order", "algebraic_connectivity_min")
        con.print("demo: " + ", ".join(f"{k} = {metrics.get(k)}" for k in keys if k in metrics))
        con.print(f"demo: report {run_dir / 'report.md'}")
    return 0


def cmd_record(args: argparse.Namespace) -> int:
    from gcs.record import record

    ids = parse_selection(args.drone, args.drones)
    con = _console()
    con.print(f"record: {len(ids)} drone(s) into {args.run_dir} "
              f"({f'{args.duration:g} s' if args.duration else 'Ctrl-C to stop'})")
    counts = record(args.run_dir, ids, target_from_args(args), args.drones, args.duration)
    silent = [i for i in ids if not counts.get(i)]
    con.print(f"record: {sum(counts.values())} messages; gcs_drone_<sysid>.tlog and bus_stats.json in "
              f"{args.run_dir}")
    if silent:
        _err(f"record: no telemetry from drone(s) {silent} - is `sitl run` running on base port {args.base_port}?")
        return 1
    return 0


def cmd_view(args: argparse.Namespace) -> int:
    from gcs.view import ViewUnavailable

    con = _console()

    def say(text: str) -> None:  # one line per message, however narrow the console: a URL stays whole
        con.print(text, soft_wrap=True)

    try:
        if args.run_dir is not None:
            from gcs.view.replay import view_run

            view_run(args.run_dir, args.web, args.grpc_port, args.web_port, say=say, screenshot=args.screenshot)
            return 0
        from gcs.view.live import run_live
        from gcs.view.scene import load_scene_scenario, scene_from_scenario

        sc, notes = load_scene_scenario(args.scenario)
        scene = scene_from_scenario(sc, args.drones, notes=notes)
        frames = run_live(target_from_args(args), args.drones, scene, web=args.web, grpc_port=args.grpc_port,
                          web_port=args.web_port, save=args.save, duration_s=args.duration, say=say,
                          screenshot=args.screenshot)
    except ViewUnavailable as exc:
        _err(f"view: {exc}")
        return 1
    con.print(f"view: {frames} frame(s) shown{'; saved ' + str(args.save) if args.save else ''}")
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from gcs.report import write_report

    metrics = write_report(args.run_dir, args.out)
    out = args.out or args.run_dir
    con = _console()
    for note in metrics.get("notes", []):
        con.print(f"[yellow]report: note: {note}")
    con.print(f"report: {out / 'report.md'}, {out / 'metrics.json'}, {len(metrics['figures'])} figure(s)")
    return 0


def cmd_trials(args: argparse.Namespace) -> int:
    import os

    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from fleet.scenario import find_scenario
    from fleet.trials import run_trials
    from gcs.analysis import mission_kind
    from gcs.trials import ANALYSED, trial_overrides, write_aggregate

    path = find_scenario(args.scenario).resolve()
    from fleet.batch import _as_scenario, parse_overrides

    sc = _as_scenario(path)  # validate before starting workers (ScenarioError is a ValueError)
    overrides = parse_overrides(args.set)
    if args.dropout is not None:
        overrides["fleet.dropout"] = args.dropout
    out = args.out or Path("runs") / f"trials-{sc.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    info = {"scenario": sc.name, "scenario_file": str(path), "seed": args.seed,
            "mode": "sitl" if args.sitl else "batch",
            "drones": args.drones or sc.fleet.n_drones, "duration_s": args.duration or sc.fleet.duration_s,
            "overrides": overrides}
    from gcs.analysis.racing import SWEEP_SIZE

    race = mission_kind(sc.world.kind) == "race"
    if (args.sweep or args.compare) and not race:
        raise ValueError("--sweep and --compare apply to race scenarios (world kind 'rings') only")
    if args.compare and not args.sitl:
        raise ValueError("--compare needs --sitl (it compares the SITL trials with the batch runner)")
    workers = min(args.workers or os.cpu_count() or 1, args.trials)
    con = _console()
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  console=con) as prog:
        task = prog.add_task(f"trials {sc.name}", total=SWEEP_SIZE if args.sweep else args.trials)
        failed = [0]

        def tick(row: dict) -> None:
            failed[0] += (not row.get("ok", True)) or bool(row.get("error"))
            prog.update(task, advance=1, description=f"trials {sc.name} ({failed[0]} failed)")

        if race:
            from gcs.trials import run_race_trials

            agg = run_race_trials(path, args, out, overrides, workers, tick)
        elif args.sitl:
            from gcs.trials import run_sitl_trials

            rows = run_sitl_trials(path, args, out, overrides, tick)
        else:
            info["workers"] = workers
            rows = run_trials(path, args.trials, args.seed, workers,
                              trial_overrides(overrides, args.drones, args.duration), lambda _d, _t, r: tick(r),
                              kind=ANALYSED, out=out)
    if race:
        rate = agg["completion_rate"]
        con.print(f"trials: {agg['trials']} race(s), {agg['errors']} error(s); drone completion rate "
                  f"{'-' if rate is None else f'{100 * rate:.1f} %'}, drone-drone collisions "
                  f"{agg['collisions']['drone_drone']}; {out / 'summary.md'}, {out / 'aggregate.json'}, "
                  f"{len(agg['figures'])} figure(s)")
        return 0 if agg["errors"] == 0 else 1
    agg = write_aggregate(rows, out, info)
    con.print(f"trials: {agg['succeeded']}/{agg['trials']} ran; completion rate {agg['completion_rate']}; "
              f"{out / 'trials.jsonl'}, {out / 'aggregate.json'}, {len(agg['histograms'])} histogram(s)")
    for e in agg["errors"][:5]:
        _err(f"trial {e['trial']} (seed {e['seed']}): {e['error']}")
    return 0 if agg["succeeded"] == agg["trials"] else 1


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if getattr(args, "fleet_sized", False):
            resolve_fleet_size(args)
        return args.func(args)
    except (ValueError, GcsError, RuntimeError, OSError) as exc:
        _err(str(exc))
        return 2 if isinstance(exc, ValueError) else 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
