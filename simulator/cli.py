"""`sitl run`: the simulator process (physics + autopilots + one MAVLink endpoint per drone)."""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time
from pathlib import Path

from simulator.argtypes import port, positive_float, positive_int
from swarm_wire.mavlink_udp import read_signing_key
from swarm_wire.zenoh_session import loopback_endpoint, zenoh_error_text, zenoh_exposure

DEFAULT_BASE_PORT = 14540
DEFAULT_FLEET = "default"


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="sitl", description="swarm-sitl simulator")
    sub = ap.add_subparsers(dest="cmd", required=True)
    run = sub.add_parser("run", help="run the simulator with one MAVLink endpoint per drone")
    run.add_argument("--drones", type=positive_int, default=1, help="number of drones (default 1)")
    run.add_argument("--world", default="empty",
                     help="built-in world (empty, flock, race, formation), a world or scenario TOML file, "
                          "or - (a JSON world or scenario document on stdin, what gcs demo sends)")
    run.add_argument("--lockstep", action="store_true", help="advance only when companions answered each tick")
    run.add_argument("--hold", action="store_true",
                     help="start with the clock held at t = 0: no physics steps, endpoints keep serving "
                          "(commands take effect at the held time, the t = 0 telemetry is repeated so "
                          "companions attach) until a release on Zenoh key swarm/<fleet>/sim/clock "
                          '({"v": 1, "action": "release"|"hold", "hold_at_t_s": T|null}); status on '
                          "swarm/<fleet>/sim/clock_status (simulator/clock_control.py)")
    run.add_argument("--speed", type=positive_float, default=1.0, help="real-time factor target (default 1)")
    run.add_argument("--base-port", type=port, default=DEFAULT_BASE_PORT,
                     help=f"drone i listens on UDP base+i (default {DEFAULT_BASE_PORT})")
    run.add_argument("--host", default="127.0.0.1",
                     help="address to bind the endpoints (default 127.0.0.1; beyond loopback only with --signing-key "
                          "or --insecure)")
    run.add_argument("--seed", type=int, default=0, help="seed for spawn, noise and wind (default 0)")
    run.add_argument("--signing-key", type=Path, help="file with a 32-byte MAVLink 2 signing key (hex or raw)")
    run.add_argument("--airframe", help="airframe TOML file (default: the formation paper's airframe)")
    run.add_argument("--physics-hz", type=positive_float, default=500.0, help="physics rate (default 500)")
    run.add_argument("--output", action="append", default=[],
                     help="also push telemetry to HOST:PORT (may use {i} or {port}, e.g. 127.0.0.1:{15000+i})")
    run.add_argument("--fleet", default=DEFAULT_FLEET, help="fleet name for the Zenoh ground-truth key")
    run.add_argument("--no-truth", action="store_true", help="do not publish ground truth on Zenoh")
    run.add_argument("--zenoh-connect", action="append", default=[], metavar="ENDPOINT",
                     help="the fleet's Zenoh router, e.g. tls/HOST:7447 (repeatable; alone: a client of it)")
    run.add_argument("--zenoh-listen", action="append", default=[], metavar="ENDPOINT",
                     help="Zenoh endpoint to listen on as a peer (loopback unless --insecure)")
    run.add_argument("--zenoh-tls", metavar="DIR",
                     help="TLS identity for the router: the directory `fleet keys` wrote (ca.pem, sim.pem, sim.key)")
    run.add_argument("--insecure", action="store_true",
                     help="allow MAVLink endpoints (--host) or a Zenoh listener beyond loopback without "
                          "authentication (anyone who reaches them can command every drone)")
    run.add_argument("--out", type=Path, help="run directory: tlog per drone and sim_metrics.json")
    run.add_argument("--duration", type=positive_float, help="stop after this many simulated seconds")
    run.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                     help="set an autopilot parameter on every drone at start (repeatable)")
    return ap



