"""Offboard trajectory setpoints (Autopilot.set_position_target) on the in-process Simulation:
PX4 trajectory_setpoint semantics, validation, streaming rules, cascade step responses."""

from __future__ import annotations

import math

import numpy as np
import pytest

from simulator.autopilot.api import MavResult
from simulator.autopilot.autopilot import SP_KIND_ATTITUDE, SP_KIND_TRAJECTORY
from simulator.autopilot.modes import FlightMode, MainMode
from simulator.sim import Simulation

NAN = math.nan
N3 = (NAN, NAN, NAN)


def airborne(n: int = 1, alt_m: float = 5.0) -> Simulation:
    s = Simulation(n)
    for i in range(n):
        assert s.autopilot.arm(i).ok
        assert s.autopilot.takeoff(i, alt_m).ok
    s.run_for(alt_m / 1.5 + 3.0)
    assert np.all(s.autopilot.mode == FlightMode.HOLD)
    return s


def stream(s: Simulation, seconds: float, pos=N3, vel=N3, acc=N3, yaw=NAN, rate=NAN, log=None) -> None:
    ap = s.autopilot
    for _ in range(int(round(seconds / 0.02))):
        assert ap.set_position_target(0, s.t_s, pos, vel, acc, yaw, rate).ok
        s.run_for(0.02)
        if log is not None:
            log.append((s.t_s, *s.physics.pos_ned_m[0], *s.physics.vel_ned_mps[0]))


def offboard_holding(s: Simulation) -> np.ndarray:
    p0 = s.physics.pos_ned_m[0].copy()
    stream(s, 0.4, pos=tuple(p0))
    assert s.autopilot.set_mode(0, MainMode.OFFBOARD, 0).ok
    stream(s, 1.0, pos=tuple(p0))
    return p0


def step_metrics(t: np.ndarray, y: np.ndarray, target: float, band: float = 0.05) -> tuple[float, float]:
    """(overshoot fraction, settle time into +-band*target)."""
    over = (y.max() - target) / target
    out = np.flatnonzero(np.abs(y - target) > band * abs(target))
    return over, (t[out[-1] + 1] - t[0]) if out.size else 0.0


@pytest.mark.parametrize(("pos", "vel", "acc", "yaw", "rate", "why"), [
    (N3, N3, N3, 0.0, NAN, "no position"),
    ((math.inf, 0, 0), N3, N3, NAN, NAN, "not finite"),
    ((0, 0, 0), (math.inf, 0, 0), N3, NAN, NAN, "not finite"),
    ((0, NAN, 0), N3, N3, NAN, NAN, "come together"),
    (N3, (1, 0, NAN), N3, NAN, NAN, "every axis"),
    (N3, (31.0, 0, 0), N3, NAN, NAN, "velocity"),
    (N3, N3, (0, 0, -60.0), NAN, NAN, "acceleration"),
    ((2e5, 0, 0), N3, N3, NAN, NAN, "position"),
    ((0, 0, -5), N3, N3, NAN, 25.0, "yaw rate"),
    ((0, 0, -5), N3, N3, 20.0, NAN, "yaw"),
    (("a", 0, 0), N3, N3, NAN, NAN, "not numbers"),
    ((0, 0), N3, N3, NAN, NAN, "3 components"),
])
def test_bad_trajectory_setpoints_are_refused_counted_and_never_applied(pos, vel, acc, yaw, rate, why):
    s = Simulation(1)
    ap = s.autopilot
    before = (ap.sp_pos.copy(), ap.sp_rx_t_s.copy(), ap.sp_kind.copy())
    r = ap.set_position_target(0, 0.0, pos, vel, acc, yaw, rate)
    assert r.result == MavResult.DENIED and why in r.reason
    assert ap.rejected_setpoints[0] == 1
    np.testing.assert_array_equal(ap.sp_pos, before[0])
    np.testing.assert_array_equal(ap.sp_rx_t_s, before[1])
    np.testing.assert_array_equal(ap.sp_kind, before[2])


