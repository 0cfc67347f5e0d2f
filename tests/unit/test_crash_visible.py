"""A crash is visible when it happens: one CRITICAL STATUSTEXT from the crashed drone with what it hit
and how fast, HEARTBEAT system_status EMERGENCY, a log line with sim time, and the GCS's state word.

The endpoint test runs a real Simulation behind real MavlinkEndpoints on loopback UDP
(SWARM_TEST_PORT_BASE + 10..12, next to test_mavlink_endpoint's block).
"""

from __future__ import annotations

import os
import time

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as M

from gcs.link import DroneLink
from gcs.status import LINK_LOST_S, link_lost, row, vehicle_state
from simulator.autopilot.autopilot import SEV_CRITICAL
from simulator.mavlink import MavlinkEndpoints
from simulator.mavlink.telemetry import heartbeat_values
from simulator.runner import SitlRunner
from simulator.sim import CollisionEvent, Simulation
from tests.unit.test_mavlink_endpoint import PORT_BASE

PORT = PORT_BASE + 10


def _three_drones_two_collide_one_falls(log: list[str] | None = None):
    """Drones 0 and 1 (3 m apart at 5 m) are flown into each other; drone 2 is force-disarmed at
    5 m and falls. Returns the simulation and, with `log`, a runner whose log lines land there."""
    s = Simulation(3)
    for i in range(3):
        s.autopilot.arm(i)
        s.autopilot.takeoff(i, 5.0)
    runner = SitlRunner(s, None, log=log.append) if log is not None else None
    advance = runner._advance if runner is not None else s.run_for
    advance(5.0)
    s.autopilot.pos_sp[0] = s.physics.pos_ned_m[1]
    advance(6.0)
    s.autopilot.disarm(2, force=True)
    advance(4.0)
    return s


def test_one_critical_statustext_per_crash_with_impact_speed():
    s = _three_drones_two_collide_one_falls()
    ev = s.metrics()["collision_events"]
    assert [(e["kind"], e["drone"], e["other"]) for e in ev] == [("drone", 0, 1), ("ground", 2, -1)]
    rel, fall = ev[0]["speed_mps"], ev[1]["speed_mps"]
    assert 0.5 < rel < 10 and 5.0 < fall < 10.0  # 5 m of free fall with drag: under sqrt(2 g 5) = 9.9 m/s
    crit = [(i, text) for i, sev, text in s.autopilot.events if sev == SEV_CRITICAL]
    assert crit == [(0, f"CRASH: collision with drone 1 at {rel:.1f} m/s"),
                    (1, f"CRASH: collision with drone 0 at {rel:.1f} m/s"),
                    (2, f"CRASH: hit ground at {fall:.1f} m/s")]
    assert s.physics.crashed.all() and not s.autopilot.armed.any()


def test_collision_without_crash_stop_is_reported_not_a_crash():
    s = Simulation(2)
    for i in range(2):
        s.autopilot.params[i].set("CRASH_STOP", 0)
        s.autopilot.arm(i)
        s.autopilot.takeoff(i, 5.0)
    s.run_for(5.0)
    s.autopilot.pos_sp[0] = s.physics.pos_ned_m[1]
    s.run_for(4.0)
    e = s.collisions[0]
    assert e.kind == "drone" and not e.stopped and "not stopped" in e.describe()
    crit = [text for _, sev, text in s.autopilot.events if sev == SEV_CRITICAL]
    assert crit[:2] == [f"Collision: collision with drone 1 at {e.speed_mps:.1f} m/s",
                        f"Collision: collision with drone 0 at {e.speed_mps:.1f} m/s"]
    assert not s.physics.crashed.any() and not any("CRASH" in t for t in crit)


