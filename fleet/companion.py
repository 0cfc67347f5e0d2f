"""One companion computer: MAVLink to its own drone, Zenoh to its neighbours, a controller at a
fixed rate on simulation time.

The control loop is clocked by telemetry: each LOCAL_POSITION_NED carries the sim time; when it
reaches the next control tick the controller runs on the freshest state and the setpoint goes out
stamped with that sim time (the lockstep barrier waits for exactly that stamp). Setpoints stream
from start-up, so OFFBOARD can be entered the way PX4 requires; on a mission start the companion
asks for OFFBOARD, on stop or exit it puts the drone in HOLD (a safe state).
"""

from __future__ import annotations

import json
import os
import signal
import sys
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import zenoh

from fleet.bus.bus import NeighbourBus
from fleet.bus.link_emulation import LinkParams
from fleet.bus.zenoh_session import drone_slot
from fleet.controllers import make_controller
from fleet.controllers.base import Controller, Observation, VehicleInfo
from fleet.mavlink_client import PX4_MAIN_AUTO, PX4_MAIN_OFFBOARD, PX4_SUB_LOITER, LinkTimeout, VehicleLink
from fleet.mission import MissionAck, MissionError, ack_key, decode_command, mission_key
from fleet.ports import zenoh_config

MODE_RETRY_S = 0.5


@dataclass
class CompanionConfig:
    drone_id: int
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
    log_every_s: float = 5.0
    record_path: str | None = None  # JSON lines of controller metrics at record_rate_hz (sim time)
    record_rate_hz: float = 10.0


