"""In-process batch runner: the simulator core and the same controller objects, no sockets.

What one SITL companion does per control tick (fleet/companion.py), reproduced for all drones:

- telemetry: each control tick the drone's own state goes through the SITL sensor model
  (simulator/sensors/noise.py `SensorModel`, SENS_* stds from each drone's parameters, seeded like
  the MAVLink endpoint) and is rounded to float32 like the LOCAL_POSITION_NED / ATTITUDE_QUATERNION
  fields on the wire; world sensors come from `sim.sensors()` every 0.1 s of sim time (the SITL
  runner's cadence) and are offered while no older than 0.25 s (the companion's `sensors_at`);
- companion logic: one `fleet.agent.Agent` per drone, the same object the companion host uses:
  setpoint validation and clipping (`Agent.accept`, vectorised by `CommandTable.accept` with the
  same results), the bus publish schedule (`Agent.publish_due`, 20 Hz like the companion
  default), the mission-start hook (`Agent.start_mission` -> `on_mission_start`) and PX4's
  OFFBOARD entry rule (`Agent.offboard_request_due`: setpoints streamed for COM_OF_STRM_T, retry
  every MODE_RETRY_S);
- bus: one `HostReceiver` for all drones (the companion host's radio emulation for many
  receivers, decisions and counters identical to one `BusReceiver` per drone), fed each
  published `encode_state` payload once and `encode_truth` snapshots every 20 ms (the
  simulator's truth period); delivery is decided for all (message, receiver) pairs at once;
- setpoints: `controller.update(obs, neighbours)` (batched per class, `update_batch`) on the
  sim-time control grid; every drone's latest valid command is applied at the tick's sim time
  through `autopilot.set_attitude_targets` (as in lockstep SITL, where the companion keeps
  streaming its latest valid command);
- mission: landed drones arm and take off (AUTO), setpoints stream from the start, and once
  every drone holds, the mission starts at that control tick (`on_mission_start` with the tick's
  observation) and each drone asks for OFFBOARD by the Agent's rule.

Differences from SITL (by design, see `run_batch`): all drones tick in lockstep with no transport
delay between the setpoint and the autopilot; a bus message published at tick t is seen by
neighbours from the next tick on (in SITL it depends on process timing); the sensor RNG streams
are not bit-identical to the endpoint's (the endpoint draws for other messages too).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fleet.agent import Agent, CommandTable, next_tick_after
from fleet.bus.host_receiver import HostReceiver
from fleet.bus.link_emulation import LinkParams
from fleet.bus.receiver import BusCounters
from fleet.controllers import make_controller
from fleet.controllers.base import Controller, Observation, ObservationBatch, VehicleInfo, step_group
from fleet.gc_quiet import quiet_gc
from fleet.scenario import (
    OVERRIDE_SECTIONS,
    Scenario,
    load_scenario,
    parse_scenario,
    with_overrides,
    write_scenario_record,
)
from simulator.autopilot.modes import FlightMode
from simulator.sensors.noise import STD_DEFAULTS, STD_NAMES, SensorModel, Truth
from simulator.sim import Simulation
from swarm_wire.codec import encode_state, encode_states, sender_status
from swarm_wire.truth import encode_truth

OFFBOARD_DEADLINE_S = 10.0  # sim seconds after the mission start for every drone to be in OFFBOARD
SENSOR_PERIOD_S = 0.1  # SITL runner: world sensors every 0.1 s of sim time
SENSOR_MAX_AGE_S = 0.25  # companion: sensors_at max_age_s
TRUTH_PERIOD_S = 0.02  # SITL runner: truth snapshot period
BUS_RATE_HZ = 20.0  # companion default bus publish rate
TAKEOFF_TIMEOUT_S = 120.0
DEFAULT_TAKEOFF_ALT_M = 10.0
_EPS = 1e-6


class BatchError(RuntimeError):
    """The batch run could not reach its mission phase (takeoff or OFFBOARD refused)."""


# ---- scenario helpers --------------------------------------------------------------------------

def _as_scenario(src: Scenario | Mapping[str, Any] | str | Path) -> Scenario:
    if isinstance(src, Scenario):
        return src
    if isinstance(src, Mapping):
        return parse_scenario(src)
    return load_scenario(src)


RUNNER_DEFAULTS: dict[str, float] = {
    "physics_hz": 500.0,
    "bus_rate_hz": BUS_RATE_HZ,
    "truth_period_s": TRUTH_PERIOD_S,
    "sensor_period_s": SENSOR_PERIOD_S,
    "takeoff_timeout_s": TAKEOFF_TIMEOUT_S,
    "bus_mode": 0.0,  # 0 = auto: emulate the radio only if some controller reads neighbours; 1 = always
}


def apply_overrides(sc: Scenario, overrides: Mapping[str, Any] | None) -> tuple[Scenario, dict[str, float]]:
    """Dotted overrides: fleet.X, world.X, controller.params.X, autopilot.NAME (validated like the
    file: fleet.scenario.with_overrides), or a runner key.

    Runner keys (RUNNER_DEFAULTS): physics_hz, bus_rate_hz, truth_period_s, sensor_period_s,
    takeoff_timeout_s, bus_mode (0 auto, 1 always emulate the radio). Returns the new scenario and
    the runner settings.
    """
    runner = dict(RUNNER_DEFAULTS)
    scenario_keys: dict[str, Any] = {}
    for key, val in (overrides or {}).items():
        if key in runner:
            runner[key] = float(val)
        elif key.startswith(OVERRIDE_SECTIONS):
            scenario_keys[key] = val
        else:
            raise KeyError(f"override {key!r}: use fleet.*, world.*, controller.params.*, autopilot.* or "
                           f"one of {', '.join(RUNNER_DEFAULTS)}")
    return with_overrides(sc, scenario_keys), runner


def link_params(sc: Scenario, seed: int) -> LinkParams:
    """The radio parameters the companion CLI derives from a scenario's [fleet] section."""
    return LinkParams.from_dict({"seed": seed, "range_m": sc.fleet.range_m, "p_loss": sc.fleet.dropout,
                                 "latency_s": sc.fleet.latency_ms / 1000.0, "jitter_s": sc.fleet.jitter_ms / 1000.0})


