"""`fleet up|down|restart|host|companion`: the companion computers of a swarm."""

from __future__ import annotations

import argparse
import signal
import sys
import time
from pathlib import Path
from typing import Any

from simulator.argtypes import float_in, int_at_least
from swarm_wire.ports import DEFAULT_FLEET, DEFAULT_MAVLINK_BASE_PORT


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--drones", type=int_at_least(1), help="number of drones (default: scenario's, else 1)")
    p.add_argument("--controller", help="controller name (hover, consensus, kcf, lqr_race, formation)")
    p.add_argument("--scenario", type=Path, help="scenario TOML (controller, its parameters, radio)")
    p.add_argument("--base-port", type=int_at_least(1024), default=DEFAULT_MAVLINK_BASE_PORT,
                   help=f"drone i's MAVLink endpoint is UDP base+i (default {DEFAULT_MAVLINK_BASE_PORT})")
    p.add_argument("--sim-host", "--host", dest="sim_host", default="127.0.0.1", metavar="ADDR",
                   help="the simulator's address, its `sitl run --host` (default 127.0.0.1)")
    p.add_argument("--fleet", default=DEFAULT_FLEET, help=f"fleet name, the Zenoh key prefix (default {DEFAULT_FLEET})")
    p.add_argument("--range", dest="range_m", type=float_in(0.0, 1e9), help="radio range (m)")
    p.add_argument("--dropout", type=float_in(0.0, 1.0), help="Bernoulli message loss probability")
    p.add_argument("--latency-ms", type=float_in(0.0, 1e5), help="radio latency (ms of sim time)")
    p.add_argument("--jitter-ms", type=float_in(0.0, 1e5), help="radio latency jitter (ms)")
    p.add_argument("--seed", type=int, help="seed for the radio emulation (default: scenario's, else 0)")
    p.add_argument("--control-hz", type=float_in(1.0, 1000.0), help="control rate (default: scenario's, else 50)")
    p.add_argument("--autostart", action="store_true", help="start the mission without waiting for the GCS")
    p.add_argument("--signing-key", type=Path, help="MAVLink 2 signing key file (same as sitl's)")
    p.add_argument("--zenoh-connect", action="append", default=[], metavar="ENDPOINT",
                   help="the fleet's Zenoh router, e.g. tls/HOST:7447 (repeatable; alone: a client of it)")
    p.add_argument("--zenoh-listen", action="append", default=[], metavar="ENDPOINT",
                   help="Zenoh endpoint to listen on as a peer (loopback unless --insecure)")
    p.add_argument("--zenoh-tls", metavar="DIR",
                   help="TLS identity for the router: the directory `fleet keys` wrote (ca.pem and the drones-A-B "
                        "pair that covers these drones)")
    p.add_argument("--insecure", action="store_true", help="allow a plain --zenoh-listen beyond loopback")
    p.add_argument("--peer-wait-ms", type=float_in(0.0, 60000.0), default=None,
                   help="how long a control tick waits for a lagging companion host's previous tick (wall ms, "
                        "default 800, below the simulator's 1 s lockstep timeout; 0 = never wait, for real-time "
                        "runs that must not stall)")
    p.add_argument("--wait-for-sim", action="store_true",
                   help="when the simulator goes silent (no telemetry for 1.5 s, $SWARM_SIM_LOSS_S), log it and "
                        "keep waiting for it instead of exiting (exit code 5)")


def drone_ids(text: str) -> list[int]:
    """argparse type for --ids: "3", "0-24" or "0,2,5-7"."""
    out: list[int] = []
    try:
        for part in text.split(","):
            a, _, b = part.strip().partition("-")
            lo, hi = int(a), int(b) if b else int(a)
            if lo < 0 or hi < lo:
                raise ValueError
            out.extend(range(lo, hi + 1))
    except ValueError:
        raise argparse.ArgumentTypeError(f"bad drone id list {text!r}: use e.g. 3, 0-24 or 0,2,5-7") from None
    return sorted(set(out))


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="fleet", description="swarm-sitl companion computers")
    sub = ap.add_subparsers(dest="cmd", required=True)
    up = sub.add_parser("up", help="start the companions (in K host processes) and supervise them")
    _common(up)
    up.add_argument("--run-dir", type=Path, help="where per-companion logs go (default runs/fleet-<fleet>-<time>)")
    up.add_argument("--timeout", type=float_in(1.0, 3600.0), default=60.0, help="startup timeout (s)")
    up.add_argument("--settings-stdin", action="store_true", help=argparse.SUPPRESS)  # from `gcs demo`
    up.add_argument("--ids", type=drone_ids, default=None, metavar="A-B",
                    help="only these drones' companions (a fleet spread over several computers: each runs its "
                         "share, e.g. --ids 0-4 here and --ids 5-9 there; default all)")
    up.add_argument("--procs", type=int_at_least(1), default=None,
                    help="companion host processes K (default: one per CPU core beside the simulator's, at "
                         "most N); each hosts N/K companions with their own MAVLink link and controller; "
                         "--procs N = one process per drone")
    down = sub.add_parser("down", help="stop the companions started by `fleet up`")
    down.add_argument("--fleet", default=DEFAULT_FLEET)
    down.add_argument("--base-port", type=int_at_least(1024), default=DEFAULT_MAVLINK_BASE_PORT)
    rst = sub.add_parser("restart", help="restart the companion host of one drone in a running `fleet up` "
                                         "(it rejoins the running mission)")
    rst.add_argument("--drone", type=int_at_least(0), required=True, help="drone index whose host to restart")
    rst.add_argument("--fleet", default=DEFAULT_FLEET)
    rst.add_argument("--base-port", type=int_at_least(1024), default=DEFAULT_MAVLINK_BASE_PORT)
    rst.add_argument("--timeout", type=float_in(1.0, 3600.0), default=60.0,
                     help="how long to wait for the restarted host's READY (s, default 60)")
    host = sub.add_parser("host", help="run the companions of several drones in one process (what `fleet up` starts)")
    host.add_argument("--ids", type=drone_ids, required=True, help="hosted drone indices, e.g. 0-24")
    host.add_argument("--record-dir", type=Path, help="write each drone's controller metrics to DIR/drone_<i>.jsonl")
    host.add_argument("--parent-pid", type=int, help=argparse.SUPPRESS)  # supervisor: die with it
    # from the supervisor (fleet/supervision.py): resolved settings on stdin, READY/FAILED on a pipe
    host.add_argument("--settings-stdin", action="store_true", help=argparse.SUPPRESS)
    host.add_argument("--status-fd", type=int, help=argparse.SUPPRESS)
    host.add_argument("--fleet-wait", type=float_in(0.0, 3600.0), default=0.0, metavar="S",
                      help="before flying, wait up to S s until the hosts of every other drone are heard "
                           "(fleet up sets it)")
    _common(host)
    rt = sub.add_parser("router", help="run the Zenoh router of a fleet spread over several hosts (every part "
                                       "a client of it: --zenoh-connect)")
    rt.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                    help="Zenoh endpoint to listen on, repeatable (default tcp/127.0.0.1:7447; beyond loopback "
                         "tls/0.0.0.0:7447 with --zenoh-tls)")
    rt.add_argument("--zenoh-tls", metavar="DIR", help="mutual TLS and access control from the directory `fleet keys` "
                                                      "wrote (router.pem, ca.pem, fleet.json)")
    rt.add_argument("--insecure", action="store_true",
                    help="allow a plain tcp/ endpoint beyond loopback (no authentication: anyone can join)")
    ks = sub.add_parser("keys", help="make a fleet's certificates for Zenoh TLS (a CA, one per part) and the layout "
                                     "the router's access control is built from")
    ks.add_argument("--out", type=Path, required=True, help="directory to write (ca.pem, NAME.pem/.key, fleet.json)")
    ks.add_argument("--fleet", default=DEFAULT_FLEET, help=f"fleet name (default {DEFAULT_FLEET})")
    ks.add_argument("--companions", action="append", default=[], metavar="A-B", required=True,
                    help="the drones one companion computer hosts, repeatable (e.g. --companions 0-4 "
                         "--companions 5-9): one certificate drones-A-B each")
    ks.add_argument("--router-address", action="append", default=[], metavar="ADDR",
                    help="an address or name the parts connect to the router by (in its certificate), repeatable")
    ks.add_argument("--days", type=int_at_least(1), default=365, help="validity in days (default 365)")
    comp = sub.add_parser("companion", help="run one drone's companion alone (a host of one)")
    comp.add_argument("--id", type=int_at_least(0), required=True, help="drone index (sysid - 1)")
    comp.add_argument("--record-dir", type=Path, help="write controller metrics to DIR/drone_<id>.jsonl")
    _common(comp)
    return ap