def test_runner_logs_each_crash_at_once_with_sim_time():
    log: list[str] = []
    s = _three_drones_two_collide_one_falls(log)
    c0, c1 = s.collisions
    assert log == [f"sitl: t = {c0.t_s:.3f} s: CRASH drones 0 and 1 collided at {c0.speed_mps:.1f} m/s, crashed",
                   f"sitl: t = {c1.t_s:.3f} s: CRASH drone 2 hit ground at {c1.speed_mps:.1f} m/s, crashed"]


def test_collision_log_is_rate_limited():
    log: list[str] = []
    s = Simulation(1)
    r = SitlRunner(s, None, log=log.append)
    s.collisions.extend(CollisionEvent(0.5, "world", 0, detail="obstacle b1", speed_mps=1.0, stopped=False)
                        for _ in range(100))
    r._after_step()
    assert len(log) == 21 and log[0] == "sitl: t = 0.500 s: COLLISION drone 0 hit obstacle b1 at 1.0 m/s, " \
                                         "not stopped (CRASH_STOP 0)" and "not logged" in log[-1]


def test_describe_texts():
    assert CollisionEvent(1.0, "ground", 3, detail="tilt 75 deg", speed_mps=0.4).describe() == \
        "drone 3 hit ground at 0.4 m/s (tilt 75 deg), crashed"
    assert CollisionEvent(1.0, "world", 3, detail="hit ring frame", speed_mps=4.0).describe() == \
        "drone 3 hit ring frame at 4.0 m/s, crashed"


def test_heartbeat_system_status():
    assert heartbeat_values(0, False, False)[4] == M.MAV_STATE_STANDBY  # landed / disarmed
    assert heartbeat_values(0, True, False)[4] == M.MAV_STATE_ACTIVE
    assert heartbeat_values(0, False, True)[4] == M.MAV_STATE_EMERGENCY
    assert heartbeat_values(0, True, True)[4] == M.MAV_STATE_EMERGENCY  # crashed wins


def test_endpoint_sends_the_crash_once_and_heartbeat_emergency():
    s = Simulation(3)
    ep = MavlinkEndpoints(s.autopilot, base_port=PORT)
    conns = [mavutil.mavlink_connection(f"udpout:127.0.0.1:{PORT + i}", source_system=255, source_component=190)
             for i in range(3)]
    got: dict[int, list] = {0: [], 1: [], 2: []}

    def run(sim_s: float) -> None:
        for k in range(int(round(sim_s / 0.02))):
            if k % 25 == 0:  # the GCS's heartbeat, as a real one sends it: the endpoint forgets a client
                for c in conns:  # silent for client_timeout_s (5 s wall), which a loaded machine can take
                    c.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            for _ in range(10):
                s.step()
            ep.poll(s.t_s)
            ep.send_due(s.t_s)
            for k, c in enumerate(conns):
                while (m := c.recv_match(blocking=False)) is not None:
                    if m.get_type() in ("STATUSTEXT", "HEARTBEAT"):
                        got[k].append(m)

    try:
        for c in conns:
            c.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        time.sleep(0.05)
        run(0.1)
        for i in range(2):  # drone 2 stays on the ground, disarmed
            s.autopilot.arm(i)
            s.autopilot.takeoff(i, 5.0)
        run(5.0)
        s.autopilot.pos_sp[0] = s.physics.pos_ned_m[1]
        run(4.0)
        assert s.physics.crashed[:2].all()
        run(2.5)  # two more heartbeats after the crash
        time.sleep(0.05)
        run(0.02)
    finally:
        for c in conns:
            c.close()
        ep.close()
    rel = s.collisions[0].speed_mps
    for i in range(2):
        crit = [m.text for m in got[i] if m.get_type() == "STATUSTEXT" and m.severity <= M.MAV_SEVERITY_CRITICAL]
        assert crit == [f"CRASH: collision with drone {1 - i} at {rel:.1f} m/s"], crit
        k = next(k for k, m in enumerate(got[i]) if m.get_type() == "STATUSTEXT" and m.text == crit[0])
        nxt = got[i][k + 1]  # the heartbeat goes out with the text, not at the next 1 Hz keep-alive
        assert nxt.get_type() == "HEARTBEAT" and nxt.system_status == M.MAV_STATE_EMERGENCY
        hb = [m for m in got[i] if m.get_type() == "HEARTBEAT"]
        assert hb[-1].system_status == M.MAV_STATE_EMERGENCY
        assert not hb[-1].base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
        assert any(m.system_status == M.MAV_STATE_ACTIVE for m in hb)  # before the crash
    hb2 = [m for m in got[2] if m.get_type() == "HEARTBEAT"]
    assert hb2 and all(m.system_status == M.MAV_STATE_STANDBY for m in hb2)
    assert not any(m.get_type() == "STATUSTEXT" and m.severity <= M.MAV_SEVERITY_CRITICAL for m in got[2])


