"""A companion host: K companions in one process, each with its own MAVLink link, controller and
bus identity; one Zenoh session, one receive path and one event loop for all of them.

Every hosted drone keeps what made a companion real: its own UDP MAVLink connection to its own
drone's endpoint (sysid = drone + 1, compid 191), its own controller instance, its own state and
stats keys and its own radio-emulation counters. What is shared is what used to cost N^2:
the Zenoh session (K + 2 sessions in a fleet instead of N + 2), the decoding of each bus sample,
and the event loop (it wakes on a datagram or a control sample; no fixed-period polling).

The control loop is clocked by telemetry, on sim time: a LOCAL_POSITION_NED that reaches a
drone's next control tick (the 20 ms grid the lockstep barrier uses) runs that drone's
controller on the freshest state. Drones whose tick is due together run as one batch
(`Controller.update_batch`). Per tick, in this order: wait for the peers' marks of the previous
tick (HostBus.wait_peers), drain and deliver the bus, start scheduled missions, run the
controllers, publish the states that are due, put this host's tick mark, then per drone: an
OFFBOARD request if due, then the setpoint stamped with the state's time (the request goes
first so the simulator has applied it before its lockstep barrier sees the setpoint).

Faults: a host that hears nothing from any of its drones' endpoints for `sim_loss_s` of wall time
(the endpoints' keep-alive heartbeat is 1 Hz, held clocks repeat telemetry every 0.2 s, so only a
dead or frozen simulator is that quiet) logs `lost the simulator: no telemetry from drones A-B`,
closes its records and exits with EXIT_SIM_LOST (`--wait-for-sim`: logs it and keeps waiting for
the same simulator). A host that starts while its fleet flies a mission (`fleet restart`) asks its
peers for the mission state (fleet/mission.py host_mission_key) before READY and rejoins it.

A host that was away (stopped, starved, or cut off from Zenoh) rejoins by itself at the
simulator's current tick (fleet/presence.py): it drains the telemetry that queued meanwhile,
reopens its Zenoh session when the far side may have expired it, and ticks again on the first
datagram that arrives after that. Its drones' failsafe decides what they fly meanwhile; once back,
a drone in the failsafe's HOLD goes back to OFFBOARD while the mission runs, one that the failsafe
took on to LAND stays there (`Agent.offboard_request_due`). A host whose Zenoh session does not
come back within `bus_loss_s` says so and exits (EXIT_BUS_LOST) rather than tick blind.
"""

from __future__ import annotations

import json
import math
import os
import select
import signal
import sys
import time
from collections import defaultdict
from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np

from fleet.agent import Agent
from fleet.bus.host_bus import HostBus
from fleet.bus.link_emulation import LinkParams
from fleet.controllers import make_controller
from fleet.controllers.base import Controller, Observation, Setpoint, TrajectorySetpoint, VehicleInfo, step_group
from fleet.gc_quiet import quiet_gc
from fleet.mavlink_client import (
    CONTROL_STREAMS,
    PX4_MAIN_AUTO,
    PX4_MAIN_OFFBOARD,
    PX4_SUB_LOITER,
    QUIET_RATE_HZ,
    QUIET_STREAMS,
    LinkTimeout,
    VehicleLink,
    mavlink2,
)
from fleet.mission import (
    MissionAck,
    MissionCommand,
    MissionError,
    ack_key,
    decode_command,
    decode_mission_state,
    encode_mission_state,
    host_mission_key,
    mission_key,
)
from fleet.presence import EXIT_BUS_LOST, REOPEN_AFTER_GAP_S, AwayWatch, BusWatch
from fleet.supervision import StatusWriter
from swarm_wire.ids import id_ranges
from swarm_wire.ports import zenoh_config
from swarm_wire.tls import companion_identity, load_identity
from swarm_wire.zenoh_session import zenoh_error_text

STARTUP_PARAMS = ("VEH_MASS_KG", "THR_MAX_N", "COM_OF_STRM_T", "COM_OF_LOSS_T", "COM_OBL_HOLD_T")
MAV_CMD_DO_SET_MODE = 176
GATHER_S = 0.02  # wall s a tick waits for the rest of its hosted drones' telemetry
EXIT_SIM_LOST = 5  # run_host's exit code when the simulator went silent (fleet up exits with it too)
MISSION_QUERY_S = 1.0  # wall s a starting host waits for its peers' mission states
KEEPALIVE_S = 0.2  # while a tick waits for a lagging peer: re-send the last setpoints this often (wall s)
REJOIN_S = 0.04  # a detached peer host is waited for again once it marks a tick this close (simulator/lockstep.py)
HOLD_MARGIN_S = 0.5  # sim s before the offboard-loss failsafe's HOLD turns into LAND: too late to retake OFFBOARD


class HostWasAway(Exception):
    """Raised inside a wait when the host's loop finds it did not run for a while (AwayWatch)."""

    def __init__(self, gap_s: float) -> None:
        super().__init__(f"away for {gap_s:.1f} s")
        self.gap_s = gap_s