def companion_settings(args: argparse.Namespace) -> dict[str, Any]:
    """Merge scenario file and flags (flags win) into CompanionConfig keyword arguments; exits with a
    clear error on a bad scenario, no controller or an unknown one."""
    from fleet.scenario import ScenarioError, load_scenario
    from fleet.supervision import resolve_settings

    try:
        sc = None if args.scenario is None else load_scenario(args.scenario)
        return resolve_settings(sc, controller=args.controller, drones=args.drones, seed=args.seed,
                                control_hz=args.control_hz, range_m=args.range_m, dropout=args.dropout,
                                latency_ms=args.latency_ms, jitter_ms=args.jitter_ms)
    except (ScenarioError, OSError, ValueError) as exc:
        raise SystemExit(f"fleet: error: {exc}") from None


def _forward_args(args: argparse.Namespace) -> list[str]:
    """The flags `fleet up` passes on to every companion besides the resolved settings (its stdin)."""
    out: list[str] = []
    for flag, val in (("--base-port", args.base_port), ("--sim-host", args.sim_host), ("--fleet", args.fleet),
                      ("--signing-key", args.signing_key), ("--peer-wait-ms", args.peer_wait_ms),
                      ("--zenoh-tls", args.zenoh_tls)):
        if val is not None:
            out += [flag, str(val)]
    for ep in args.zenoh_connect:
        out += ["--zenoh-connect", ep]
    for ep in args.zenoh_listen:
        out += ["--zenoh-listen", ep]
    if args.autostart:
        out.append("--autostart")
    if args.insecure:
        out.append("--insecure")
    if args.wait_for_sim:
        out.append("--wait-for-sim")
    return out