def mavlink_exposure(host: str, signed: bool, insecure: bool) -> str | None:
    """Why the endpoints may not bind to host (None when they may): beyond loopback they must be signed."""
    if signed or insecure or loopback_endpoint(f"udp/{host}:0"):
        return None
    return (f"--host {host} opens every drone's MAVLink endpoint (arm, takeoff, mode, setpoints, parameters) to "
            "anyone on that network: give --signing-key FILE (MAVLink 2 signing; companions and gcs take the same "
            "key), or --insecure to accept that")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.cmd == "run":
        return run(args)
    return 2


def run(args: argparse.Namespace) -> int:
    from simulator.mavlink import PARAM_DEFS as MAV_PARAM_DEFS
    from simulator.mavlink.endpoint import MavlinkEndpoints
    from simulator.physics.airframe import Airframe, AirframeError, default_airframe
    from simulator.recorder import TruthRecorder
    from simulator.runner import SitlRunner
    from simulator.sim import Simulation
    from simulator.worlds.registry import WorldError, load_world, make_world, wind_config

    def fail(msg: str) -> int:
        print(f"sitl: error: {msg}", file=sys.stderr)
        return 2

    try:
        airframe = Airframe.from_toml(args.airframe) if args.airframe else default_airframe()
        given = load_world(args.world)
        world = make_world(given.config, args.drones, args.seed, given.source)
        wind = wind_config(given.config)
    except (AirframeError, WorldError, OSError) as exc:
        return fail(str(exc))
    try:
        key = read_signing_key(args.signing_key) if args.signing_key else None
    except ValueError as exc:
        return fail(str(exc))
    why = mavlink_exposure(args.host, key is not None, args.insecure) or zenoh_exposure(
        args.zenoh_listen, args.zenoh_connect, args.zenoh_tls, args.insecure)
    if why is not None:
        return fail(why)
    tls = None
    if args.zenoh_tls:
        from swarm_wire.tls import TlsError, load_identity

        try:
            tls = load_identity(args.zenoh_tls, "sim")
        except TlsError as exc:
            return fail(str(exc))
    try:
        sim = Simulation(args.drones, world, airframe, dt_s=1.0 / args.physics_hz, seed=args.seed,
                         extra_param_defs=MAV_PARAM_DEFS, wind=wind)
    except ValueError as exc:
        return fail(str(exc))
    # a scenario used as the world brings its [autopilot] table (e.g. ATT_CTRL); --param wins
    scenario_params = [f"{k}={v}" for k, v in given.autopilot.items()]
    for item in scenario_params + args.param:
        name, _, value = item.partition("=")
        try:
            for i in range(args.drones):
                sim.autopilot.set_param(i, name.strip(), float(value))
        except (ValueError, KeyError) as exc:
            return fail(f"--param {item}: {exc}")
    from simulator.warmup import warm_numba_cache

    # after the arguments are checked (a typo fails at once, not after a first-run compile), before any
    # endpoint opens (nobody waits on the compile)
    compile_s = warm_numba_cache()
    if compile_s > 2.0:
        print(f"sitl: compiled the simulator's numba kernels in {compile_s:.1f} s (first run; cached now)", flush=True)
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
    try:
        endpoints = MavlinkEndpoints(sim.autopilot, base_port=args.base_port, host=args.host, outputs=args.output,
                                     signing_key=key, tlog_dir=args.out, seed=args.seed)
    except (OSError, ValueError) as exc:
        return fail(str(exc))
    truth = None
    session = None
    clock_link = None
    if not args.no_truth or args.hold:
        # one Zenoh session for the process: ground truth (unless --no-truth) and clock control
        from simulator.clock_control import ZenohClockLink
        from swarm_wire.ports import zenoh_config
        from swarm_wire.zenoh_session import open_session

        zcfg = zenoh_config(args.base_port, 0, args.zenoh_connect, args.zenoh_listen, tls)
        try:
            session = open_session(zcfg)
        except Exception as exc:  # zenoh raises its own error types
            endpoints.close()
            where = f" to the router at {', '.join(args.zenoh_connect)}" if zcfg.mode == "client" else ""
            hint = (" (is the router up, and sim.pem from this fleet's `fleet keys`?)" if tls is not None else
                    " (is `fleet router` up there?)" if zcfg.mode == "client" else " (a port in use?)")
            return fail(f"cannot open the Zenoh session{where}: {zenoh_error_text(exc)}{hint}")
        if not args.no_truth:
            from swarm_wire.truth import TruthPublisher

            truth = TruthPublisher(args.fleet, args.drones, session=session)
        clock_link = ZenohClockLink(session, args.fleet)
    barrier_pub = None
    if session is not None:
        from swarm_wire.barrier import barrier_key

        barrier_pub = session.declare_publisher(barrier_key(args.fleet))
    recorder = TruthRecorder(sim, args.out / "truth.npz") if args.out else None
    bus_up = None
    if session is not None and zcfg.mode == "client":  # a client of a router: the clock needs it (lockstep)
        zs = session
        bus_up = lambda: any(True for _ in zs.info.routers_zid())  # noqa: E731
    runner = SitlRunner(sim, endpoints, lockstep=args.lockstep, speed=args.speed, truth_publisher=truth,
                        recorder=recorder, hold=args.hold, clock_link=clock_link,
                        barrier_publisher=None if barrier_pub is None else barrier_pub.put, bus_up=bus_up)
    view = None
    if truth is not None:  # full truth for `gcs view`, sent only while a viewer subscribes
        from simulator.view_stream import ViewPublisher

        view = runner.view_publisher = ViewPublisher(args.fleet, session)

    def on_signal(signum, frame):
        runner.stop()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    last = args.base_port + args.drones - 1
    if args.insecure and mavlink_exposure(args.host, key is not None, False) is not None:
        print(f"sitl: WARNING: --insecure: every drone's MAVLink endpoint on udp {args.host} takes unsigned commands "
              "and setpoints from anyone who reaches it", flush=True)
    print(f"sitl: {args.drones} drone(s) in {given.source} on udp {args.host}:{args.base_port}"
          f"{'..' + str(last) if last != args.base_port else ''}, "
          f"{'lockstep' if args.lockstep else f'real time x{args.speed:g}'}, pid {os.getpid()}", flush=True)
    wall0 = time.monotonic()
    code = 0
    try:
        runner.run(args.duration)
    except Exception as exc:  # report, still write what was recorded
        print(f"sitl: error: simulator stopped: {exc!r}", file=sys.stderr)
        code = 1
    finally:
        endpoints.close()
        if truth is not None:
            truth.close()
        if view is not None:
            view.close()
        if clock_link is not None:
            clock_link.close()
        if session is not None:
            session.close()
        wall = time.monotonic() - wall0
        metrics = sim.metrics()
        metrics.update({"wall_time_s": round(wall, 3), "real_time_factor": round(sim.t_s / max(wall, 1e-9), 3),
                        "lockstep_timeouts": runner.stats.lockstep_timeouts,
                        "companion_absences": [a.as_dict() for a in runner.barrier.absences],
                        "router_outages": runner.bus_outages,
                        "clock_commands_dropped": runner.clock_drops,
                        "setpoint_age_ms": runner.stats.setpoint_age.summary_ms(),
                        "setpoint_age_mission_ms": (None if runner.stats.setpoint_age_mission is None else
                                                    runner.stats.setpoint_age_mission.summary_ms()),
                        "mavlink": {i + 1: endpoints.counters(i) for i in range(args.drones)}})
        try:
            if recorder is not None:
                recorder.save()
            if args.out:
                (args.out / "sim_metrics.json").write_text(json.dumps(metrics, indent=2))
        except OSError as exc:  # disk full, read-only run directory: say so, keep the summary line
            print(f"sitl: error: cannot write the run directory {args.out}: {exc}", file=sys.stderr)
            code = 1
        print(f"sitl: stopped at t={sim.t_s:.2f} s sim, {wall:.2f} s wall (x{metrics['real_time_factor']:.2f}), "
              f"{metrics['collisions']} collision(s)", flush=True)
    return code


if __name__ == "__main__":
    sys.exit(main())