@dataclass
class HostConfig:
    drone_ids: list[int]
    n_drones: int
    controller: str
    controller_params: dict[str, Any] = field(default_factory=dict)
    host: str = "127.0.0.1"
    base_port: int = 14540
    fleet: str = "default"
    control_rate_hz: float = 50.0
    bus_rate_hz: float = 20.0
    link: dict[str, Any] = field(default_factory=dict)  # LinkParams fields
    seed: int = 0
    signing_key: bytes | None = None
    connect_timeout_s: float = field(default_factory=lambda: float(os.environ.get("SWARM_COMPANION_CONNECT_TIMEOUT_S",
                                                                                 "20")))
    autostart: bool = False  # start the mission without waiting for the GCS
    zenoh_connect: list[str] = field(default_factory=list)
    zenoh_listen: list[str] = field(default_factory=list)
    zenoh_tls: str | None = None  # the directory `fleet keys` wrote: this host presents the drones-A-B pair covering it
    # how long a tick waits for a lagging peer host's previous tick (wall s): below the simulator's lockstep
    # timeout (1 s), so a host gives up on an absent peer before the simulator gives up on its own drones
    peer_wait_s: float = 0.8
    fleet_wait_s: float = 0.0  # before the first tick, wait this long for every other host of the fleet
    log_every_s: float = 5.0
    record_dir: str | None = None  # companions/drone_<i>.jsonl: controller metrics at record_rate_hz (sim time)
    record_rate_hz: float = 10.0
    # before READY: how long to wait for the simulator's truth and a neighbour, and how many times to
    # retry the Zenoh link after that (see CompanionHost._check_links)
    link_check_s: float = field(default_factory=lambda: float(os.environ.get("SWARM_LINK_CHECK_S", "5")))
    link_retries: int = 1
    # no datagram from any hosted drone's endpoint for this long (wall s) and its UDP port refuses a
    # probe: the simulator is gone; silent that long with the port open (a simulator busy or stalled on
    # a loaded machine) only after sim_stall_s
    sim_loss_s: float = field(default_factory=lambda: float(os.environ.get("SWARM_SIM_LOSS_S", "1.5")))
    sim_stall_s: float = field(default_factory=lambda: float(os.environ.get("SWARM_SIM_STALL_S", "10")))
    wait_for_sim: bool = False  # on losing the simulator, keep waiting for it instead of exiting
    # the Zenoh path lost (the simulator silent on Zenoh while its MAVLink telemetry arrives) this long: exit
    bus_loss_s: float = field(default_factory=lambda: float(os.environ.get("SWARM_BUS_LOSS_S", "30")))
    status_fd: int | None = None  # the supervisor's status pipe (fleet/supervision.py): READY/FAILED per drone

    @property
    def host_id(self) -> int:
        return min(self.drone_ids)


class StartupFailed(RuntimeError):
    """Hosted drones that never heard what they need to fly (the simulator's truth, any neighbour)."""


class SimulatorLost(RuntimeError):
    """No hosted drone's endpoint sent anything for sim_loss_s (the simulator died or froze)."""


class BusLost(RuntimeError):
    """The host's Zenoh session did not come back within bus_loss_s."""


def _num(v: float) -> float | None:
    """A record value: 6 decimals, None for NaN/inf (JSON has no NaN). Python floats: 50 drones x 10 Hz."""
    v = float(v)
    return round(v, 6) if math.isfinite(v) else None


class HostedCompanion:
    """One drone's companion inside a host: its link, its agent (controller + decisions), its record."""

    def __init__(self, cfg: HostConfig, drone_id: int) -> None:
        self.cfg = cfg
        self.drone_id = drone_id
        self.link = VehicleLink(drone_id, cfg.host, cfg.base_port, cfg.signing_key)
        self._agent: Agent | None = None  # CompanionHost.start creates it (and the vehicle) before any tick
        self.vehicle: VehicleInfo | None = None
        self.answered_t_s = -1.0
        self.rx_wall_s = 0.0  # wall time this drone's endpoint last sent anything (simulator-loss check)
        self.stale = False  # the host was away: what the link holds is old until a datagram arrives again
        self.resync_wall_s = 0.0  # wall time of the host's last return (older heartbeats are stale)
        self.loss_t_s: float | None = None  # sim time of the last setpoint before the vehicle lost them
        self.ctrl_time_s: list[float] = []
        self.next_record_t_s = 0.0
        self.warned_no_truth = False
        self._record = None
        if cfg.record_dir:
            from pathlib import Path

            Path(cfg.record_dir).mkdir(parents=True, exist_ok=True)
            self._record = open(Path(cfg.record_dir) / f"drone_{drone_id}.jsonl", "a", buffering=1)

    @property
    def agent(self) -> Agent:
        """The drone's agent (controller + decisions); only the host's started state reads it."""
        assert self._agent is not None, f"drone {self.drone_id}: no agent before CompanionHost.start"
        return self._agent

    @property
    def controller(self) -> Controller:
        return self.agent.controller

    def log(self, msg: str) -> None:
        print(f"[companion {self.drone_id}] {msg}", flush=True)

    def observation(self, t_s: float) -> Observation:
        s = self.link.state
        return Observation(t_s=t_s, drone_id=self.drone_id, pos_ned_m=s.pos_ned_m.copy(),
                           vel_ned_mps=s.vel_ned_mps.copy(), quat_wxyz=s.quat_wxyz.copy(),
                           omega_body_radps=s.omega_body_radps.copy(), armed=s.armed,
                           mode="OFFBOARD" if s.offboard else "OTHER", sensors=self.link.sensors_at(t_s))

    def record_due(self, t: float) -> bool:
        return self._record is not None and t + 1e-9 >= self.next_record_t_s

    def write_record(self, t: float, sp: Setpoint | TrajectorySetpoint, metrics: dict[str, float]) -> None:
        """One record line (call when record_due); metrics: the controller's metrics() (computed by the
        host for all its recording drones at once, Controller.metrics_batch)."""
        self.next_record_t_s = t + 1.0 / self.cfg.record_rate_hz
        assert self._record is not None
        ctrl = self.controller
        rec = {"t_s": round(t, 4), "mission": self.agent.mission_active, "offboard": self.link.state.offboard,
               "ctrl_s": _num(self.ctrl_time_s[-1]) if self.ctrl_time_s else None,
               "metrics": {k: _num(v) for k, v in metrics.items()},
               "block": list(map(_num, np.asarray(ctrl.block(), dtype=float).ravel().tolist()))}
        if sp.accel_cmd_ned_mps2 is not None:
            rec["accel_cmd_ned_mps2"] = list(map(_num, np.ravel(sp.accel_cmd_ned_mps2).tolist()))
        try:
            self._record.write(json.dumps(rec, separators=(",", ":")) + "\n")
        except OSError as exc:  # disk full, run directory gone: say so once, keep flying
            self.log(f"ERROR: cannot write the record {self._record.name}: {exc}; recording stops here "
                     "(the lines written before stay readable), the drone keeps flying")
            self.close_record()

    def close_record(self) -> None:
        if self._record is not None:
            rec, self._record = self._record, None
            try:
                rec.close()
            except OSError:
                pass