# ---- result ------------------------------------------------------------------------------------


@dataclass
class BatchResult:
    """Time series and summary of one batch run. Times are sim seconds; NED metres."""

    scenario: str
    n_drones: int
    seed: int
    duration_s: float
    mission_start_t_s: float
    times: np.ndarray  # (k,)
    pos: np.ndarray  # (k, n, 3) true positions
    vel: np.ndarray  # (k, n, 3) true velocities
    ctrl_metrics: dict[str, np.ndarray]  # name -> (k, n), NaN where a drone did not report it
    world_truth: dict[str, np.ndarray]  # name -> (k, ...) stacked world.truth() entries
    sim_metrics: dict[str, Any]
    bus: dict[str, Any]
    wall_time_s: float
    real_time_factor: float
    ticks: int = 0
    rejected_setpoints: int = 0
    extra: dict[str, Any] = field(default_factory=dict)
    scenario_flown: Scenario | None = None  # with the run's overrides (save writes it with n, seed, duration)

    @property
    def delivery_ratio(self) -> float | None:
        sent = self.bus["totals"].get("sent", 0)
        return None if sent == 0 else self.bus["totals"]["delivered"] / sent

    def to_metrics(self) -> dict[str, Any]:
        """Summary figures (JSON-ready)."""
        dr = self.delivery_ratio
        return {
            "scenario": self.scenario,
            "n_drones": self.n_drones,
            "seed": self.seed,
            "duration_s": self.duration_s,
            "collisions": self.sim_metrics["collisions"],
            "crashed": self.sim_metrics["crashed"],
            "min_distance_m": self.sim_metrics["min_distance_m"],
            "wall_time_s": round(self.wall_time_s, 3),
            "real_time_factor": round(self.real_time_factor, 3),
            "delivery_ratio": None if dr is None else round(dr, 4),
            "bus": self.bus["totals"],
            "ticks": self.ticks,
            "rejected_setpoints": self.rejected_setpoints,
            "world": self.sim_metrics.get("world", {}),
        }

    def save(self, run_dir: str | Path) -> Path:
        """Write metrics.json and series.npz (times, pos, vel, ctrl_*, truth_*) into run_dir."""
        d = Path(run_dir)
        d.mkdir(parents=True, exist_ok=True)
        m = self.to_metrics()
        m["collision_events"] = self.sim_metrics.get("collision_events", [])
        m["world_kind"] = self.sim_metrics.get("world_kind")  # the recorded world kind (gcs report's mission kind)
        (d / "metrics.json").write_text(json.dumps(m, indent=2, default=json_default) + "\n", encoding="utf-8")
        arrays: dict[str, np.ndarray] = {"times": self.times, "pos": self.pos, "vel": self.vel}
        arrays.update({f"ctrl_{k}": v for k, v in self.ctrl_metrics.items()})
        arrays.update({f"truth_{k}": v for k, v in self.world_truth.items()})
        np.savez_compressed(d / "series.npz", **arrays)  # type: ignore[arg-type]  # stub's allow_pickle
        if self.scenario_flown is not None:
            write_scenario_record(d, with_overrides(self.scenario_flown, {
                "fleet.n_drones": self.n_drones, "fleet.seed": self.seed, "fleet.duration_s": self.duration_s}))
        return d


