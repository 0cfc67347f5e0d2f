"""The `waypoints` controller (velocity setpoints), the trajectory setpoint path through the Agent /
CommandTable, VehicleLink's SET_POSITION_TARGET_LOCAL_NED, and the batch runner flying
scenarios/waypoints.toml through the autopilot's set_position_targets."""

from __future__ import annotations

import math
import socket
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from fleet.agent import Agent, CommandTable, TrajectoryCommand, wire_setpoint
from fleet.controllers import make_controller
from fleet.controllers.base import Observation, Setpoint, TrajectorySetpoint, VehicleInfo
from fleet.mavlink_client import VehicleLink
from fleet.scenario import ScenarioError, load_scenario, parse_scenario
from simulator.mavlink.framing import Parser

SCENARIO = Path(__file__).resolve().parents[2] / "scenarios" / "waypoints.toml"
VEH = VehicleInfo(mass_kg=1.5, max_thrust_N=30.0)
WPS = [[4.0, 0.0, 0.0], [4.0, 2.0, -1.0]]


def _obs(t: float, pos) -> Observation:
    return Observation(t, 0, np.asarray(pos, dtype=float), np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3))


def _ctrl(**params):
    return make_controller("waypoints", 0, 1, {"waypoints_ned_m": WPS, **params}, VEH)


def test_p_law_speed_cap_acceptance_and_hold() -> None:
    c = _ctrl(speed_mps=2.0, kp=1.0, acceptance_radius_m=0.4)
    sp = c.update(_obs(0.0, [0, 0, -3]), [])
    assert isinstance(sp, TrajectorySetpoint) and np.all(sp.vel_ned_mps == 0)  # before the mission: stand still
    c.on_mission_start(_obs(0.0, [0, 0, -3]))
    sp = c.update(_obs(0.0, [0, 0, -3]), [])
    assert np.all(np.isnan(sp.pos_ned_m)) and np.all(np.isnan(sp.acc_ned_mps2))
    np.testing.assert_allclose(sp.vel_ned_mps, [2.0, 0, 0])  # capped at speed_mps, towards (4, 0, -3)
    sp = c.update(_obs(0.1, [3.5, 0, -3]), [])  # 0.5 m away: not yet speed-capped, P-law
    np.testing.assert_allclose(sp.vel_ned_mps, [0.5, 0, 0])
    assert c.reached == 0
    sp = c.update(_obs(0.2, [3.7, 0, -3]), [])  # within the radius: on to (4, 2, -4)
    assert c.reached == 1 and c.index == 1 and c.reached_t_s == [0.2]
    d = np.array([0.3, 2.0, -1.0])
    np.testing.assert_allclose(sp.vel_ned_mps, d / np.linalg.norm(d) * 2.0)
    for t in (0.3, 0.4):  # the last one: counted once, then held
        sp = c.update(_obs(t, [4.1, 2.0, -4.0]), [])
    assert c.reached == 2 and c.index == 1 and c.done
    np.testing.assert_allclose(sp.vel_ned_mps, [-0.1, 0.0, 0.0], atol=1e-12)
    assert c.metrics()["wp_reached"] == 2.0


def test_loop_absolute_and_per_drone_paths() -> None:
    c = _ctrl(end="loop", relative=False, acceptance_radius_m=0.5)
    c.on_mission_start(_obs(0.0, [9, 9, -9]))  # absolute: the start position does not matter
    np.testing.assert_allclose(c.target(), WPS[0])
    c.update(_obs(0.0, WPS[0]), [])
    c.update(_obs(0.1, WPS[1]), [])
    assert c.index == 0 and c.reached == 2  # looped back to the first
    paths = [[[1.0, 0, 0]], [[0, 1.0, 0]]]
    for i in range(3):
        ci = make_controller("waypoints", i, 3, {"paths_ned_m": paths}, VEH)
        np.testing.assert_array_equal(ci.waypoints, np.array(paths[i % 2]))
    with pytest.raises(ValueError, match="exactly one of"):
        make_controller("waypoints", 0, 1, {}, VEH)
    with pytest.raises(ValueError, match="exactly one of"):
        make_controller("waypoints", 0, 1, {"waypoints_ned_m": WPS, "paths_ned_m": paths}, VEH)


def test_scenario_schema_errors() -> None:
    base = {"controller": {"name": "waypoints", "params": {"waypoints_ned_m": [[1, 2]]}}}
    with pytest.raises(ScenarioError, match=r"waypoints_ned_m\[0\]: expected 3 numbers"):
        parse_scenario(base)
    base["controller"]["params"] = {"paths_ned_m": [[[1, 2, "x"]]]}
    with pytest.raises(ScenarioError, match=r"paths_ned_m\[0\]\[0\]\[2\]: expected a number"):
        parse_scenario(base)
    base["controller"]["params"] = {"waypoints_ned_m": [[1, 2, 3]], "end": "stop"}
    with pytest.raises(ScenarioError, match="end"):
        parse_scenario(base)
    assert load_scenario(SCENARIO).controller.name == "waypoints"