class CompanionHost:
    """K hosted companions, one Zenoh session, one event loop. See the module docstring."""

    def __init__(self, cfg: HostConfig) -> None:
        if not cfg.drone_ids:
            raise ValueError("a host needs at least one drone")
        self.cfg = cfg
        self.status = StatusWriter(cfg.status_fd)
        self.stopped = False
        self.comps = [HostedCompanion(cfg, i) for i in sorted(cfg.drone_ids)]
        self.by_fd = {c.link.fileno(): c for c in self.comps}
        self._bus: HostBus | None = None
        self.detached_peers: dict[int, float] = {}
        self.peer_timeouts = 0
        self.bad_mission_commands = 0
        self._tick_t = -1.0  # sim time of this host's current control tick
        self._prev_tick_t = -1.0  # ... and of the one before it (what peers and truth must have reached)
        self._gather_since: float | None = None  # wall time the first drone of a tick became due
        self._truth_absent = False
        self.truth_timeouts = 0
        self._handled: dict[int, tuple[str, bool, str]] = {}  # drone -> (last command id, ok, reason)
        self._next_log = time.monotonic() + cfg.log_every_s
        self._log_rr = 0
        self.tick_wall_s: list[float] = []  # wall time of each control tick (wait, bus, controllers, answers)
        self.sim_lost = False  # the simulator went silent (exiting, or waiting for it: sim_lost_since)
        self._probe: Any = None  # connected UDP socket probing a silent simulator's port (_port_refused)
        self.sim_lost_since: float | None = None
        self._lost_t_s = -1.0  # latest sim time heard before the simulator went silent
        self._mission_cmd: MissionCommand | None = None  # the latest start command (answered to peers)
        self._mission_state = encode_mission_state(cfg.host_id, False, None)
        self._keepalive_sent = 0  # keep-alive setpoints sent during the current peer wait
        self._absent_peers: set[int] = set()  # peers logged as away at the simulator (until it waits for them)
        self._truth_behind: float | None = None  # a truth wait timed out for this send time: not waited for again
        self.away = AwayWatch()
        self.bus_watch = BusWatch(loss_s=cfg.bus_loss_s)
        self.returns: list[tuple[float, float]] = []  # (gap wall s, sim time of the first tick back)
        self._resyncing = False
        self._bus_error = ""  # the last failed reopen's error (for the give-up line)

    @property
    def bus(self) -> HostBus:
        """The host's bus; start() opens it before anything else reads it."""
        assert self._bus is not None, "CompanionHost.start has not opened the bus"
        return self._bus

    def log(self, msg: str) -> None:
        print(f"[host {self.cfg.host_id}] {msg}", flush=True)

    # ---- setup ---------------------------------------------------------------------------
    def _wait_all(self, pending: set[int], what: str, timeout_s: float, resend: Any, done: Any) -> None:
        """Poll every hosted link until done(comp) for all pending drones; resend(comp) every 0.25 s."""
        by_id = {c.drone_id: c for c in self.comps}
        deadline = time.monotonic() + timeout_s
        next_send = 0.0
        while pending:
            now = time.monotonic()
            if self.stopped:
                raise SystemExit(130)
            if now > deadline:
                c = by_id[min(pending)]
                more = f" (nor from drones {sorted(pending - {c.drone_id})})" if len(pending) > 1 else ""
                raise LinkTimeout(f"no {what} from drone {c.drone_id} on udp {c.link.address} after {timeout_s:g} s"
                                  f"{more} - is `sitl run` running with enough drones on that base port?")
            if now >= next_send:
                next_send = now + 0.25
                for i in pending:
                    resend(by_id[i])
            try:
                select.select(list(self.by_fd), [], [], 0.05)
            except (InterruptedError, ValueError):
                pass
            for i in list(pending):
                c = by_id[i]
                c.link.poll()
                if done(c):
                    pending.discard(i)

    def start(self) -> None:
        """Bring up every hosted link before any drone flies, then the bus and the controllers."""
        c0, cfg = self.comps, self.cfg
        hb = (mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, mavlink2.MAV_STATE_ACTIVE)
        self._wait_all({c.drone_id for c in c0}, "heartbeat", cfg.connect_timeout_s,
                       lambda c: c.link.mav.heartbeat_send(*hb), lambda c: c.link.state.heartbeat_wall_s > 0)
        for c in c0:
            for msg_id, rate in CONTROL_STREAMS.items():
                c.link.set_message_interval(msg_id, cfg.control_rate_hz if rate is None else rate)
            for msg_id in QUIET_STREAMS:
                c.link.set_message_interval(msg_id, QUIET_RATE_HZ)
            c.link.mav.command_long_send(c.link.sysid, 1, mavlink2.MAV_CMD_REQUEST_MESSAGE, 0,
                                         mavlink2.MAVLINK_MSG_ID_HOME_POSITION, 0, 0, 0, 0, 0, 0)

        def ask(c: HostedCompanion) -> None:
            for name in STARTUP_PARAMS:
                if name not in c.link.params:
                    c.link.mav.param_request_read_send(c.link.sysid, 1, name.encode(), -1)

        self._wait_all({c.drone_id for c in c0}, "startup parameters " + ", ".join(STARTUP_PARAMS),
                       cfg.connect_timeout_s, ask, lambda c: all(p in c.link.params for p in STARTUP_PARAMS))
        link = LinkParams.from_dict({"seed": cfg.seed, **cfg.link})
        tls = load_identity(cfg.zenoh_tls, companion_identity(cfg.zenoh_tls, cfg.drone_ids)) if cfg.zenoh_tls else None
        zcfg = zenoh_config(cfg.base_port, 1 + cfg.host_id, cfg.zenoh_connect, cfg.zenoh_listen, tls)
        self._bus = HostBus([c.drone_id for c in c0], cfg.n_drones, host_id=cfg.host_id, fleet=cfg.fleet, link=link,
                           zenoh_config=zcfg, log=self.log)
        links = {c.drone_id: c.link for c in c0}
        self.bus.drone_rejected = lambda i: {"companion_mavlink": {"parse_errors": links[i].rx_parse_errors}}
        self._missions = self.bus.control_queue(mission_key(cfg.fleet))
        self._ack_put = {c.drone_id: self.bus.publisher(ack_key(cfg.fleet, c.drone_id)) for c in c0}
        self._shared: dict[str, Any] = {}  # the hosted drones' Controller.shared (one swarm)
        for c in c0:
            p = c.link.params
            c.vehicle = VehicleInfo(mass_kg=p["VEH_MASS_KG"], max_thrust_N=p["THR_MAX_N"])
            ctrl = make_controller(cfg.controller, c.drone_id, cfg.n_drones, cfg.controller_params, c.vehicle,
                                   self._shared)
            c._agent = Agent(c.drone_id, ctrl, cfg.control_rate_hz, cfg.bus_rate_hz, float(p["COM_OF_STRM_T"]))
        if cfg.fleet_wait_s > 0 and not self.bus.wait_fleet(cfg.fleet_wait_s):
            self.log(f"WARNING: not every drone's host was heard within {cfg.fleet_wait_s:g} s: flying without "
                     "them (their first messages may reach some drones and not others)")
        # attach before READY: every drone's current state answered with a setpoint, so a GCS that
        # releases a held clock once the fleet is READY finds every companion in the lockstep barrier
        self._wait_all({c.drone_id for c in c0}, "LOCAL_POSITION_NED", cfg.connect_timeout_s,
                       lambda c: None, lambda c: c.link.state.t_s >= 0)
        self._tick(self._due())
        self._answer()
        self._check_links()
        active = self._query_mission()
        self.bus.queryable(host_mission_key(cfg.fleet, cfg.host_id), self._on_mission_query)
        now = time.monotonic()
        for c in c0:
            assert c.vehicle is not None  # set with the agent above
            c.rx_wall_s = now
            c.log(f"READY controller={cfg.controller} mass={c.vehicle.mass_kg:.3f}kg "
                  f"thr_max={c.vehicle.max_thrust_N:.2f}N link={c.link.address} host={cfg.host_id}")
            self.status.ready(c.drone_id)
            if cfg.autostart:
                c.agent.schedule_mission("autostart", None)
        if active is not None:
            self._rejoin(active)
        self.away.reset(time.monotonic())  # start-up's waits (links, peers, mission query) are no absence

    def _missing(self) -> dict[int, str]:
        """What each hosted drone still lacks to be READY ({} when none lacks anything):
        - the simulator's truth stream, when the radio needs it (finite range: without truth every
          neighbour message is dropped, dropped_no_truth);
        - any neighbour, when the drone is one of a whole fleet (`fleet up`: fleet_wait_s > 0; a lone
          `fleet companion` cannot know whether the other drones have companions), the fleet has
          other drones and its controller reads neighbours (`uses_neighbours`; hover without its
          separation layer does not). Heard = this host hosts another drone too (its own session
          delivers their states: no link to fail), or it hears a peer host of the fleet (the hello
          handshake: the same Zenoh link as the states; in a held clock no states flow after the
          first tick, and some controllers publish none before their mission: KCF), or a state
          message from another drone reached this host (before the radio emulation: range and
          loss may rightly drop all of them at first). So in practice the check bites on hosts
          of one drone (`--procs N`), the layout in which a drone once flew blind."""
        bus, cfg = self.bus, self.cfg
        no_truth = not math.isinf(bus.link.range_m) and bus.receiver.truth.latest_t_s is None
        peer_heard = len(self.comps) > 1 or any(drones for drones, _ in bus.peer_hello.values())
        out = {}
        for c in self.comps:
            lacks = ["ground truth from the simulator (the radio range needs it)"] if no_truth else []
            if (cfg.fleet_wait_s > 0 and cfg.n_drones > 1 and c.controller.uses_neighbours and not peer_heard
                    and not any(n for j, n in enumerate(bus.counters(c.drone_id).links["sent"]) if j != c.drone_id)):
                lacks.append("neighbour (no other drone's state, no peer host)")
            if lacks:
                out[c.drone_id] = " nor ".join(lacks)
        return out

    def _check_links(self) -> None:
        """Before READY: wait (link_check_s) until no hosted drone lacks truth or neighbours
        (`_missing`), retry the Zenoh link (link_retries times), then report the drones that still
        lack them as FAILED (StartupFailed) instead of letting them fly blind. Nothing is delivered
        meanwhile: the bus is drained at the first tick's sim time."""
        cfg, bus = self.cfg, self.bus
        attempts = 1 + max(0, cfg.link_retries)
        for k in range(attempts):
            deadline = time.monotonic() + cfg.link_check_s
            while True:
                bus.poll(self._tick_t)
                missing = self._missing()
                if not missing:
                    return
                if self.stopped:
                    raise SystemExit(130)
                if time.monotonic() > deadline:
                    break
                try:
                    select.select([*self.by_fd, bus.wake_fd], [], [], 0.05)
                except (InterruptedError, ValueError):
                    pass
                bus.drain_wake()
                for c in self.comps:
                    c.link.poll()  # keeps each link's heartbeat going
            if k + 1 < attempts:
                self.log(f"WARNING: drone(s) {sorted(missing)} heard no {missing[min(missing)]} over Zenoh within "
                         f"{cfg.link_check_s:g} s: retrying the Zenoh link")
                bus.reconnect()
                if cfg.fleet_wait_s > 0:
                    bus.wait_fleet(cfg.link_check_s)
        by_id = {c.drone_id: c for c in self.comps}
        for i, what in sorted(missing.items()):
            why = f"heard no {what} over Zenoh in {attempts} attempt(s) of {cfg.link_check_s:g} s; not flying blind"
            by_id[i].log(f"FAILED: {why}")
            self.status.failed(i, why)
        raise StartupFailed(f"drone(s) {sorted(missing)} heard no {missing[min(missing)]} over Zenoh")

    # ---- mission -------------------------------------------------------------------------
    def _handle_missions(self) -> None:
        while self._missions:
            payload = self._missions.popleft()
            try:
                cmd = decode_command(payload)
            except MissionError as exc:
                self.bad_mission_commands += 1
                self.bus.bad_input.note("mission", exc.reason, str(exc))  # rate-limited summary lines
                continue
            for c in self.comps:
                done = self._handled.get(c.drone_id)
                if done is not None and done[0] == cmd.id:  # the GCS re-publishes until acked: answer again
                    ok, reason = done[1], done[2]
                else:
                    ok, reason = self._start(c, cmd) if cmd.action == "start" else self._stop(c)
                    self._handled[c.drone_id] = (cmd.id, ok, reason)
                self._ack_put[c.drone_id](MissionAck(cmd.id, c.drone_id, ok, reason).encode())
            self._note_mission(cmd)

    # ---- the running mission, for a host that (re)starts mid-mission -----------------------
    def _note_mission(self, cmd: MissionCommand) -> None:
        """Keep the answer to peers' mission-state queries current (a start command and whether any
        hosted drone flies it or has it scheduled)."""
        if cmd.action == "start":
            self._mission_cmd = cmd
        active = self._mission_cmd is not None and any(c.agent.mission_active or c.agent.mission_pending
                                                       for c in self.comps)
        self._mission_state = encode_mission_state(self.cfg.host_id, active, self._mission_cmd)

    def _on_mission_query(self, query: Any) -> None:  # Zenoh thread: answer with the latest snapshot
        try:
            query.reply(host_mission_key(self.cfg.fleet, self.cfg.host_id), self._mission_state)
        except Exception:  # a query that went away
            pass

    def _query_mission(self) -> MissionCommand | None:
        """Before READY: the start command of the mission the fleet is flying (the one most peer hosts
        report active), else None. Bad answers are counted as bad mission input, never applied."""
        votes: dict[str, list] = {}
        try:
            replies = self.bus.session.get(host_mission_key(self.cfg.fleet, "*"), timeout=MISSION_QUERY_S)
            for r in replies:
                if r.ok is None:
                    continue
                try:
                    host, active, cmd = decode_mission_state(r.ok.payload.to_bytes())
                except MissionError as exc:
                    self.bus.bad_input.note("mission", exc.reason, f"mission state: {exc}")
                    continue
                if host != self.cfg.host_id and active and cmd is not None:
                    votes.setdefault(cmd.id, [cmd, 0])[1] += 1
        except Exception as exc:  # no answer is no running mission
            self.log(f"WARNING: could not ask the peer hosts for a running mission: {exc}")
        if not votes:
            return None
        return max(votes.values(), key=lambda v: v[1])[0]

    def _rejoin(self, cmd: MissionCommand) -> None:
        """Join the mission the fleet is flying (a restarted host): start it as if the command had just
        arrived (a scheduled start already passed starts at the next tick); a re-published copy of the
        same command is then answered, not started again."""
        self.log(f"the fleet is flying mission {cmd.mission or cmd.id!r} ({cmd.id}): rejoining it")
        for c in self.comps:
            ok, reason = self._start(c, cmd)
            self._handled[c.drone_id] = (cmd.id, ok, reason)
            if not ok:
                c.log(f"cannot rejoin mission {cmd.id}: {reason}")
        self._note_mission(cmd)

    def _start(self, c: HostedCompanion, cmd: Any) -> tuple[bool, str]:
        cfg = self.cfg
        if cmd.controller is not None and (cmd.controller != cfg.controller or cmd.params is not None):
            assert c.vehicle is not None  # a mission command is handled only after start()
            try:
                ctrl = make_controller(cmd.controller, c.drone_id, cfg.n_drones,
                                       cmd.params if cmd.params is not None else cfg.controller_params, c.vehicle,
                                       self._shared)
            except (ValueError, KeyError, TypeError) as exc:
                return False, f"controller {cmd.controller!r}: {exc}"
            c.agent.controller = ctrl
        if not c.link.state.armed:
            return False, "drone not armed"
        c.agent.schedule_mission(cmd.id, cmd.start_t_s)
        when = "now" if cmd.start_t_s is None else f"at t = {cmd.start_t_s:g} s"
        c.log(f"mission {cmd.id} accepted, starts {when}")
        return True, ""

    def _stop(self, c: HostedCompanion) -> tuple[bool, str]:
        if c._agent is not None:  # close() after a start-up that failed before the agents existed
            c._agent.stop_mission()
        if c.link.state.offboard:
            c.link.mav.command_long_send(c.link.sysid, 1, MAV_CMD_DO_SET_MODE, 0,
                                         mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, PX4_MAIN_AUTO, PX4_SUB_LOITER,
                                         0, 0, 0, 0)
        return True, ""

    # ---- loop ----------------------------------------------------------------------------
    def _due(self) -> list[HostedCompanion]:
        return [c for c in self.comps if c.link.state.t_s >= 0 and c.agent.tick_due(c.link.state.t_s)]

    def _tick(self, due: list[HostedCompanion]) -> None:
        bus = self.bus
        t = min(c.link.state.t_s for c in due)
        # every peer must have finished this host's previous tick (in lockstep: t - 20 ms); waiting
        # only for times this host has itself passed can never wait in a circle
        if t > self._tick_t + 1e-9:
            self._prev_tick_t, self._tick_t = self._tick_t, t
        prev = self._prev_tick_t
        self._keepalive_sent = 0
        # the first tick has no previous one to wait for (the hello handshake already saw every peer)
        detached_before = set(self.detached_peers)
        late = (bus.wait_peers(prev, self.cfg.peer_wait_s, self.detached_peers, self._keep_alive, REJOIN_S)
                if prev >= 0 else [])
        if late:
            self.peer_timeouts += len(late)
            self.log(f"peer host(s) {late} did not mark t = {prev:.2f} s within "
                     f"{self.cfg.peer_wait_s:g} s: not waited for until they mark a recent tick again")
        self._absent_peers &= {h for h in self._absent_peers if bus.host_absent(h)}
        absent = sorted(set(self.detached_peers) - detached_before - set(late) - self._absent_peers)
        if absent:  # logged once per absence (such a peer may be detached again at every tick until it rejoins)
            self._absent_peers.update(absent)
            self.log(f"peer host(s) {absent} are away at the simulator (its lockstep barrier does not wait for "
                     f"their drones) at t = {prev:.2f} s: not waited for until they mark a recent tick again")
        self._wait_truth(prev)
        bus.poll(t)
        self._handle_missions()
        obs = []
        for c in due:
            tc = c.link.state.t_s
            c.agent.begin_tick(tc)
            o = c.observation(tc)
            if c.agent.mission_due(tc):
                c.agent.start_mission(o)
                c.log(f"mission {c.agent.mission_id} started at t = {tc:.2f} s")
            obs.append(o)
        groups: dict[type[Controller], list[int]] = defaultdict(list)
        for k, c in enumerate(due):
            groups[type(c.controller)].append(k)
        sps: list[Setpoint | TrajectorySetpoint | None] = [None] * len(due)
        for cls, ks in groups.items():
            w0 = time.perf_counter()
            out = step_group(cls, [due[k].controller for k in ks], [obs[k] for k in ks],
                             bus.neighbour_lists([due[k].drone_id for k in ks], [obs[k].t_s for k in ks]))
            dt = (time.perf_counter() - w0) / len(ks)
            for k, sp_k in zip(ks, out, strict=True):
                sps[k] = sp_k
                due[k].ctrl_time_s.append(dt)
        for c, o, sp in zip(due, obs, sps, strict=True):
            assert sp is not None  # step_group returned one setpoint per controller (strict zip)
            del c.ctrl_time_s[:-1000]
            c.agent.accept(o.t_s, sp)
        recording: dict[type[Controller], list[int]] = defaultdict(list)
        for k, c in enumerate(due):
            if c.record_due(obs[k].t_s):
                recording[type(c.controller)].append(k)
        for cls, ks in recording.items():
            for k, m in zip(ks, cls.metrics_batch([due[k].controller for k in ks]), strict=True):
                due[k].write_record(obs[k].t_s, cast("Setpoint | TrajectorySetpoint", sps[k]), m)
        for c, o in zip(due, obs, strict=True):
            if c.agent.publish_due(o.t_s):
                try:
                    bus.publish(c.drone_id, o.t_s, o.pos_ned_m, o.vel_ned_mps, c.controller.block(),
                                c.link.state.bus_status)
                except ValueError:
                    pass  # a non-finite local state is not put on the air
        bus.publish_tick(t)

    def _keep_alive(self, left_s: float) -> None:
        """While a tick waits for a lagging peer host (up to peer_wait_s): every KEEPALIVE_S of wall time
        re-send each hosted drone's last setpoint with its last answer's stamp. A stopped or stalled peer
        then no longer trips the offboard-loss failsafe (COM_OF_LOSS_T, 0.5 s) of this host's drones
        in a real-time run (it did: one SIGSTOPped host put the whole fleet in HOLD); in lockstep the
        same stamp answers no new tick, so the barrier and the results are unchanged."""
        self._beat()
        waited = self.cfg.peer_wait_s - left_s
        if waited < KEEPALIVE_S * (1 + self._keepalive_sent):
            return
        self._keepalive_sent += 1
        for c in self.comps:
            cmd = c._agent.last_command if c._agent is not None else None
            if cmd is not None and c.answered_t_s >= 0:
                c.link.send_command(c.answered_t_s, cmd)

    def _wait_truth(self, t_send_s: float) -> None:
        """Range decisions need the truth at the send time of what is delivered now (at most the
        previous tick): wait for it (infinite range needs none). A simulator that publishes no truth
        (`sitl run --no-truth`) is waited for once, then the radio drops what needs it (counted). A
        wait that timed out is not repeated until the truth has caught up with that send time (a
        host cut off from the truth must not spend the timeout at every tick)."""
        bus = self.bus
        if t_send_s < 0 or math.isinf(bus.link.range_m) or self._truth_absent:
            return
        latest = bus.receiver.truth.latest_t_s
        if self._truth_behind is not None:
            if latest is None or latest < self._truth_behind - 1e-9:
                return
            self._truth_behind = None
            self.log(f"ground truth from the simulator arrives again (t = {latest:.2f} s)")
        first = latest is None
        if bus.wait_truth(t_send_s, 2.0 if first else self.cfg.peer_wait_s, self._beat):
            return
        self.truth_timeouts += 1
        if first:
            self._truth_absent = True
            self.log("WARNING: no ground truth from the simulator over Zenoh: not waiting for it (the radio "
                     "emulation drops every message it needs truth for, counted as dropped_no_truth)")
        else:
            self._truth_behind = t_send_s
            self.log(f"no ground truth for t = {t_send_s:.2f} s within {self.cfg.peer_wait_s:g} s: not waiting for "
                     "it until it arrives again (messages it is needed for are dropped, dropped_no_truth)")

    def _answer(self) -> None:
        for c in self.comps:
            s, a = c.link.state, c._agent
            if s.t_s <= c.answered_t_s or a is None or a.last_command is None or a.tick_due(s.t_s):
                continue  # nothing new, or its tick is still gathering: answer with that tick's setpoint
            if s.offboard:
                c.loss_t_s = None
            elif c.loss_t_s is None and s.t_s - c.answered_t_s > c.link.params["COM_OF_LOSS_T"]:
                c.loss_t_s = c.answered_t_s  # the vehicle has had no setpoint since: its failsafe runs
            c.answered_t_s = s.t_s
            if a.offboard_request_due(s.t_s, s.armed, s.offboard, self._holding(c)):
                c.link.mav.command_long_send(c.link.sysid, 1, MAV_CMD_DO_SET_MODE, 0,
                                             mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, PX4_MAIN_OFFBOARD, 0,
                                             0, 0, 0, 0)
            cmd = a.last_command
            if cmd.kind == "att":  # the attitude fast path: no extra call
                c.link.send_attitude_target(s.t_s, cmd.q_wxyz, cmd.thrust_01, cmd.rates_body_radps, cmd.type_mask)
            else:
                c.link.send_position_target(s.t_s, cmd)

    def _holding(self, c: HostedCompanion) -> bool:
        """The drone holds (AUTO.LOITER, as a heartbeat heard since the host's last return says) and, if
        it lost its setpoints, not for so long that the offboard-loss failsafe has moved it on to LAND
        (COM_OF_LOSS_T + COM_OBL_HOLD_T of sim time, less a margin for a heartbeat not yet heard)."""
        s, p = c.link.state, c.link.params
        if s.heartbeat_wall_s <= c.resync_wall_s or not (s.main_mode == PX4_MAIN_AUTO and s.sub_mode == PX4_SUB_LOITER):
            return False
        return c.loss_t_s is None or s.t_s - c.loss_t_s < p["COM_OF_LOSS_T"] + p["COM_OBL_HOLD_T"] - HOLD_MARGIN_S

    def _beat(self) -> None:
        """The loop ran just now; raises HostWasAway when it had not for AwayWatch.gap_s."""
        gap = self.away.beat(time.monotonic())
        if gap is not None:
            raise HostWasAway(gap)

    def _returned(self, gap_s: float) -> None:
        """Back from an absence of gap_s (wall): drain what queued, wait for the simulator's current
        tick, reopen the Zenoh session when its far side may have expired it."""
        reopen = gap_s >= REOPEN_AFTER_GAP_S
        self.log(f"was away for {gap_s:.1f} s (stopped or starved) at t = {self._tick_t:.2f} s: adopting the "
                 "simulator's current tick" + ("; reopening the Zenoh session" if reopen else ""))
        self._resync()
        if reopen:
            self._reopen_bus()
        if self.bus.sim_heard_wall is not None:  # silence while this process did not run is no lost bus
            self.bus.sim_heard_wall = time.monotonic()
        self.returns.append((gap_s, -1.0))

    def _resync(self) -> None:
        """Drain every hosted link; tick again only on datagrams that arrive after this. The simulator's
        silence is judged afresh from here (a host that did not run cannot tell how quiet it was)."""
        for c in self.comps:
            c.link.poll()
            c.stale = c.link.state.t_s >= 0
            c.rx_wall_s = c.resync_wall_s = time.monotonic()  # after the drain: what it read is older
        self._gather_since = None
        self._resyncing = any(c.stale for c in self.comps)

    def _reopen_bus(self) -> bool:
        try:
            self.bus.reconnect()
        except Exception as exc:  # zenoh's own error types: a client whose router is down
            self._bus_error = zenoh_error_text(exc)
            ok = False
        else:
            self._bus_error = ""
            ok = True
        self.away.reset(time.monotonic())  # an open that waits for its router is not an absence
        return ok

    def _check_bus(self, now: float) -> None:
        """The Zenoh path's liveness (fleet/presence.py BusWatch): stop answering while it is down,
        reopen the session, resume on the simulator's current tick once it is heard again, give up
        after bus_loss_s."""
        if self.sim_lost_since is not None:
            return
        if self.bus_watch.lost:  # no ticks run meanwhile: take the truth in here, to hear the simulator again
            self.bus.drain_truth()
        ev = self.bus_watch.check(now, self.bus.sim_heard_wall, max(c.rx_wall_s for c in self.comps))
        if ev is None:
            return
        if ev.kind == "lost":
            self.log(f"lost the Zenoh bus at t = {self._tick_t:.2f} s: nothing from the simulator for "
                     f"{ev.silent_s:.1f} s while its MAVLink telemetry arrives; not answering until it is back "
                     f"(the drones fail safe), giving up after {self.bus_watch.loss_s:g} s")
        elif ev.kind == "reopen":
            self.log("reopening the Zenoh session" if self._reopen_bus() else
                     f"cannot reopen the Zenoh session yet: {self._bus_error}")
        elif ev.kind == "back":
            self.log(f"the Zenoh bus is back after {ev.silent_s:.1f} s: adopting the simulator's current tick")
            self._resync()
        else:
            why = f"; the last reopen failed: {self._bus_error}" if self._bus_error else ""
            msg = (f"lost the Zenoh bus for {ev.silent_s:.0f} s (nothing from the simulator, its MAVLink telemetry "
                   f"still arriving){why}; exiting (code {EXIT_BUS_LOST}) rather than fly blind")
            self.log(msg)
            raise BusLost(msg)

    def _gathering(self, due: list[HostedCompanion]) -> bool:
        """True while a tick should wait for the rest of its drones' telemetry (up to GATHER_S of wall
        time): the simulator sends a tick's telemetry for all drones at once, so one batch per tick is
        the rule, and the tick mark is put only when every hosted drone has run the tick."""
        live = sum(1 for c in self.comps if c.link.state.t_s >= 0)
        if len(due) >= live:
            self._gather_since = None
            return False
        now = time.monotonic()
        if self._gather_since is None:
            self._gather_since = now
        if now - self._gather_since < GATHER_S:
            return True
        self._gather_since = None
        return False

    def step(self, timeout_s: float = 0.5) -> None:
        """One pass of the event loop: wait for a datagram or a control sample, then do what is due."""
        fds = [*self.by_fd, self.bus.wake_fd]
        if self._gather_since is not None:
            timeout_s = max(0.0, min(timeout_s, self._gather_since + GATHER_S - time.monotonic()))
        if self.sim_lost_since is None:  # wake when the simulator-loss deadline passes
            left = max(c.rx_wall_s for c in self.comps) + self.cfg.sim_loss_s - time.monotonic()
            timeout_s = max(0.0, min(timeout_s, left + 0.005 if left > 0 else 0.1))  # then probe at 10 Hz
        try:
            readable, _, _ = select.select(fds, [], [], timeout_s)
        except (InterruptedError, ValueError):
            readable = []
        self.bus.drain_wake()
        now = time.monotonic()
        gap = self.away.beat(now)
        if gap is not None:
            self._returned(gap)
        for fd in readable:
            c = self.by_fd.get(fd)
            if c is not None and c.link.poll():
                c.rx_wall_s = now
                c.stale = False
        self._check_simulator(now)
        self._check_bus(now)
        self._handle_missions()
        if self._resyncing and not any(c.stale for c in self.comps):
            self._resyncing = False
            t_back = max(c.link.state.t_s for c in self.comps)
            if self.returns and self.returns[-1][1] < 0:
                self.returns[-1] = (self.returns[-1][0], t_back)
            self.log(f"back with the fleet at t = {t_back:.2f} s (the simulator's tick; the last one before was "
                     f"t = {self._tick_t:.2f} s)")
        if not (self._resyncing or self.bus_watch.lost):
            try:
                self._tick_and_answer()
            except HostWasAway as exc:  # stopped inside a tick's waits: that tick is stale, drop it
                self._returned(exc.gap_s)
        self.bus.service()
        now = time.monotonic()
        if now >= self._next_log:  # one drone's status line per pass: every drone every log_every_s, no burst
            self._next_log = now + self.cfg.log_every_s / len(self.comps)
            self._log_status(self.comps[self._log_rr % len(self.comps)])
            self._log_rr += 1

    def _tick_and_answer(self) -> None:
        due = self._due()
        if due and self._gathering(due):
            due = []
        if due:
            w0 = time.perf_counter()
            self._tick(due)
            self._answer()
            self.tick_wall_s.append(time.perf_counter() - w0)
            del self.tick_wall_s[:-2000]
        else:
            self._answer()

    def _check_simulator(self, now: float) -> None:
        """The simulator is lost when no hosted drone's endpoint sent anything for sim_loss_s: log it
        once naming the drones, then exit (SimulatorLost) or, with wait_for_sim, keep waiting; a
        simulator that comes back with its clock restarted cannot be followed (exit too)."""
        cfg = self.cfg
        quiet = now - max(c.rx_wall_s for c in self.comps)
        t_now = max(c.link.state.t_s for c in self.comps)
        if self.sim_lost_since is not None:
            if quiet >= cfg.sim_loss_s:
                return
            self.log(f"the simulator is back after {now - self.sim_lost_since:.1f} s without telemetry")
            self.sim_lost, self.sim_lost_since = False, None
            if t_now < self._lost_t_s - 1e-6:
                self.sim_lost = True
                msg = (f"the simulator restarted (sim time {self._lost_t_s:.2f} -> {t_now:.2f} s): this host "
                       f"cannot follow a new clock; exiting (code {EXIT_SIM_LOST}), start the fleet again")
                self.log(msg)
                raise SimulatorLost(msg)
            return
        if quiet < cfg.sim_loss_s:
            self._close_probe()
            return
        refused = self._port_refused()
        if not refused and quiet < cfg.sim_stall_s:
            return  # silent but its port is open: a busy simulator, not (yet) a lost one
        self.sim_lost, self._lost_t_s = True, t_now
        self._close_probe()
        what = (f"lost the simulator: no telemetry from {id_ranges([c.drone_id for c in self.comps])} "
                f"for {quiet:.1f} s" + (" and its port refuses" if refused else " (its port is open: frozen?)"))
        if cfg.wait_for_sim:
            self.sim_lost_since = now - quiet
            self.log(f"{what}; waiting for it (--wait-for-sim)")
            return
        self.log(f"{what}; exiting (code {EXIT_SIM_LOST})")
        raise SimulatorLost(what)

    def _port_refused(self) -> bool:
        """Probe the first hosted drone's endpoint with an empty datagram from a connected UDP socket
        (the endpoint ignores it; a closed port answers ICMP unreachable, which only a connected socket
        reports): True once the port refused."""
        import socket

        if self._probe is None:
            host, port = self.comps[0].link.address.rsplit(":", 1)
            self._probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self._probe.setblocking(False)
            try:
                self._probe.connect((host, int(port)))
            except OSError:
                return False
        try:
            self._probe.send(b"")
            self._probe.recv(1)
        except ConnectionRefusedError:
            return True
        except OSError:
            pass
        return False

    def _close_probe(self) -> None:
        if self._probe is not None:
            self._probe.close()
            self._probe = None

    def _log_status(self, c: HostedCompanion) -> None:
        cnt = self.bus.counters(c.drone_id)
        s = c.link.state
        if cnt.truth_received == 0 and c.agent.ticks > 250 and not c.warned_no_truth:  # ~5 s of ticks
            c.warned_no_truth = True
            c.log("WARNING: no ground truth from the simulator over Zenoh yet: the radio emulation drops "
                  "every neighbour message (dropped_no_truth) until it arrives")
        c.log(json.dumps({"t_s": round(s.t_s, 2), "ticks": c.agent.ticks, "late": c.agent.late_ticks,
                          "neighbours": len(self.bus.neighbours(c.drone_id, s.t_s)),
                          "truth_received": cnt.truth_received, "offboard": s.offboard,
                          "ctrl_ms_p50": round(1e3 * float(np.median(c.ctrl_time_s or [0])), 3),
                          **{k: round(v, 3) for k, v in c.controller.metrics().items()}}))
        if c is self.comps[-1]:
            ticks = np.asarray(self.tick_wall_s or [0.0])
            self.log(json.dumps({"tick_ms_p50": round(1e3 * float(np.median(ticks)), 2),
                                 "tick_ms_p99": round(1e3 * float(np.percentile(ticks, 99)), 2),
                                 "peer_timeouts": self.peer_timeouts, "truth_timeouts": self.truth_timeouts,
                                 "bad_mission_commands": self.bad_mission_commands,
                                 "bad_tick_marks": self.bus.bad_ticks}))

    def run(self) -> None:
        with quiet_gc():  # the per-tick objects die by reference counting; no gen-2 pauses mid-flight
            while not self.stopped:
                self.step()

    def close(self) -> None:
        """Leave every hosted drone safe: out of OFFBOARD into HOLD (the autopilot would fail safe anyway)."""
        # (no simulator: nobody to answer a mode change; leave at once)
        pending = set() if self.sim_lost else {c.drone_id for c in self.comps
                                               if c.link.state.offboard and c.link.state.armed}
        deadline = time.monotonic() + 1.0
        for c in self.comps:
            if c.drone_id in pending:
                c.link.acks.pop(MAV_CMD_DO_SET_MODE, None)
                self._stop(c)
        while pending and time.monotonic() < deadline:
            try:
                select.select(list(self.by_fd), [], [], 0.05)
            except (InterruptedError, ValueError):
                pass
            for c in self.comps:
                c.link.poll()
                if MAV_CMD_DO_SET_MODE in c.link.acks:
                    pending.discard(c.drone_id)
        if self._bus is not None:
            self._bus.close()
        for c in self.comps:
            c.link.close()
            c.close_record()