class Companion:
    def __init__(self, cfg: CompanionConfig) -> None:
        self.cfg = cfg
        self.stopped = False
        self.link = VehicleLink(cfg.drone_id, cfg.host, cfg.base_port, cfg.signing_key)
        self.bus: NeighbourBus | None = None
        self.controller: Controller | None = None
        self.mission_active = False
        self.mission_id = ""
        self._next_tick_t = -1.0
        self._answered_t = -1.0  # sim time of the last state answered with a setpoint
        self._last_sp = None
        self._last_mode_req = 0.0
        self.ticks = 0
        self.late_ticks = 0
        self._warned_no_truth = False
        self.ctrl_time_s: list[float] = []
        self._next_log = time.monotonic() + cfg.log_every_s
        self._next_record_t = 0.0
        self._record = None
        if cfg.record_path:
            from pathlib import Path

            Path(cfg.record_path).parent.mkdir(parents=True, exist_ok=True)
            self._record = open(cfg.record_path, "a", buffering=1)  # noqa: SIM115 - closed in close()

    def log(self, msg: str) -> None:
        print(f"[companion {self.cfg.drone_id}] {msg}", flush=True)

    # ---- setup ---------------------------------------------------------------------------
    def start(self) -> None:
        c = self.cfg
        self.link.connect(c.control_rate_hz, timeout_s=c.connect_timeout_s)
        # same patience as the heartbeat: 50 simulated drones starting on 2 cores answer slowly
        self.vehicle = VehicleInfo(mass_kg=self.link.get_param("VEH_MASS_KG", timeout_s=c.connect_timeout_s),
                                   max_thrust_N=self.link.get_param("THR_MAX_N", timeout_s=c.connect_timeout_s))
        self.controller = make_controller(c.controller, c.drone_id, c.n_drones, c.controller_params, self.vehicle)
        link = LinkParams.from_dict({"seed": c.seed, **c.link})
        zcfg = zenoh_config(c.base_port, drone_slot(c.drone_id), c.zenoh_connect, c.zenoh_listen)
        self.bus = NeighbourBus(c.drone_id, c.n_drones, fleet=c.fleet, link=link, rate_hz=c.bus_rate_hz,
                                zenoh_config=zcfg)
        session = self.bus.session
        self._mission_sub = session.declare_subscriber(mission_key(c.fleet), zenoh.handlers.RingChannel(16))
        self._ack_pub = session.declare_publisher(ack_key(c.fleet, c.drone_id))
        self.log(f"READY controller={c.controller} mass={self.vehicle.mass_kg:.3f}kg "
                 f"thr_max={self.vehicle.max_thrust_N:.2f}N link={self.link.address}")
        if c.autostart:
            self._start_mission("autostart", None, None)

    # ---- mission -------------------------------------------------------------------------
    def _poll_mission(self) -> None:
        while True:
            s = self._mission_sub.try_recv()
            if s is None:
                return
            try:
                cmd = decode_command(s.payload.to_bytes())
            except MissionError as exc:
                self.log(f"dropped bad mission command: {exc}")
                continue
            if cmd.action == "start":
                ok, reason = self._start_mission(cmd.id, cmd.controller, cmd.params)
            else:
                ok, reason = self._stop_mission()
            self._ack_pub.put(MissionAck(cmd.id, self.cfg.drone_id, ok, reason).encode())

    def _start_mission(self, mission_id: str, controller: str | None, params: dict | None) -> tuple[bool, str]:
        if controller is not None and (controller != self.cfg.controller or params is not None):
            try:
                self.controller = make_controller(controller, self.cfg.drone_id, self.cfg.n_drones,
                                                  params if params is not None else self.cfg.controller_params,
                                                  self.vehicle)
                self.cfg.controller = controller
            except (ValueError, KeyError, TypeError) as exc:
                return False, f"controller {controller!r}: {exc}"
        if not self.link.state.armed:
            return False, "drone not armed"
        self.mission_active = True
        self.mission_id = mission_id
        start = getattr(self.controller, "on_mission_start", None)
        if start is not None:
            start(self._observation(self.link.state.t_s))
        self.log(f"mission {mission_id} started")
        return True, ""

    def _stop_mission(self) -> tuple[bool, str]:
        self.mission_active = False
        if self.link.state.offboard:
            try:
                res = self.link.set_mode_px4(PX4_MAIN_AUTO, PX4_SUB_LOITER)
            except LinkTimeout as exc:
                return False, str(exc)
            if res != 0:
                return False, f"HOLD refused (MAV_RESULT {res})"
        return True, ""

    # ---- loop ----------------------------------------------------------------------------
    def _observation(self, t_s: float) -> Observation:
        s = self.link.state
        return Observation(t_s=t_s, drone_id=self.cfg.drone_id, pos_ned_m=s.pos_ned_m.copy(),
                           vel_ned_mps=s.vel_ned_mps.copy(), quat_wxyz=s.quat_wxyz.copy(),
                           omega_body_radps=s.omega_body_radps.copy(), armed=s.armed,
                           mode="OFFBOARD" if s.offboard else "OTHER", sensors=self.link.sensors_at(t_s))

    def step(self) -> None:
        link, bus = self.link, self.bus
        link.wait_readable(0.01)
        link.poll()
        t = link.state.t_s
        if t < 0:
            return
        bus.poll(t)
        self._poll_mission()
        period = 1.0 / self.cfg.control_rate_hz
        if t + 1e-6 >= self._next_tick_t:
            if self._next_tick_t >= 0 and t - self._next_tick_t > period + 1e-6:
                self.late_ticks += 1
            # ticks on the sim-time grid, so stamps match the simulator's lockstep ticks
            self._next_tick_t = (np.floor(t / period + 1e-6) + 1) * period
            obs = self._observation(t)
            w0 = time.perf_counter()
            sp = self.controller.update(obs, bus.neighbours(t))
            self.ctrl_time_s.append(time.perf_counter() - w0)
            del self.ctrl_time_s[:-1000]
            if np.all(np.isfinite(sp.quat_wxyz)) and np.isfinite(sp.thrust_01):
                self._last_sp = sp
            self.ticks += 1
            if self._record is not None and t + 1e-9 >= self._next_record_t:
                self._next_record_t = t + 1.0 / self.cfg.record_rate_hz
                self._write_record(t, sp)
            try:
                bus.publish(t, obs.pos_ned_m, obs.vel_ned_mps, self.controller.block())
            except ValueError:
                pass  # a non-finite local state is not put on the air
        if t > self._answered_t and self._last_sp is not None:
            # every new state is answered (the latest setpoint, stamped with that state's time):
            # the lockstep barrier waits for exactly this, whatever the control rate
            self._answered_t = t
            sp = self._last_sp
            link.send_attitude_target(t, sp.quat_wxyz, float(np.clip(sp.thrust_01, 0.0, 1.0)), sp.body_rates_radps)
        s = link.state
        now = time.monotonic()
        if self.mission_active and s.armed and not s.offboard and now - self._last_mode_req > MODE_RETRY_S:
            self._last_mode_req = now
            link.mav.command_long_send(link.sysid, 1, 176, 0, 1, PX4_MAIN_OFFBOARD, 0, 0, 0, 0, 0)
        if now >= self._next_log:
            self._next_log = now + self.cfg.log_every_s
            truth = bus.counters.truth_received
            if truth == 0 and self.ticks > 250 and not self._warned_no_truth:  # ~5 s of ticks at 50 Hz
                self._warned_no_truth = True
                self.log("WARNING: no ground truth from the simulator over Zenoh yet: the radio emulation drops "
                         "every neighbour message (dropped_no_truth) until it arrives")
            self.log(json.dumps({"t_s": round(t, 2), "ticks": self.ticks, "late": self.late_ticks,
                                 "neighbours": len(bus.neighbours(t)), "truth_received": truth, "offboard": s.offboard,
                                 "ctrl_ms_p50": round(1e3 * float(np.median(self.ctrl_time_s or [0])), 3),
                                 **{k: round(v, 3) for k, v in self.controller.metrics().items()}}))

    def _write_record(self, t: float, sp) -> None:  # noqa: ANN001
        def num(v: float) -> float | None:
            return round(float(v), 6) if np.isfinite(v) else None

        rec = {"t_s": round(t, 4), "mission": self.mission_active, "offboard": self.link.state.offboard,
               "ctrl_s": num(self.ctrl_time_s[-1]) if self.ctrl_time_s else None,
               "metrics": {k: num(v) for k, v in self.controller.metrics().items()},
               "block": [num(x) for x in np.asarray(self.controller.block(), dtype=float).ravel()]}
        if sp.accel_cmd_ned_mps2 is not None:
            rec["accel_cmd_ned_mps2"] = [num(x) for x in np.ravel(sp.accel_cmd_ned_mps2)]
        self._record.write(json.dumps(rec, separators=(",", ":")) + "\n")

    def run(self) -> None:
        while not self.stopped:
            self.step()

    def close(self) -> None:
        """Leave the drone safe: out of OFFBOARD into HOLD (the autopilot would fail safe anyway)."""
        try:
            if self.link.state.offboard and self.link.state.armed:
                self.link.set_mode_px4(PX4_MAIN_AUTO, PX4_SUB_LOITER, timeout_s=1.0)
        except LinkTimeout:
            pass
        if self.bus is not None:
            self.bus.close()
        self.link.close()
        if self._record is not None:
            self._record.close()


def run_companion(cfg: CompanionConfig) -> int:
    comp = Companion(cfg)
    phase = {"running": False}

    def on_signal(signum, frame):  # noqa: ANN001, ARG001
        comp.stopped = True
        if not phase["running"]:  # still waiting for the drone (connect, startup params): leave now
            raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        comp.start()
        phase["running"] = True
        comp.run()
    except LinkTimeout as exc:
        print(f"fleet companion {cfg.drone_id}: error: {exc}", file=sys.stderr, flush=True)
        return 3
    finally:
        comp.close()
    return 0