@pytest.mark.parametrize(("pos", "vel", "acc"), [
    ((1, 2, -3), N3, N3),  # position
    (N3, (1, 0, 0), N3),  # velocity
    ((1, 2, -3), (1, 0, 0), N3),  # position + velocity feed-forward
    ((1, 2, -3), (1, 0, 0), (0, 0.5, 0)),  # + acceleration feed-forward
    (N3, N3, (0.5, 0, 0)),  # acceleration alone
    ((NAN, NAN, -3), (1, 1, NAN), N3),  # velocity xy at a held altitude (MAVSDK style)
])
def test_supported_combinations_are_accepted(pos, vel, acc):
    s = Simulation(1)
    assert s.autopilot.set_position_target(0, 0.0, pos, vel, acc, NAN, NAN).ok
    assert s.autopilot.sp_kind[0] == SP_KIND_TRAJECTORY


def test_velocity_step_tracked_without_overshoot():
    s = airborne()
    p0 = offboard_holding(s)
    log: list = []
    stream(s, 6.0, pos=(NAN, NAN, p0[2]), vel=(2.0, 0.0, NAN), log=log)
    a = np.array(log)
    over, settle = step_metrics(a[:, 0], a[:, 4], 2.0)
    print(f"2 m/s velocity step: overshoot {100 * over:.1f} %, settle (5 %) {settle:.2f} s")
    assert over <= 0.10 and settle < 3.0
    assert abs(a[-1, 4] - 2.0) < 0.05 and np.abs(a[:, 3] - p0[2]).max() < 0.1  # altitude held


def test_position_step_settles_with_little_overshoot():
    s = airborne()
    p0 = offboard_holding(s)
    log: list = []
    stream(s, 10.0, pos=(p0[0] + 5.0, p0[1], p0[2]), log=log)
    a = np.array(log)
    over, settle = step_metrics(a[:, 0], a[:, 1] - p0[0], 5.0)
    print(f"5 m position step: overshoot {100 * over:.1f} %, settle (5 %) {settle:.2f} s")
    assert over <= 0.10 and settle < 6.0
    assert abs(a[-1, 1] - p0[0] - 5.0) < 0.1


def test_yaw_and_yaw_rate_and_heading_kept():
    from simulator.physics import quaternion as quat
    s = airborne()
    p0 = offboard_holding(s)
    stream(s, 3.0, pos=tuple(p0), yaw=1.0)
    assert abs(float(quat.yaw(s.physics.quat_wxyz[0])) - 1.0) < 0.05
    stream(s, 2.0, pos=tuple(p0))  # neither: the heading is kept
    assert abs(float(quat.yaw(s.physics.quat_wxyz[0])) - 1.0) < 0.05
    stream(s, 1.0, pos=tuple(p0), rate=0.5)
    y1 = float(quat.yaw(s.physics.quat_wxyz[0]))
    stream(s, 1.0, pos=tuple(p0), rate=0.5)  # turning at the commanded rate once spun up
    assert abs(float(quat.yaw(s.physics.quat_wxyz[0])) - y1 - 0.5) < 0.03


def test_loss_holds_then_lands_and_switching_kinds_keeps_offboard():
    s = airborne()
    ap = s.autopilot
    p0 = offboard_holding(s)
    q = (1.0, 0.0, 0.0, 0.0)
    for _ in range(25):  # switch to attitude setpoints in flight: still OFFBOARD, attitude path
        assert ap.set_attitude_target(0, s.t_s, 7, q, (0, 0, 0), ap.airframe.hover_thrust_01).ok
        s.run_for(0.02)
    assert ap.mode[0] == FlightMode.OFFBOARD and ap.sp_kind[0] == SP_KIND_ATTITUDE
    stream(s, 3.0, pos=tuple(p0))  # and back
    assert ap.mode[0] == FlightMode.OFFBOARD and ap.sp_kind[0] == SP_KIND_TRAJECTORY
    assert np.linalg.norm(s.physics.pos_ned_m[0] - p0) < 0.3
    s.run_for(ap.params[0]["COM_OF_LOSS_T"] + 0.1)
    assert ap.mode[0] == FlightMode.HOLD
    s.run_for(ap.params[0]["COM_OBL_HOLD_T"] + 0.2)
    assert ap.mode[0] == FlightMode.LAND


def test_offboard_entry_needs_a_trajectory_stream():
    s = airborne()
    ap = s.autopilot
    assert ap.set_mode(0, MainMode.OFFBOARD, 0).result == MavResult.TEMPORARILY_REJECTED
    ap.set_param(0, "COM_OF_STRM_T", 0.3)
    assert ap.set_position_target(0, s.t_s, N3, (0, 0, 0), N3, NAN, NAN).ok
    s.run_for(0.1)
    assert ap.set_mode(0, MainMode.OFFBOARD, 0).result == MavResult.TEMPORARILY_REJECTED  # < COM_OF_STRM_T
    stream(s, 0.4, vel=(0, 0, 0))
    assert ap.set_mode(0, MainMode.OFFBOARD, 0).ok


