"""Autopilot logic on the in-process Simulation (no sockets): modes, offboard rules, failsafes."""

from __future__ import annotations

import math

import numpy as np

from simulator.autopilot.api import MavResult
from simulator.autopilot.modes import FlightMode, decode, decode_custom_mode, encode
from simulator.sim import Simulation

LEVEL = (1.0, 0.0, 0.0, 0.0)


def airborne(n: int = 1, alt_m: float = 5.0) -> Simulation:
    s = Simulation(n)
    for i in range(n):
        assert s.autopilot.arm(i).ok
        assert s.autopilot.takeoff(i, alt_m).ok
    s.run_for(alt_m / 1.5 + 3.0)
    assert np.all(s.autopilot.mode == FlightMode.HOLD)
    return s


def stream(s: Simulation, seconds: float, q=LEVEL, thrust: float | None = None) -> None:
    ap = s.autopilot
    thrust = ap.airframe.hover_thrust_01 if thrust is None else thrust
    for _ in range(int(seconds / 0.02)):
        for i in range(s.n):
            ap.set_attitude_target(i, s.t_s, 7, q, (0, 0, 0), thrust)
        s.run_for(0.02)


def test_px4_mode_encoding_round_trip():
    for m in FlightMode:
        cm = encode(m)
        assert decode_custom_mode(cm) == m
    assert encode(FlightMode.OFFBOARD) == 6 << 16
    assert decode(4, 0) == FlightMode.HOLD  # AUTO with no sub mode is Hold, as on PX4
    assert decode(5, 0) is None  # ACRO: not flown here


def test_arming_checks_and_takeoff_needs_arming():
    s = Simulation(1)
    ap = s.autopilot
    r = ap.takeoff(0, 5.0)
    assert r.result == MavResult.DENIED and "not armed" in r.reason
    assert ap.arm(0).ok
    assert ap.takeoff(0, float("nan")).ok  # NaN altitude: MIS_TAKEOFF_ALT
    assert ap.takeoff(0, 1000.0).result == MavResult.DENIED


def test_offboard_needs_a_setpoint_stream_first():
    s = airborne()
    ap = s.autopilot
    assert ap.set_mode(0, 6, 0).result == MavResult.TEMPORARILY_REJECTED  # no setpoint at all (PX4 too)
    ap.set_param(0, "COM_OF_STRM_T", 0.3)  # our stricter option: a 0.3 s stream first
    stream(s, 0.1)
    assert ap.set_mode(0, 6, 0).result == MavResult.TEMPORARILY_REJECTED  # streamed 0.1 s < COM_OF_STRM_T
    stream(s, 0.4)
    assert ap.set_mode(0, 6, 0).ok
    assert ap.mode[0] == FlightMode.OFFBOARD


def test_bad_setpoints_are_refused_counted_and_never_applied():
    s = airborne()
    ap = s.autopilot
    for bad in (dict(q=(math.nan, 0, 0, 0), thrust=0.5), dict(q=(2.0, 0, 0, 0), thrust=0.5),
                dict(q=LEVEL, thrust=1.5), dict(q=LEVEL, thrust=math.inf)):
        r = ap.set_attitude_target(0, s.t_s, 7, bad["q"], (0, 0, 0), bad["thrust"])
        assert r.result == MavResult.DENIED
    r = ap.set_attitude_target(0, s.t_s, 0, LEVEL, (math.nan, 0, 0), 0.5)
    assert r.result == MavResult.DENIED
    assert ap.rejected_setpoints[0] == 5
    assert ap.sp_rx_t_s[0] == -np.inf  # nothing stored