# ---- GCS side ----------------------------------------------------------------------------------

@pytest.mark.parametrize(("args", "want"), [
    ((False, False, None, None, None), "OFFLINE"),
    ((True, True, M.MAV_STATE_ACTIVE, True, M.MAV_LANDED_STATE_IN_AIR), "LOST"),
    ((True, False, M.MAV_STATE_EMERGENCY, False, M.MAV_LANDED_STATE_ON_GROUND), "CRASHED"),
    ((True, False, M.MAV_STATE_FLIGHT_TERMINATION, True, M.MAV_LANDED_STATE_IN_AIR), "CRASHED"),
    ((True, False, M.MAV_STATE_STANDBY, False, M.MAV_LANDED_STATE_ON_GROUND), "DISARMED"),
    ((True, False, M.MAV_STATE_ACTIVE, True, M.MAV_LANDED_STATE_ON_GROUND), "LANDED"),
    ((True, False, M.MAV_STATE_ACTIVE, True, M.MAV_LANDED_STATE_IN_AIR), "FLYING"),
    ((True, False, M.MAV_STATE_ACTIVE, True, M.MAV_LANDED_STATE_LANDING), "FLYING"),
    ((True, False, M.MAV_STATE_CRITICAL, True, M.MAV_LANDED_STATE_IN_AIR), "FAILSAFE"),
    ((True, False, M.MAV_STATE_ACTIVE, True, None), "ARMED"),
])
def test_vehicle_state(args, want):
    assert vehicle_state(*args) == want


def test_row_state_link_lost_and_alerts():
    ln = DroneLink(0, PORT + 20)
    try:
        now = time.monotonic()
        assert row(ln, {}, now)["state"] == "OFFLINE" and not link_lost(ln, now)
        ln.state.heartbeat_wall_s = ln.state.last_rx_wall_s = now - 0.2
        ln.state.system_status, ln.state.base_mode = M.MAV_STATE_EMERGENCY, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        r = row(ln, {}, now)
        assert r["state"] == "CRASHED" and r["system_status"] == M.MAV_STATE_EMERGENCY and r["armed"] is False
        assert row(ln, {}, now + LINK_LOST_S + 0.1)["state"] == "LOST"
        # STATUSTEXT severity CRITICAL or worse is kept as an alert (chunked or not)
        for sev, text in ((M.MAV_SEVERITY_INFO, "Armed"), (M.MAV_SEVERITY_CRITICAL, "CRASH: hit ground at 5.2 m/s")):
            msg = M.MAVLink_statustext_message(sev, text.encode(), 0, 0)
            ln._statustext(msg)
        assert [(sev, text) for _, sev, text in ln.alerts] == [(M.MAV_SEVERITY_CRITICAL,
                                                                 "CRASH: hit ground at 5.2 m/s")]
    finally:
        ln.close()


def test_rows_keep_the_json_field_order():
    from gcs.status import JSON_FIELDS

    ln = DroneLink(1, PORT + 20)
    try:
        assert tuple(row(ln, {})) == JSON_FIELDS
    finally:
        ln.close()