def test_wire_trajectory_mask_float32_and_rejects() -> None:
    sp = TrajectorySetpoint(np.array([1.0, 2.0, np.nan]), np.array([np.nan, np.nan, 0.1]), np.full(3, np.nan),
                            yaw_rad=0.3)
    cmd = wire_setpoint(sp)
    assert isinstance(cmd, TrajectoryCommand)
    assert cmd.type_mask == 4 | 8 | 16 | 64 | 128 | 256 | 2048  # z, vx, vy, acc, yaw rate ignored
    assert cmd.vel_ned_mps[2] == float(np.float32(0.1)) and cmd.yaw_rad == float(np.float32(0.3))
    assert math.isnan(cmd.yaw_rate_radps)
    assert wire_setpoint(TrajectorySetpoint.velocity(np.array([np.inf, 0, 0]))) is None
    assert wire_setpoint(TrajectorySetpoint(np.full(3, np.nan), np.full(3, np.nan), np.full(3, np.nan))) is None
    assert wire_setpoint(TrajectorySetpoint(np.zeros(2), np.zeros(3), np.zeros(3))) is None


def test_command_table_mixes_kinds_and_goes_back_to_attitude() -> None:
    agents = [Agent(i, make_controller("waypoints", i, 2, {"waypoints_ned_m": WPS}, VEH)) for i in range(2)]
    table = CommandTable(agents)
    att = Setpoint(np.array([1.0, 0, 0, 0]), 0.5)
    vel = TrajectorySetpoint.velocity(np.array([1.0, 0.0, 0.0]))
    idx = table.accept(0.0, [vel, att])
    assert idx.tolist() == [0, 1] and table.any_traj and table.traj.tolist() == [True, False]
    c0, c1 = agents[0].last_command, agents[1].last_command
    assert c0.kind == "traj" and c0.vel_ned_mps.tolist() == [1.0, 0.0, 0.0] and c1.kind == "att"
    assert agents[0].first_setpoint_t_s == 0.0
    table.accept(0.02, [att, att])  # the vectorised attitude path clears the trajectory rows
    assert not table.any_traj and agents[0].last_command.kind == "att"


def test_vehicle_link_sends_set_position_target_local_ned() -> None:
    drone = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    drone.bind(("127.0.0.1", 0))
    drone.settimeout(2.0)
    link = VehicleLink(1, base_port=drone.getsockname()[1] - 1)
    try:
        cmd = wire_setpoint(TrajectorySetpoint.velocity(np.array([1.5, -0.5, 0.25]), yaw_rad=0.0))
        link.send_command(12.34, cmd)
        data, _ = drone.recvfrom(65535)
        msgs = Parser(None, 255, 190).parse_buffer(data)
        assert len(msgs) == 1 and msgs[0].get_type() == "SET_POSITION_TARGET_LOCAL_NED"
        m = msgs[0]
        assert (m.time_boot_ms, m.target_system, m.target_component, m.coordinate_frame) == (12340, 2, 1,
                                                                                              M.MAV_FRAME_LOCAL_NED)
        assert m.type_mask == 1 | 2 | 4 | 64 | 128 | 256 | 2048
        assert (m.vx, m.vy, m.vz, m.yaw) == (1.5, -0.5, 0.25, 0.0) and (m.x, m.afz) == (0.0, 0.0)
    finally:
        link.close()
        drone.close()


def test_batch_runner_flies_the_waypoints_scenario() -> None:
    from fleet.batch import run_batch

    r = run_batch(SCENARIO, takeoff_alt_m=3.0)
    wps = np.array(load_scenario(SCENARIO).controller.params["waypoints_ned_m"])
    reached = r.ctrl_metrics["wp_reached"]
    assert reached[-1].tolist() == [4.0] * 3, reached[-1]
    assert r.rejected_setpoints == 0 and r.sim_metrics.get("collisions", 0) == 0
    start = r.pos[0]
    for i in range(3):  # the true path passes every waypoint (the radius plus the tracking error)
        for w in wps:
            d = np.linalg.norm(r.pos[:, i] - (start[i] + w), axis=1).min()
            assert d < 0.6, (i, w, d)
    assert float(np.linalg.norm(r.vel, axis=2).max()) < 2.5 * 1.2  # the speed cap, plus the cascade's overshoot