def test_setpoint_loss_holds_then_lands_then_disarms():
    s = airborne()
    ap = s.autopilot
    stream(s, 0.5)
    assert ap.set_mode(0, 6, 0).ok
    stream(s, 1.0)
    t_stop = s.t_s
    s.run_for(0.7)
    assert ap.mode[0] == FlightMode.HOLD and ap.in_air_hold_failsafe[0]
    hold_pos = s.physics.pos_ned_m[0].copy()
    s.run_for(2.0)
    assert np.linalg.norm(s.physics.pos_ned_m[0] - hold_pos) < 0.5  # it held
    s.run_for(1.5)
    assert ap.mode[0] == FlightMode.LAND
    assert s.t_s - t_stop > 3.0
    s.run_for(15.0)
    assert s.physics.landed[0] and not ap.armed[0]
    texts = [t for (_, _, t) in ap.events]
    assert any("offboard lost" in t for t in texts) and any("auto-disarmed" in t for t in texts)


def test_offboard_attitude_setpoint_is_tracked_and_tilt_clamped():
    s = airborne()
    ap = s.autopilot
    stream(s, 0.5)
    assert ap.set_mode(0, 6, 0).ok
    roll = 0.2
    q = (math.cos(roll / 2), math.sin(roll / 2), 0.0, 0.0)
    stream(s, 1.0, q=q)
    from simulator.physics import quaternion as quat

    r, _, _ = quat.to_euler(s.physics.quat_wxyz[0])
    assert abs(r - roll) < 0.02
    big = 1.4  # 80 deg: clamped to OFFB_TILT_MAX (60 deg)
    stream(s, 0.3, q=(math.cos(big / 2), math.sin(big / 2), 0.0, 0.0))
    assert quat.tilt_rad(ap.q_sp[0]) <= math.radians(60.0) + 1e-9


def test_low_battery_returns_home_and_critical_lands():
    s = airborne()
    ap = s.autopilot
    ap.pos_sp[0] = [20.0, 0.0, -5.0]
    s.run_for(10.0)
    cap = ap.params[0]["BAT_CAP_MAH"]
    ap.battery.consumed_mah[0] = 0.86 * cap
    s.run_for(0.5)
    assert ap.mode[0] == FlightMode.RTL
    ap.battery.consumed_mah[0] = 0.95 * cap
    s.run_for(0.5)
    assert ap.mode[0] == FlightMode.LAND


def test_drone_collision_crashes_both_and_is_counted():
    s = Simulation(2)
    for i in range(2):
        s.autopilot.arm(i)
        s.autopilot.takeoff(i, 5.0)
    s.run_for(5.0)
    s.autopilot.pos_sp[0] = s.physics.pos_ned_m[1]  # fly drone 0 into drone 1
    s.run_for(8.0)
    m = s.metrics()
    assert m["collisions"] >= 1 and m["collision_events"][0]["kind"] == "drone"
    assert s.physics.crashed.all() and not s.autopilot.armed.any()


def test_scenario_used_as_world_brings_its_autopilot_table():
    from pathlib import Path

    from simulator.worlds.registry import load_world

    root = Path(__file__).resolve().parents[2]
    given = load_world(str(root / "scenarios" / "flock50.toml"))
    assert given.config["kind"] == "leader" and "[world]" in given.source
    assert given.autopilot["ATT_CTRL"] == 1
    assert load_world("flock").autopilot == {}


def test_position_kernel_equals_numpy_reference():
    """The compiled position cascade is bit-identical to the numpy reference (same seed, same
    states, per-drone parameters, landing overrides, climb limits, saturated tilts)."""
    from simulator.autopilot import position as position_mod
    from simulator.autopilot.params import FleetParams, ParamStore
    from simulator.autopilot.position import PositionController

    n = 300
    stores = [ParamStore(position_mod.PARAM_DEFS) for _ in range(n)]
    for i in range(0, n, 7):
        stores[i].set("MPC_XY_VEL_MAX", 3.0)
        stores[i].set("MPC_TILTMAX_DEG", 20.0)
    outs = []
    for compiled in (True, False):
        pc = PositionController(n, 1.5, 9.81, 40.0, FleetParams(stores))
        pc.compiled = compiled
        r = np.random.default_rng(5)
        res = []
        for _ in range(20):
            pos = r.normal(0, 20, (n, 3))
            vel = r.normal(0, 3, (n, 3))
            sp = pos + r.normal(0, 1, (n, 3)) * r.choice([0.1, 5.0, 100.0], (n, 1))
            vz = np.where(r.random(n) < 0.2, 0.7, np.nan)
            climb = np.where(r.random(n) < 0.3, 1.5, np.inf)
            yaw = r.uniform(-4, 4, n)
            q, thr = pc.update(0.02, pos, vel, sp, vz, climb, yaw)
            res.append((q.copy(), thr.copy(), pc.vel_int.copy()))
        outs.append(res)
    for (qa, ta, ia), (qb, tb, ib) in zip(*outs, strict=True):
        np.testing.assert_array_equal(qa, qb)
        np.testing.assert_array_equal(ta, tb)
        np.testing.assert_array_equal(ia, ib)