def set_parent_death_signal(sig: int = signal.SIGTERM) -> None:
    """Linux: deliver sig to this process when its parent (the `fleet up` supervisor) dies."""
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, int(sig), 0, 0, 0)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def run_host(cfg: HostConfig, parent_pid: int | None = None) -> int:
    """Run a host until SIGTERM/SIGINT; exit code 3 when a drone never answered at start-up, 4 when
    one never heard the simulator's truth or any neighbour over Zenoh (`CompanionHost._check_links`),
    EXIT_SIM_LOST (5) when the simulator went silent in flight (`CompanionHost._check_simulator`)."""
    host = CompanionHost(cfg)
    phase = {"running": False}

    def on_signal(signum, frame):
        host.stopped = True
        if not phase["running"]:  # still waiting for the drones (connect, startup params): leave now
            raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    if parent_pid is not None:
        if not os.environ.get("SWARM_TEST_NO_PDEATHSIG"):  # tests: a host that outlives its supervisor
            set_parent_death_signal()
        if os.getppid() != parent_pid:  # the supervisor died before prctl took effect
            return 1
    try:
        host.start()
        phase["running"] = True
        host.run()
    except LinkTimeout as exc:
        print(f"fleet host {cfg.host_id}: error: {exc}", file=sys.stderr, flush=True)
        return 3
    except StartupFailed as exc:
        print(f"fleet host {cfg.host_id}: error: {exc}", file=sys.stderr, flush=True)
        return 4
    except SimulatorLost:
        return EXIT_SIM_LOST  # the log line said why; close() below closes the records
    except BusLost:
        return EXIT_BUS_LOST
    finally:
        host.close()
    return 0