def test_set_position_targets_equals_scalar_calls():
    n = 40
    sims = [airborne(n), airborne(n)]
    r = np.random.default_rng(4)
    for step in range(6):
        idx = r.permutation(n)[:30]
        vals = r.normal(0, 3, (30, 11))
        vals[r.random((30, 11)) < 0.3] = np.nan
        vals[3, 4] = np.inf
        vals[4, 5] = 40.0
        vals[5, :9] = np.nan
        vals[6, 10] = 30.0
        a = sims[0].autopilot
        want = [a.set_position_target(int(i), a.t_s, v[0:3], v[3:6], v[6:9], v[9], v[10]).result
                for i, v in zip(idx, vals, strict=True)]
        got = sims[1].autopilot.set_position_targets(idx, sims[1].autopilot.t_s, vals[:, 0:3], vals[:, 3:6],
                                                     vals[:, 6:9], vals[:, 9], vals[:, 10])
        assert got.tolist() == [int(w) for w in want]
        assert 0 < sum(w == MavResult.ACCEPTED for w in want) < 30
        for s in sims:
            s.run_for(0.02 * (step + 1))
    a, b = sims[0].autopilot, sims[1].autopilot
    for name in ("sp_pos", "sp_vel", "sp_acc", "sp_yaw", "sp_yaw_rate", "sp_kind", "sp_rx_t_s",
                 "sp_stream_start_t_s", "rejected_setpoints"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def test_trajectory_kernel_equals_numpy_reference():
    """Trajectory rows (NaN mixes, feed-forwards, saturated limits) beside position-mode rows: the
    compiled cascade equals the numpy reference bit for bit."""
    from simulator.autopilot import position as position_mod
    from simulator.autopilot.params import FleetParams, ParamStore
    from simulator.autopilot.position import PositionController

    n = 300
    stores = [ParamStore(position_mod.PARAM_DEFS) for _ in range(n)]
    for i in range(0, n, 7):
        stores[i].set("MPC_XY_VEL_MAX", 3.0)
    outs = []
    for compiled in (True, False):
        pc = PositionController(n, 1.5, 9.81, 40.0, FleetParams(stores))
        pc.compiled = compiled
        r = np.random.default_rng(8)
        res = []
        for _ in range(20):
            pos = r.normal(0, 20, (n, 3))
            vel = r.normal(0, 3, (n, 3))
            sp = pos + r.normal(0, 1, (n, 3)) * r.choice([0.1, 5.0, 100.0], (n, 1))
            traj = r.random(n) < 0.6
            kind = r.integers(0, 4, n)  # 0 pos, 1 vel, 2 pos+vel, 3 acc
            vff = np.where(((kind == 1) | (kind == 2))[:, None], r.normal(0, 6, (n, 3)), np.nan)
            aff = np.where((r.random(n) < 0.3) | (kind == 3), 1.0, np.nan)[:, None] * r.normal(0, 3, (n, 3))
            sp_t = np.where(((kind == 0) | (kind == 2))[:, None], sp, np.nan)
            sp_t[kind == 1, 2] = sp[kind == 1, 2]  # velocity xy at a held altitude
            vff[kind == 1, 2] = np.nan
            pos_sp = np.where(traj[:, None], sp_t, sp)
            vz = np.where(~traj & (r.random(n) < 0.2), 0.7, np.nan)
            climb = np.where(r.random(n) < 0.3, 1.5, np.inf)
            yaw = r.uniform(-4, 4, n)
            q, thr = pc.update(0.02, pos, vel, pos_sp, vz, climb, yaw, None, traj, vff, aff)
            assert np.isfinite(q).all() and np.isfinite(thr).all()
            res.append((q.copy(), thr.copy(), pc.vel_int.copy()))
        outs.append(res)
    for (qa, ta, ia), (qb, tb, ib) in zip(*outs, strict=True):
        np.testing.assert_array_equal(qa, qb)
        np.testing.assert_array_equal(ta, tb)
        np.testing.assert_array_equal(ia, ib)