def _settings_from_stdin() -> dict[str, Any]:
    """`--settings-stdin`: the resolved settings a parent process wrote (fleet/supervision.py)."""
    from fleet.supervision import read_settings

    try:
        return read_settings(sys.stdin)
    except ValueError as exc:
        raise SystemExit(f"fleet: error: {exc}") from None


def cmd_host(args: argparse.Namespace) -> int:
    from fleet.host import HostConfig, run_host
    from swarm_wire.zenoh_session import zenoh_exposure

    s = _settings_from_stdin() if getattr(args, "settings_stdin", False) else companion_settings(args)
    ids = [args.id] if args.cmd == "companion" else args.ids
    if max(ids) >= s["n_drones"]:
        raise SystemExit(f"fleet: error: drone {max(ids)} but the fleet has {s['n_drones']} drone(s)")
    key = None
    if args.signing_key:
        from swarm_wire.mavlink_udp import read_signing_key

        try:
            key = read_signing_key(args.signing_key)
        except ValueError as exc:
            raise SystemExit(f"fleet: error: {exc}") from None
    extra = {} if args.peer_wait_ms is None else {"peer_wait_s": args.peer_wait_ms / 1000.0}
    extra["fleet_wait_s"] = getattr(args, "fleet_wait", 0.0)
    extra["wait_for_sim"] = args.wait_for_sim
    why = zenoh_exposure(args.zenoh_listen, args.zenoh_connect, args.zenoh_tls, args.insecure)
    if why is not None:
        raise SystemExit(f"fleet: error: {why}")
    if args.zenoh_tls:
        from swarm_wire.tls import TlsError, companion_identity, load_identity

        try:
            load_identity(args.zenoh_tls, companion_identity(args.zenoh_tls, ids))
        except TlsError as exc:
            raise SystemExit(f"fleet: error: {exc}") from None
    cfg = HostConfig(drone_ids=ids, host=args.sim_host, base_port=args.base_port, fleet=args.fleet,
                     signing_key=key, autostart=args.autostart, zenoh_connect=args.zenoh_connect,
                     zenoh_listen=args.zenoh_listen, zenoh_tls=args.zenoh_tls,
                     record_dir=str(args.record_dir) if args.record_dir else None,
                     status_fd=getattr(args, "status_fd", None), **extra, **s)
    return run_host(cfg, getattr(args, "parent_pid", None))