def test_set_attitude_targets_equals_scalar_calls():
    """The vectorised setpoint path stores exactly what k scalar set_attitude_target calls store,
    with the same rejections counted (bad norms, thrust, rates, NaN, ignored fields)."""
    n = 60
    sims = [airborne(n), airborne(n)]
    r = np.random.default_rng(2)
    for step in range(6):
        idx = r.permutation(n)[: 40]
        masks = r.choice([0, 7, 128, 128 | 7, 64, 1, 4], 40)
        q = r.normal(0, 1, (40, 4))
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        q[:5] *= r.uniform(0.9, 1.1, (5, 1))
        q[5, 2] = np.nan
        rates = r.normal(0, 8, (40, 3))
        rates[6, 0] = np.inf
        thr = r.uniform(-0.1, 1.1, 40)
        thr[7] = np.nan
        a = sims[0].autopilot
        want = [a.set_attitude_target(int(i), a.t_s, int(m), qq, rr, float(tt)).result
                for i, m, qq, rr, tt in zip(idx, masks, q, rates, thr, strict=True)]
        got = sims[1].autopilot.set_attitude_targets(idx, sims[1].autopilot.t_s, masks, q, rates, thr)
        assert got.tolist() == [int(w) for w in want]
        for s in sims:
            s.run_for(0.02 * (step + 1))
    a, b = sims[0].autopilot, sims[1].autopilot
    for name in ("sp_q", "sp_rates", "sp_thrust_01", "sp_mask", "sp_rx_t_s", "sp_stream_start_t_s",
                 "rejected_setpoints"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    np.testing.assert_array_equal(sims[0].physics.pos_ned_m, sims[1].physics.pos_ned_m)


def test_hold_after_a_long_offboard_flight_far_from_the_old_setpoint_holds_in_place():
    """The position cascade is not applied while OFFBOARD attitude setpoints fly the drone; its
    velocity integrator must not wind up against the stale position setpoint meanwhile, or the
    loss-failsafe HOLD starts with up to 3 m/s^2 of stored push (a soak saw two drones collide 2 s
    into such a HOLD)."""
    s = airborne()
    ap = s.autopilot
    stream(s, 0.5)
    assert ap.set_mode(0, 6, 0).ok
    roll = 0.15  # fly east, away from the takeoff setpoint, then hover there for 20 s
    stream(s, 3.0, q=(math.cos(roll / 2), math.sin(roll / 2), 0.0, 0.0),
           thrust=ap.airframe.hover_thrust_01 / math.cos(roll))
    for _ in range(int(20.0 / 0.02)):  # level hover with a little damping: a slow drift, far from pos_sp
        v = s.physics.vel_ned_mps[0]
        q = (1.0, -0.02 * float(np.clip(v[1], -5, 5)), 0.02 * float(np.clip(v[0], -5, 5)), 0.0)
        ap.set_attitude_target(0, s.t_s, 7, np.asarray(q) / np.linalg.norm(q), (0, 0, 0),
                               ap.airframe.hover_thrust_01 - 0.05 * float(np.clip(-v[2], -2, 2)))
        s.run_for(0.02)
    assert np.linalg.norm(s.physics.pos_ned_m[0, :2] - ap.pos_sp[0, :2]) > 5.0  # far from the stale setpoint
    s.run_for(0.7)  # the stream stops: the loss failsafe holds
    assert ap.mode[0] == FlightMode.HOLD
    hold_pos = s.physics.pos_ned_m[0].copy()
    s.run_for(2.5)
    assert np.linalg.norm(s.physics.pos_ned_m[0, :2] - hold_pos[:2]) < 0.5


def test_idle_position_cascade_skipped_without_changing_anything() -> None:
    """With every drone on OFFBOARD attitude setpoints the autopilot does not run the position
    cascade (nobody flies its output, its integrators are reset): the same states, bit for bit, as
    running it; also across a drone leaving OFFBOARD (HOLD) and coming back, and a crash-free
    wobbly stream of attitudes and thrusts."""
    sims = [airborne(4), airborne(4)]
    sims[1].autopilot.skip_idle_cascade = False
    rng = np.random.default_rng(3)
    for k in range(400):
        t = sims[0].t_s
        q = rng.normal([1.0, 0.0, 0.0, 0.0], 0.05, (4, 4))
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        thr = rng.uniform(0.4, 0.6, 4)
        for s in sims:
            ap = s.autopilot
            ap.set_attitude_targets(np.arange(4), t, np.full(4, 7), q, np.zeros((4, 3)), thr)
            if k in (20, 40):
                for i in range(4):
                    ap.set_mode(i, 6, 0)  # OFFBOARD
            if k == 200:
                ap.set_mode(2, 4, 3)  # drone 2 to HOLD (AUTO LOITER): the cascade runs again
            if k == 260:
                ap.set_mode(2, 6, 0)
            s.run_for(0.02)
        a, b = sims[0], sims[1]
        assert a.physics.pos_ned_m.tobytes() == b.physics.pos_ned_m.tobytes()
        assert a.physics.quat_wxyz.tobytes() == b.physics.quat_wxyz.tobytes()
        for attr in ("q_sp", "thrust_sp_N", "rate_sp", "mode"):
            assert getattr(a.autopilot, attr).tobytes() == getattr(b.autopilot, attr).tobytes(), (k, attr)
        assert a.autopilot.pos_ctrl.vel_int.tobytes() == b.autopilot.pos_ctrl.vel_int.tobytes()
    assert np.all(sims[0].autopilot.mode == FlightMode.OFFBOARD)


def test_set_attitude_targets_sorted_rows_and_duplicates():
    """Ascending rows (the batch runner's, checked distinct without a sort) and all-valid ticks
    (no rejection counted) store what the scalar calls store; repeated rows are refused, sorted or not."""
    import pytest

    n = 8
    sims = [airborne(n), airborne(n)]
    r = np.random.default_rng(5)
    for step in range(4):
        idx = np.arange(n) if step % 2 == 0 else np.sort(r.choice(n, 5, replace=False))
        k = idx.size
        q = r.normal(0, 1, (k, 4))
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        rates, thr = r.normal(0, 1, (k, 3)), r.uniform(0.2, 0.8, k)
        if step == 3:
            thr[0] = 2.0  # one rejected row
        a = sims[0].autopilot
        want = [a.set_attitude_target(int(i), a.t_s, 7, qq, rr, float(tt)).result
                for i, qq, rr, tt in zip(idx, q, rates, thr, strict=True)]
        got = sims[1].autopilot.set_attitude_targets(idx, sims[1].autopilot.t_s, 7, q, rates, thr)
        assert got.tolist() == [int(w) for w in want]
        for s in sims:
            s.run_for(0.02)
    for name in ("sp_q", "sp_rates", "sp_thrust_01", "sp_mask", "sp_rx_t_s", "rejected_setpoints"):
        assert getattr(sims[0].autopilot, name).tobytes() == getattr(sims[1].autopilot, name).tobytes(), name
    assert sims[1].autopilot.rejected_setpoints.sum() == 1
    for dup in ([0, 1, 1, 2], [2, 0, 2]):
        with pytest.raises(ValueError):
            sims[1].autopilot.set_attitude_targets(dup, 0.0, 7, np.tile(LEVEL, (len(dup), 1)), np.zeros((len(dup), 3)),
                                                   0.5)