def json_default(o: Any) -> Any:
    """`json.dumps(default=...)` for result files: numpy scalars and arrays as Python, anything else as str."""
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


# ---- runner ------------------------------------------------------------------------------------


class BatchRunner:
    """Steps one Simulation with n agents (controllers) and one multi-receiver bus. `run_batch` is the usual entry."""

    def __init__(self, sc: Scenario, n: int, seed: int, runner: Mapping[str, float], takeoff_alt_m: float,
                 record_every_s: float) -> None:
        from simulator.mavlink import PARAM_DEFS
        from simulator.worlds.registry import make_world, wind_config

        self.sc = sc
        self.n = n
        self.seed = seed
        self.takeoff_alt_m = takeoff_alt_m
        world_cfg = dict(sc.world.params)
        world = make_world(world_cfg, n, seed, sc.source)
        self.sim = Simulation(n, world, dt_s=1.0 / runner["physics_hz"], seed=seed, extra_param_defs=PARAM_DEFS,
                              wind=wind_config(world_cfg))
        ap = self.sim.autopilot
        for i in range(n):
            for name, val in sc.autopilot.items():
                ap.set_param(i, name, val)
        self.std = np.array([[max(0.0, float(ap.params[i].get(nm, d))) for nm, d in zip(STD_NAMES, STD_DEFAULTS,
                                                                                        strict=True)]
                             for i in range(n)])
        self.model = SensorModel(n, seed)  # the endpoint's seeding
        self.rows = np.arange(n)
        params = {k: v for k, v in sc.controller.params.items() if v is not None}
        self.controllers: list[Controller] = []
        shared: dict[str, Any] = {}  # one swarm: what its controllers compute identically (Controller.shared)
        for i in range(n):
            veh = VehicleInfo(mass_kg=float(ap.params[i]["VEH_MASS_KG"]), max_thrust_N=float(ap.params[i]["THR_MAX_N"]))
            self.controllers.append(make_controller(sc.controller.name, i, n, params, veh, shared))
        self.link = link_params(sc, seed)
        # controllers of one class are stepped together (Controller.update_batch), in drone order
        groups: dict[type[Controller], list[int]] = {}
        for i, c in enumerate(self.controllers):
            groups.setdefault(type(c), []).append(i)
        self.groups = [(cls, idx, [self.controllers[i] for i in idx]) for cls, idx in groups.items()]
        # bus_mode auto: a run whose controllers never read neighbours (hover with separation off) skips the radio
        # emulation (no receivers, publish, delivery, truth); trajectories are the same, the bus
        # counters are 0 and bus["emulated"] is False
        self.bus_active = bool(runner.get("bus_mode", 0.0)) or any(c.uses_neighbours for c in self.controllers)
        self.rx = HostReceiver(range(n), n, "batch", self.link) if self.bus_active else None
        self.bus_counters: list[BusCounters] = [self.rx.counters(i) for i in range(n)] if self.rx else []
        self.need_truth = math.isfinite(self.link.range_m) and self.bus_active
        self._no_nbs: list[list[Any]] = [[] for _ in range(n)]
        self.period_s = 1.0 / sc.fleet.rate_hz
        self.agents = [Agent(i, c, sc.fleet.rate_hz, runner["bus_rate_hz"], float(ap.params[i]["COM_OF_STRM_T"]))
                       for i, c in enumerate(self.controllers)]
        self.commands = CommandTable(self.agents)
        self._mission_pending = False
        self._mission_active = False
        self.truth_period_s = runner["truth_period_s"]
        self.sensor_period_s = runner["sensor_period_s"]
        self.takeoff_timeout_s = runner["takeoff_timeout_s"]
        self.record_every_s = record_every_s
        self._next_tick = 0.0
        self._seq = np.zeros(n, dtype=np.int64)
        self._next_truth = 0.0
        self._next_sensor = 0.0
        self._sensors: dict[str, dict[int, np.ndarray]] = {}
        self._sensor_t: dict[str, float] = {}
        self.ticks = 0
        self.setpoints_sent = 0
        self.recording = False
        self._next_rec = 0.0
        self.rec_t: list[float] = []
        self.rec_pos: list[np.ndarray] = []
        self.rec_vel: list[np.ndarray] = []
        self.rec_ctrl: list[list[dict[str, float]]] = []
        self.rec_truth: list[dict[str, Any]] = []

    # -- per-tick pieces ---------------------------------------------------------------------
    def _telemetry(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Noisy own state of every drone (SITL sensor model, float32 like the MAVLink fields)."""
        ph = self.sim.physics
        truth = Truth(ph.pos_ned_m, ph.vel_ned_mps, ph.quat_wxyz, ph.omega_body_radps, ph.specific_force_body_mps2)
        me = self.model.measure(self.rows, truth, self.std)
        f32 = np.float32
        return (me.pos_ned_m.astype(f32).astype(float), me.vel_ned_mps.astype(f32).astype(float),
                me.quat_wxyz.astype(f32).astype(float), me.omega_body_radps.astype(f32).astype(float))

    def _sensors_for(self, i: int, t: float) -> dict[str, np.ndarray]:
        """Drone i's world sensor readings no older than SENSOR_MAX_AGE_S (the companion's
        `sensors_at`): the same read-only arrays on every tick until the next reading, as there."""
        out: dict[str, np.ndarray] = {}
        for kind, per in self._sensors.items():
            if i in per and t - self._sensor_t[kind] <= SENSOR_MAX_AGE_S:
                out[kind] = per[i]
        return out

    def _observations(self, t: float) -> ObservationBatch:
        """Every drone's observation of tick t (an `ObservationBatch`: the arrays, each drone's
        `Observation` made when read; the flags and sensor offers are fixed now)."""
        pos, vel, q, w = self._telemetry()
        ap = self.sim.autopilot
        armed = np.array(ap.armed, dtype=bool)
        offboard = np.asarray(ap.mode) == int(FlightMode.OFFBOARD)
        live = [(kind, per) for kind, per in self._sensors.items() if t - self._sensor_t[kind] <= SENSOR_MAX_AGE_S]
        sensors: Any
        if not live:
            sensors = _no_sensors
        elif type(self)._sensors_for is not _BASE_SENSORS_FOR:  # overridden or patched: ask it per drone, now
            sensors = [self._sensors_for(i, t) for i in range(self.n)]
        elif len(live) == 1:  # `_sensors_for` (the same dicts), made with the drone's observation
            kind, per = live[0]

            def sensors(i: int) -> dict[str, np.ndarray]:
                return {kind: per[i]} if i in per else {}
        else:
            def sensors(i: int) -> dict[str, np.ndarray]:
                return {kind: per[i] for kind, per in live if i in per}
        return ObservationBatch(t, pos, vel, q, w, armed, offboard, sensors)

    def _control_tick(self, t: float) -> ObservationBatch:
        """One control tick of every drone, as the companion host runs it (fleet/host.py `_tick`,
        `_answer`): deliver, observe, mission start, controllers, accept, OFFBOARD rule, stream the
        latest valid commands, publish."""
        rx = self.rx
        if rx is not None:
            rx.deliver(t)
        obs = self._observations(t)
        if self._mission_pending:
            for a, o in zip(self.agents, obs, strict=True):
                if a.mission_due(t):
                    a.start_mission(o)
            self._mission_pending = any(a.mission_pending for a in self.agents)
            self._mission_active = any(a.mission_active for a in self.agents)
        sps: Any = [None] * self.n
        for cls, idx, ctrls in self.groups:
            # the group's neighbour lists (lazy: KCF reads them as arrays, HostReceiver.neighbour_lists)
            if rx is None:
                nbs: Any = self._no_nbs[:len(idx)]
            elif hasattr(rx, "neighbour_lists"):
                nbs = rx.neighbour_lists(idx, t)
            else:  # a receiver with the per-drone API only (tests plug in one BusReceiver per drone)
                nbs = [rx.neighbours(i, t) for i in idx]
            whole = len(idx) == self.n  # one group of every drone, in drone order: the batch itself
            out = step_group(cls, ctrls, obs if whole else [obs[i] for i in idx], nbs)
            if whole:
                sps = out  # e.g. a SetpointBatch, which CommandTable.accept reads as arrays
                continue
            for i, sp in zip(idx, out, strict=True):
                sps[i] = sp
        self.commands.accept(t, sps)
        if self._mission_active:
            self._offboard_requests(t)
        self._stream_commands(t)
        if rx is not None:
            self._publish(t, obs)
        self.ticks += 1
        return obs

    def _offboard_requests(self, t: float) -> None:
        """`Agent.offboard_request_due` for every armed drone not in OFFBOARD (for the others it is
        False and changes nothing), and the request as the companion sends it (DO_SET_MODE OFFBOARD)."""
        ap = self.sim.autopilot
        armed = np.asarray(ap.armed, dtype=bool)
        for i in np.flatnonzero(armed & (np.asarray(ap.mode) != int(FlightMode.OFFBOARD))).tolist():
            if self.agents[i].offboard_request_due(t, True, False):
                ap.set_mode(i, 6, 0)

    def _stream_commands(self, t: float) -> None:
        """Every drone's latest valid command (CommandTable rows) in one vectorised autopilot call,
        the SET_ATTITUDE_TARGET the companion streams (same validation and state as one call per drone)."""
        cmd = self.commands
        ap = self.sim.autopilot
        if cmd.any_traj:  # some drone streams a trajectory setpoint (SET_POSITION_TARGET_LOCAL_NED)
            self._stream_trajectories(t)
            return
        if cmd.has.all():  # the usual case: every drone, no row selection
            ap.set_attitude_targets(self.rows, t, cmd.type_mask, cmd.q_wxyz, cmd.rates_body_radps, cmd.thrust_01)
            self.setpoints_sent += self.n
            return
        rows = np.flatnonzero(cmd.has)
        if rows.size:
            ap.set_attitude_targets(rows, t, cmd.type_mask[rows], cmd.q_wxyz[rows], cmd.rates_body_radps[rows],
                                    cmd.thrust_01[rows])
            self.setpoints_sent += int(rows.size)

    def _stream_trajectories(self, t: float) -> None:
        """Trajectory rows through `autopilot.set_position_targets` (what the endpoint makes of the
        companion's SET_POSITION_TARGET_LOCAL_NED: the float32 fields, NaN where ignored), attitude rows
        as in `_stream_commands`."""
        cmd = self.commands
        ap = self.sim.autopilot
        rows = np.flatnonzero(cmd.has & cmd.traj)
        ap.set_position_targets(rows, t, cmd.pos_ned_m[rows], cmd.vel_ned_mps[rows], cmd.acc_ned_mps2[rows],
                                cmd.yaw_rad[rows], cmd.yaw_rate_radps[rows])
        att = np.flatnonzero(cmd.has & ~cmd.traj)
        if att.size:
            ap.set_attitude_targets(att, t, cmd.type_mask[att], cmd.q_wxyz[att], cmd.rates_body_radps[att],
                                    cmd.thrust_01[att])
        self.setpoints_sent += int(rows.size + att.size)

    def _publish(self, t: float, obs: Sequence[Observation]) -> None:
        """Bus publish on each Agent's schedule; each payload is ingested once for all receivers.

        The due drones' payloads are packed at once (`encode_states`, the same bytes as one
        `encode_state` per drone; rows it would refuse are not put on the air), then ingested in
        drone order; blocks or states of irregular shape take the per-drone call."""
        rx = self.rx
        assert rx is not None
        due = [i for i, a in enumerate(self.agents) if a.publish_due(t)]
        if not due:
            return
        # what the drone's companion learns over MAVLink (heartbeat, landed state); both are set together
        crashed = self.sim.physics.crashed.tolist()
        on_ground = (self.sim.physics.landed | ~self.sim.autopilot.armed).tolist()
        blocks = [self.controllers[i].block() for i in due]
        status = [sender_status(crashed[i], on_ground[i]) for i in due]
        seqs = self._seq[due].tolist()
        payloads: list[bytes | None] | None = None
        try:
            pos = np.array([obs[i].pos_ned_m for i in due], dtype=float)
            vel = np.array([obs[i].vel_ned_mps for i in due], dtype=float)
            blk = np.array(blocks, dtype=float)
        except (ValueError, TypeError):  # ragged or non-numeric: encode_state per drone decides
            pass
        else:
            if pos.shape == vel.shape == (len(due), 3) and blk.ndim == 2:
                payloads = encode_states(due, seqs, t, pos, vel, blk, status)
        if payloads is None:
            payloads = []
            for i, s, b, st in zip(due, seqs, blocks, status, strict=True):
                try:
                    payloads.append(encode_state(i, s, t, obs[i].pos_ned_m, obs[i].vel_ned_mps, b, st))
                except ValueError:
                    payloads.append(None)  # a non-finite local state is not put on the air
        for i, payload in zip(due, payloads, strict=True):
            if payload is None:
                continue
            self._seq[i] = (self._seq[i] + 1) % (2**32)
            self.bus_counters[i].published += 1
            rx.ingest(None, payload, t)

    def _after_step(self) -> None:
        sim = self.sim
        t = sim.t_s
        if self.need_truth and t + 1e-9 >= self._next_truth:
            self._next_truth = t + self.truth_period_s
            assert self.rx is not None
            self.rx.ingest_truth(encode_truth(t, sim.physics.pos_ned_m))
        if t + 1e-9 >= self._next_sensor:
            self._next_sensor = t + self.sensor_period_s
            for kind, per in sim.sensors().items():
                rows = {}
                for k, v in per.items():
                    a = rows[int(k)] = np.array(v, dtype=float)
                    a.flags.writeable = False  # offered on every tick until the next reading
                self._sensors[kind] = rows
                self._sensor_t[kind] = t
        if self.recording and t + 1e-9 >= self._next_rec:
            self._next_rec += self.record_every_s
            self._record(t)

    def _record(self, t: float) -> None:
        ph = self.sim.physics
        self.rec_t.append(t)
        self.rec_pos.append(ph.pos_ned_m.copy())
        self.rec_vel.append(ph.vel_ned_mps.copy())
        self.rec_ctrl.append(self._metrics())
        self.rec_truth.append({k: np.array(v, dtype=float) for k, v in self.sim.world.truth().items()})

    def _metrics(self) -> list[dict[str, float]]:
        """``[c.metrics() for c in self.controllers]``, per class group (Controller.metrics_batch)."""
        out: list[Any] = [None] * self.n
        for cls, idx, ctrls in self.groups:
            for i, m in zip(idx, cls.metrics_batch(ctrls), strict=True):
                out[i] = m
        return out

    def advance_to(self, t_end: float, until: Any = None, before_tick: bool = False) -> bool:
        """Step physics (and control ticks on the sim-time grid) until t_end or until() is true.

        until() is checked after each control tick, or with before_tick just before it (the run
        then stops at that tick's state, the tick not run yet)."""
        sim = self.sim
        while sim.t_s < t_end - 1e-9:
            t = sim.t_s
            if t + _EPS >= self._next_tick:
                if before_tick and until is not None and until():
                    return True
                self._next_tick = next_tick_after(t, self.period_s)
                self._control_tick(t)
                if until is not None and until():
                    return True
            sim.step()
            self._after_step()
        return until is not None and bool(until())

    # -- phases ------------------------------------------------------------------------------
    def takeoff(self) -> None:
        """Arm and take off every landed drone; run until all hold (air starts already do), stopping
        at the control tick where they do, before it runs (the mission starts in that tick)."""
        ap, ph = self.sim.autopilot, self.sim.physics
        landed = np.flatnonzero(ph.landed & ~ph.crashed)
        for i in landed:
            r = ap.arm(int(i))
            if r.result != 0:
                raise BatchError(f"drone {i}: arm refused: {r.reason}")
            r = ap.takeoff(int(i), self.takeoff_alt_m)
            if r.result != 0:
                raise BatchError(f"drone {i}: takeoff refused: {r.reason}")
        hold = int(FlightMode.HOLD)

        def all_hold() -> bool:
            return bool(np.all((ap.mode == hold) | ph.crashed))

        if not self.advance_to(self.sim.t_s + self.takeoff_timeout_s, all_hold, before_tick=True):
            raise BatchError(f"takeoff not finished after {self.takeoff_timeout_s} s: modes {ap.mode.tolist()}")

    def start_mission(self) -> None:
        """Start every agent's mission at the next control tick (its `on_mission_start` hook with that
        tick's observation) and run until all drones are in OFFBOARD, which each asks for by the
        Agent's rule (setpoints streamed >= COM_OF_STRM_T, retried every MODE_RETRY_S); then the
        world's mission-start hook. BatchError if not all are in OFFBOARD within OFFBOARD_DEADLINE_S."""
        ap, ph = self.sim.autopilot, self.sim.physics
        for a in self.agents:
            a.schedule_mission("batch", None)
        self._mission_pending = True
        off = int(FlightMode.OFFBOARD)

        def all_offboard() -> bool:
            return bool(np.all((ap.mode == off) | ph.crashed))

        if not self.advance_to(self.sim.t_s + OFFBOARD_DEADLINE_S, all_offboard):
            raise BatchError(f"OFFBOARD not entered by all drones: modes {ap.mode.tolist()}")
        self.sim.world.on_mission_start(self.sim.t_s)  # world hook: e.g. the ring race clock starts now

    def start_recording(self) -> float:
        """Record the state now and every record_every_s of sim time from here on; returns the start time."""
        t0 = self.sim.t_s
        self.recording = True
        self._record(t0)
        self._next_rec = t0 + self.record_every_s
        return t0

    def run_mission(self, duration_s: float) -> float:
        """Record from now and fly duration_s of the mission; returns the mission's start time."""
        t0 = self.start_recording()
        self.advance_to(t0 + duration_s)
        return t0

    def result(self, duration_s: float, t0: float, wall_s: float) -> BatchResult:
        k = len(self.rec_t)
        names = sorted({key for row in self.rec_ctrl for m in row for key in m})
        ctrl = {nm: np.array([[m.get(nm, np.nan) for m in row] for row in self.rec_ctrl], dtype=float)
                .reshape(k, self.n)
                for nm in names}
        truth: dict[str, np.ndarray] = {}
        for key in sorted({key for d in self.rec_truth for key in d}):
            try:
                truth[key] = np.stack([d[key] for d in self.rec_truth])
            except (KeyError, ValueError):
                pass  # ragged or intermittent entries are left out of the arrays
        sim_time = self.sim.t_s
        if self.rx is not None:
            self.rx.counters(0)  # brings the `sent` counts of the last ingests into every receiver's counters
        return BatchResult(
            scenario=self.sc.name, n_drones=self.n, seed=self.seed, duration_s=duration_s, mission_start_t_s=t0,
            times=np.array(self.rec_t), pos=np.array(self.rec_pos).reshape(k, self.n, 3),
            vel=np.array(self.rec_vel).reshape(k, self.n, 3), ctrl_metrics=ctrl, world_truth=truth,
            sim_metrics=self.sim.metrics(), bus=bus_summary(self.bus_counters, self.bus_active, self.n),
            wall_time_s=wall_s,
            real_time_factor=sim_time / wall_s if wall_s > 0 else math.inf, ticks=self.ticks,
            rejected_setpoints=int(self.sim.autopilot.rejected_setpoints.sum()),
            extra={"sim_time_s": sim_time, "setpoints_sent": self.setpoints_sent}, scenario_flown=self.sc,
        )


_BASE_SENSORS_FOR = BatchRunner._sensors_for  # _observations' one-pass sensor dicts stand for this one


def _no_sensors(i: int) -> dict[str, np.ndarray]:
    """No live world sensor reading: an empty dict per drone."""
    return {}


def bus_summary(counters: list[BusCounters], emulated: bool = True, n: int | None = None) -> dict[str, Any]:
    """Counters summed over receivers ("totals") plus the link matrices [receiver, sender].

    counters: one `BusCounters` per receiver, in drone order. "emulated" False: the run skipped the
    radio (no controller reads neighbours, no receivers), counters are 0 (n drones gives the link
    matrices' shape).
    """
    if not counters:
        c = BusCounters(n or 0, 0)
        return {"totals": {k: 0 for k in c.totals()}, "links": {f: np.zeros((n or 0, n or 0), dtype=np.int64)
                                                               for f in c.links}, "emulated": emulated}
    totals: dict[str, int] = {}
    for c in counters:
        for k, v in c.totals().items():
            totals[k] = totals.get(k, 0) + int(v)
    links = {f: np.stack([c.links[f] for c in counters]) for f in counters[0].links}
    return {"totals": totals, "links": links, "emulated": emulated}


def run_batch(
    scenario_or_path: Scenario | Mapping[str, Any] | str | Path,
    *,
    n_drones: int | None = None,
    duration_s: float | None = None,
    seed: int | None = None,
    overrides: Mapping[str, Any] | None = None,
    takeoff_alt_m: float | None = None,
    record_every_s: float = 0.1,
) -> BatchResult:
    """Run one scenario in-process: takeoff, OFFBOARD, then duration_s of sim time under the controller.

    n_drones/duration_s/seed default to the scenario's [fleet] values; seed seeds spawn, wind,
    sensor noise and the radio, as in SITL. overrides: see `apply_overrides`. Wall time and the
    real-time factor cover the whole run (takeoff included), sim time over wall time.
    """
    sc, runner = apply_overrides(_as_scenario(scenario_or_path), overrides)
    n = int(n_drones if n_drones is not None else sc.fleet.n_drones)
    dur = float(duration_s if duration_s is not None else sc.fleet.duration_s)
    sd = int(seed if seed is not None else sc.fleet.seed)
    if takeoff_alt_m is None:
        takeoff_alt_m = float(sc.world.params.get("takeoff_alt_m", DEFAULT_TAKEOFF_ALT_M))
    w0 = time.perf_counter()
    br = BatchRunner(sc, n, sd, runner, float(takeoff_alt_m), record_every_s)
    with quiet_gc():
        br.takeoff()
        br.start_mission()
        t0 = br.run_mission(dur)
    return br.result(dur, t0, time.perf_counter() - w0)


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """`--set KEY=VALUE` items -> overrides; VALUE is JSON when it parses (numbers, lists), else a string."""
    overrides: dict[str, Any] = {}
    for kv in items:
        key, sep, val = kv.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ValueError(f"--set {kv!r}: expected KEY=VALUE")
        try:
            overrides[key] = json.loads(val)
        except json.JSONDecodeError:
            overrides[key] = val
    return overrides


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m fleet.batch", description="in-process batch run of a scenario")
    p.add_argument("scenario", help="scenario TOML file")
    p.add_argument("--drones", type=int, default=None)
    p.add_argument("--duration", type=float, default=None, help="mission sim seconds (after OFFBOARD)")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--out", default=None, help="run directory for metrics.json and series.npz")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override, e.g. fleet.dropout=0.2 or physics_hz=1000 (repeatable)")
    args = p.parse_args(argv)
    try:
        overrides = parse_overrides(args.set)
    except ValueError as exc:
        p.error(str(exc))
    try:
        res = run_batch(args.scenario, n_drones=args.drones, duration_s=args.duration, seed=args.seed,
                        overrides=overrides)
    except (BatchError, ValueError, KeyError, OSError) as exc:
        print(f"fleet.batch: error: {exc}", file=sys.stderr)
        return 2
    if args.out:
        res.save(args.out)
    print(json.dumps(res.to_metrics(), indent=2, default=json_default))
    return 0


if __name__ == "__main__":
    sys.exit(main())