def cmd_up(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.progress import Progress

    from fleet.launcher import EXIT_SIM_LOST, FleetLauncher, default_procs, take_over_stale
    from fleet.presence import EXIT_BUS_LOST

    # validated once here (or by the `gcs demo` that started us), before starting N processes
    s = _settings_from_stdin() if args.settings_stdin else companion_settings(args)
    n = s["n_drones"]
    # a live fleet (supervisor pid + start time) refuses; a stale state file is taken over with a
    # warning and the orphaned hosts it or /proc names are stopped first
    err = take_over_stale(args.fleet, args.base_port)
    if err is not None:
        print(f"fleet: error: {err}", file=sys.stderr)
        return 2
    run_dir = args.run_dir or Path("runs") / f"fleet-{args.fleet}-{time.strftime('%Y%m%d-%H%M%S')}"
    from swarm_wire.zenoh_session import zenoh_exposure

    why = zenoh_exposure(args.zenoh_listen, args.zenoh_connect, args.zenoh_tls, args.insecure)
    if why is not None:
        print(f"fleet: error: {why}", file=sys.stderr)
        return 2
    if args.ids is not None and max(args.ids) >= n:
        print(f"fleet: error: --ids {args.ids[0]}-{args.ids[-1]} but the fleet has {n} drone(s)", file=sys.stderr)
        return 2
    if args.zenoh_tls:  # every host checks its own identity at start; one line here instead of K
        from fleet.launcher import split_drones
        from swarm_wire.tls import TlsError, companion_identity, load_identity

        mine = args.ids or list(range(n))
        try:
            for ids in split_drones(mine, args.procs or default_procs(len(mine))):
                load_identity(args.zenoh_tls, companion_identity(args.zenoh_tls, ids))
        except TlsError as exc:
            print(f"fleet: error: {exc}", file=sys.stderr)
            return 2
    launcher = FleetLauncher(n, _forward_args(args), s, run_dir, args.fleet, args.base_port, args.procs,
                             drone_ids=args.ids)
    console = Console(stderr=True)
    stop = {"flag": False}

    def on_signal(signum, frame):
        stop["flag"] = True

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        with Progress(console=console, transient=True) as prog:
            task = prog.add_task(f"starting {n} companions ({s['controller']}) in "
                                 f"{min(n, args.procs or default_procs(n))} host process(es)", total=n)
            failed = launcher.up(args.timeout, lambda done, tot: prog.update(task, completed=done),
                                 should_stop=lambda: stop["flag"])
        if stop["flag"]:
            return 130
        if failed:
            for msg in launcher.check():
                console.print(f"[red]{msg}")
            for i, why in sorted(launcher.failures.items()):
                console.print(f"[red]fleet: companion {i} FAILED: {why}")
            console.print(f"[red]fleet: {len(failed)} companion(s) not ready: {failed} (logs in {launcher.log_dir})")
            return 1
        console.print(f"fleet: {n} companions up ({s['controller']}) in {len(launcher.groups)} host process(es), "
                      f"logs in {launcher.log_dir}; "
                      "`fleet down` or Ctrl-C stops them")
        while not stop["flag"]:
            for msg in launcher.check():
                console.print(f"[red]fleet: {msg}")
            for msg in launcher.serve_restarts():  # `fleet restart --drone I`
                console.print(f"fleet: {msg}")
            launcher.poll_status()  # a restarted host's READY/FAILED, for `fleet restart`
            if not launcher.alive():
                codes = launcher.exit_codes()
                if EXIT_BUS_LOST in codes.values():
                    console.print(f"[red]fleet: lost the Zenoh bus: {sum(c == EXIT_BUS_LOST for c in codes.values())} "
                                  f"of {len(codes)} companion host(s) could not get their Zenoh session back and "
                                  f"exited; exiting (code {EXIT_BUS_LOST}; is the router up, the network there?)")
                    return EXIT_BUS_LOST
                if EXIT_SIM_LOST in codes.values():
                    console.print(f"[red]fleet: lost the simulator: {sum(c == EXIT_SIM_LOST for c in codes.values())} "
                                  f"of {len(codes)} companion host(s) heard no telemetry and exited; exiting "
                                  f"(code {EXIT_SIM_LOST}; `fleet up --wait-for-sim` waits for it)")
                    return EXIT_SIM_LOST
                console.print("[red]fleet: every companion host has exited")
                return 1
            time.sleep(0.5)
        return 0
    finally:
        launcher.down()


def cmd_down(args: argparse.Namespace) -> int:
    from fleet.launcher import stop_from_state

    try:
        print(f"fleet: {stop_from_state(args.fleet, args.base_port)}")
    except FileNotFoundError as exc:
        print(f"fleet: error: {exc}", file=sys.stderr)
        return 1
    return 0


def cmd_restart(args: argparse.Namespace) -> int:
    from fleet.launcher import RestartError, request_restart

    try:
        print(f"fleet: {request_restart(args.fleet, args.base_port, args.drone, args.timeout)}", flush=True)
    except RestartError as exc:
        print(f"fleet: error: {exc}", file=sys.stderr)
        return 1
    return 0


def cmd_router(args: argparse.Namespace) -> int:
    from fleet.router import DEFAULT_LISTEN, run_router

    return run_router(args.listen or [DEFAULT_LISTEN], args.zenoh_tls, args.insecure,
                      log=lambda text: print(text, flush=True))


def cmd_keys(args: argparse.Namespace) -> int:
    from fleet.keys import make_keys, parse_range

    try:
        layout = make_keys(args.out, args.fleet, [parse_range(r) for r in args.companions], args.router_address,
                           args.days)
    except (ValueError, OSError) as exc:
        print(f"fleet: error: {exc}", file=sys.stderr)
        return 2
    print(f"fleet: keys for fleet {layout.fleet!r} in {args.out}: ca.pem, router, sim, gcs, "
          f"{', '.join(sorted(layout.companions))} (NAME.pem + NAME.key each), fleet.json; keep ca.key off the "
          "fleet's machines")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return {"up": cmd_up, "down": cmd_down, "restart": cmd_restart, "host": cmd_host,
            "companion": cmd_host, "router": cmd_router, "keys": cmd_keys}[args.cmd](args)


if __name__ == "__main__":
    sys.exit(main())
