"""LQR racer (paper 001): gains, observer, reference, repulsion, setpoints, closed loop on the course."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from fleet.controllers.base import REGISTRY, Neighbour, Observation, VehicleInfo, step_group
from fleet.controllers.lqr_model import RigidBody, cross3, dynamics
from fleet.controllers.lqr_race import (
    HeadingObserver,
    LqrParamError,
    LqrRaceController,
    design,
    repulsion,
    ring_reference,
    validate_params,
)
from simulator.physics import quaternion as quat
from simulator.worlds.rings import RingWorld, load_ring_config

ROOT = Path(__file__).resolve().parents[2]
BODY = RigidBody()
MAX_THRUST_N = 4 * 5.3e-6 * 1100.0**2  # default airframe, ~25.7 N
VEH = VehicleInfo(BODY.mass_kg, MAX_THRUST_N)
RING = np.array([10.0, 0.0, -3.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0])  # at 10 m north, facing north


def obs_at(pos, t=0.0, yaw=0.0, ring: np.ndarray | None = RING) -> Observation:
    o = Observation(t, 0, np.asarray(pos, float), np.zeros(3), quat.from_euler_one(0.0, 0.0, yaw), np.zeros(3))
    if ring is not None:
        o.sensors["next_ring"] = ring
    return o


def test_registered_and_params_validated() -> None:
    assert REGISTRY["lqr_race"] is LqrRaceController
    p = validate_params({"eta": 1, "speed_mps": 2.0})
    assert p["eta"] == 1.0 and p["zeta"] == 0.1 and p["r_torque"] == 100.0
    with pytest.raises(LqrParamError, match="controller.etta: unknown"):
        validate_params({"etta": 1.0})
    with pytest.raises(LqrParamError, match="controller.rho: -1.0 outside"):
        validate_params({"rho": -1.0})
    with pytest.raises(LqrParamError, match="controller.lqr_design"):
        validate_params({"lqr_design": "magic"})


@pytest.mark.parametrize("weights", [{}, {"eta": 10.0}, {"zeta": 10.0, "r_torque": 10.0}, {"rho": 5.0}])
def test_closed_loop_and_observer_stable(weights: dict) -> None:
    p = validate_params(weights)
    d = design(BODY, p)
    A, B, C, K, L = d["A"], d["B"], d["C"], d["K"], d["L"]
    assert np.max(np.linalg.eigvals(A - B @ K).real) < -1e-3  # A - BK Hurwitz
    assert np.max(np.linalg.eigvals(A - L @ C).real) < -1e-3  # A - LC Hurwitz
    dt = p["control_dt_s"]
    assert np.max(np.abs(np.linalg.eigvals(d["Ad"] - d["Bd"] @ K))) < 1.0  # sampled loop Schur
    assert np.max(np.abs(np.linalg.eigvals(d["Ad"] @ (np.eye(12) - L @ C * dt)))) < 1.0


def test_continuous_gain_sampled_at_control_rate_can_be_unstable() -> None:
    """Why the default design is discrete: the CARE gain with cheap torque, held for 20 ms."""
    d = design(BODY, validate_params({"lqr_design": "continuous", "r_torque": 50.0}))
    assert np.max(np.abs(np.linalg.eigvals(d["Ad"] - d["Bd"] @ d["K"]))) > 1.0
    d = design(BODY, validate_params({"r_torque": 50.0}))
    assert np.max(np.abs(np.linalg.eigvals(d["Ad"] - d["Bd"] @ d["K"]))) < 1.0


def test_observer_converges_from_wrong_state_with_noise() -> None:
    """Nonlinear plant (RK4) under a small known input at yaw 1 rad; noisy p and Euler readings."""
    p = validate_params({})
    d = design(BODY, p)
    obs = HeadingObserver(d["A"], d["B"], d["C"], d["L"])
    dt, rng = 0.02, np.random.default_rng(1)
    x = np.zeros(12)
    x[0:3], x[8] = [5.0, -2.0, -3.0], 1.0
    x_hat = x.copy()
    x_hat[0:3] += [2.0, -1.5, 1.0]
    x_hat[3:6] += [1.0, 1.0, -0.5]
    x_hat[6:9] += [0.1, -0.1, 0.3]
    err0 = np.linalg.norm(x_hat[0:3] - x[0:3])
    u_e = np.array([BODY.hover_thrust_N, 0, 0, 0])
    errs = []
    for k in range(int(15.0 / dt)):
        t = k * dt
        du = np.array([0.3 * math.cos(0.5 * t), 2e-4 * math.cos(t), 2e-4 * math.cos(1.3 * t), 1e-5 * math.cos(0.7 * t)])
        y = np.r_[x[0:3] + rng.normal(0, 0.05, 3), x[6:9] + rng.normal(0, 0.005, 3)]
        x_hat = obs.correct(x_hat, y, dt)
        errs.append(np.linalg.norm(x_hat[0:3] - x[0:3]))
        for _ in range(4):  # plant: 4 RK4 substeps
            h = dt / 4
            f = lambda z, u=u_e + du: dynamics(z, u, BODY)  # noqa: E731
            k1 = f(x)
            k2 = f(x + h / 2 * k1)
            k3 = f(x + h / 2 * k2)
            k4 = f(x + h * k3)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        x_hat = obs.predict(x_hat, du, dt)
    assert errs[0] > 0.8 * err0  # the start really was wrong
    assert np.mean(errs[-100:]) < 0.1
    assert np.linalg.norm(x_hat[3:6] - x[3:6]) < 0.2
    assert abs(x_hat[8] - x[8]) < 0.05


def test_ring_reference_track_and_align() -> None:
    p = validate_params({})
    # on the axis 8 m upstream: carrot lookahead ahead, velocity along the normal, yaw to the normal
    p_ref, v_ref, yaw, aligning = ring_reference(np.array([2.0, 0.0, -3.0]), RING, p, False)
    assert not aligning and np.allclose(p_ref, [2.0 + p["lookahead_m"], 0.0, -3.0])
    assert np.allclose(v_ref, [p["speed_mps"], 0, 0]) and yaw == pytest.approx(0.0)
    # close to the ring: the carrot passes through it, capped at past_m beyond
    p_ref, *_ = ring_reference(np.array([9.5, 0.1, -3.0]), RING, p, False)
    assert p_ref[0] == pytest.approx(min(9.5 + p["lookahead_m"], 10.0 + p["past_m"])) and p_ref[0] > 10.0
    assert p_ref[1] == pytest.approx(0.0)  # lateral error corrected onto the axis
    # beside the ring plane, far off the axis: align mode, back upstream, no forward velocity
    p_ref, v_ref, _, aligning = ring_reference(np.array([9.8, 4.0, -3.0]), RING, p, False)
    assert aligning and p_ref[0] == pytest.approx(10.0 - p["upstream_m"]) and np.allclose(v_ref, 0.0)
    # a ring facing east rotates everything: yaw 90 deg, velocity east
    q = quat.from_euler_one(0.0, 0.0, math.pi / 2)
    ring_e = np.r_[0.0, 10.0, -3.0, q, 1.0, 3.0]
    p_ref, v_ref, yaw, _ = ring_reference(np.array([0.0, 2.0, -3.0]), ring_e, p, False)
    assert yaw == pytest.approx(math.pi / 2) and v_ref[1] == pytest.approx(p["speed_mps"])


def test_repulsion_zero_alone_and_pushes_away_from_predicted_neighbour() -> None:
    me = np.array([0.0, 0.0, -3.0])
    assert np.array_equal(repulsion(me, 1.0, [], 100.0, 8.0, 1.0), np.zeros(3))
    nb = Neighbour(1, 1.0, np.array([2.0, 0.0, -3.0]), np.zeros(3), np.zeros(7))
    f = repulsion(me, 1.0, [nb], 100.0, 8.0, 1.0)
    assert f[0] < 0 and np.allclose(f, [-100.0 / 4.0, 0.0, 0.0])
    # reported 6 m away 1 s ago, closing at 4 m/s: predicted 2 m away now
    nb = Neighbour(1, 0.0, np.array([6.0, 0.0, -3.0]), np.array([-4.0, 0.0, 0.0]), np.zeros(7))
    assert np.allclose(repulsion(me, 1.0, [nb], 100.0, 8.0, 1.0), [-25.0, 0.0, 0.0])
    far = Neighbour(1, 1.0, np.array([20.0, 0.0, -3.0]), np.zeros(3), np.zeros(7))
    assert np.array_equal(repulsion(me, 1.0, [far], 100.0, 8.0, 1.0), np.zeros(3))
    # the controller shifts its position reference away by kappa * dt / r^2
    c = LqrRaceController(0, 2, {}, VEH)
    c.update(obs_at([2.0, 0.0, -3.0]), [])
    ref_alone = c.x_ref[0:3].copy()
    c2 = LqrRaceController(0, 2, {}, VEH)
    c2.update(obs_at([2.0, 0.0, -3.0]), [Neighbour(1, 0.0, np.array([2.0, 1.0, -3.0]), np.zeros(3), np.zeros(7))])
    assert c2.x_ref[1] - ref_alone[1] == pytest.approx(-100.0 * 0.02 / 1.0)


def test_setpoint_hover_hold_block_and_metrics() -> None:
    c = LqrRaceController(0, 1, {}, VEH)
    sp = c.update(obs_at([0.0, 0.0, -3.0], ring=None), [])
    assert c.mode == "hold" and np.linalg.norm(sp.quat_wxyz) == pytest.approx(1.0)
    assert sp.thrust_01 == pytest.approx(BODY.hover_thrust_N / MAX_THRUST_N, abs=1e-6)
    assert np.allclose(sp.body_rates_radps, 0.0, atol=1e-9)
    sp = c.update(obs_at([0.0, 0.0, -3.0], t=0.02), [])
    assert c.mode == "track" and c.next_ring == 0
    w, x, y, z = sp.quat_wxyz
    pitch = math.asin(2 * (w * y - z * x))
    assert pitch < -1e-3  # nose down to fly north towards the ring
    assert 0.0 <= sp.thrust_01 <= 1.0
    b = c.block()
    assert b.shape == (7,) and np.allclose(b[0:3], [0.0, 0.0, -3.0], atol=1e-3) and b[6] == 0.0
    assert c.metrics()["steps"] == 0.0  # the controller reads no clock: its caller times it
    step_group(LqrRaceController, [c], [obs_at([0.0, 0.0, -3.0], t=0.04)], [[]])
    m = c.metrics()
    assert m["steps"] == 1.0 and m["compute_max_us"] > 0 and c.compute_times_ns().shape == (1,)
    assert c.cpu_times_ns().shape == (1,)


def fly_course(params: dict, seed: int, t_end: float = 90.0) -> tuple[RingWorld, LqrRaceController, float]:
    """Nonlinear 12-state plant (RK4, one 20 ms step per control step) with an autopilot-like
    attitude loop (P 7/s on the attitude error + rate feed-forward, rate P 20/s, limits 4 rad/s;
    yaw 3/s, 8/s, 2 rad/s), noisy telemetry, through worlds/race10.toml. Returns the world,
    the controller and the mean position estimation error (m)."""
    world = RingWorld(load_ring_config(ROOT / "simulator" / "worlds" / "data" / "race10.toml"), 1, seed)
    rng = np.random.default_rng(seed)
    sp0 = world.spawn(rng)
    x = np.zeros(12)
    x[0:3], x[8] = sp0.pos_ned_m[0], sp0.yaw_rad[0]
    ctrl = LqrRaceController(0, 1, params, VEH)
    Jd = BODY.J.diagonal()
    att_p, rate_p, rate_max = np.array([7.0, 7.0, 3.0]), np.array([20.0, 20.0, 8.0]), np.array([4.0, 4.0, 2.0])
    dt, t, est = 0.02, 0.0, []
    world.step(0.0, dt, x[None, 0:3], x[None, 3:6])
    while t < t_end and world.racing[0]:
        q = quat.from_euler_one(*x[6:9])
        o = Observation(
            t, 0, x[0:3] + rng.normal(0, 0.05, 3), x[3:6], _qmul(q, np.r_[1.0, rng.normal(0, 0.0025, 3)]), x[9:12]
        )
        ring = world.sensors(t, x[None, 0:3], x[None, 3:6], rng).get("next_ring", {}).get(0)
        if ring is not None:
            o.sensors["next_ring"] = ring
        sp = step_group(LqrRaceController, [ctrl], [o], [[]])[0]  # timed, as the runners do
        est.append(np.linalg.norm(ctrl.x_hat[0:3] - x[0:3]))

        def f(z: np.ndarray, sp=sp) -> np.ndarray:
            err = _rotvec(_qmul(_qconj(quat.from_euler_one(*z[6:9])), sp.quat_wxyz))
            rate_cmd = np.clip(att_p * err + sp.body_rates_radps, -rate_max, rate_max)
            w = z[9:12]
            tau = Jd * rate_p * (rate_cmd - w) + cross3(w, Jd * w)
            return dynamics(z, np.r_[sp.thrust_01 * MAX_THRUST_N, tau], BODY)

        k1 = f(x)
        k2 = f(x + dt / 2 * k1)
        k3 = f(x + dt / 2 * k2)
        k4 = f(x + dt * k3)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        t += dt
        if x[2] > 0.0:  # ground: no sinking; touching it after take-off is a DNF
            x[2], x[5] = 0.0, min(x[5], 0.0)
            if t > 2.0:
                world.mark_dnf(0, "ground")
        world.step(t, dt, x[None, 0:3], x[None, 3:6])
    return world, ctrl, float(np.mean(est))


def _qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )


def _qconj(q: np.ndarray) -> np.ndarray:
    return np.array([q[0], -q[1], -q[2], -q[3]])


def _rotvec(q: np.ndarray) -> np.ndarray:
    q = -q if q[0] < 0 else q
    s = float(np.linalg.norm(q[1:]))
    return 2.0 * q[1:] if s < 1e-12 else 2.0 * math.atan2(s, q[0]) * q[1:] / s


def test_closed_loop_single_drone_completes_default_course() -> None:
    world, ctrl, est_err = fly_course({}, seed=3)
    m = world.metrics()["drones"][0]
    assert m["finished"], m
    assert m["rings_passed"] == 10
    assert 40.0 < m["time_s"] < 75.0
    assert m["max_pass_offset_m"] < 0.7  # every ring passed well inside its 1 m radius
    assert est_err < 0.2  # the paper reports ~0.1 m
    assert ctrl.metrics()["compute_p50_us"] < 10_000.0  # the paper's 10 ms real-time budget


def test_scenario_files_validate_against_schema() -> None:
    from fleet.controllers.lqr_race import params_for_drone
    from fleet.scenario import load_scenario

    single = load_scenario(ROOT / "scenarios" / "race_single.toml")
    assert single.world.kind == "rings" and len(single.world.params["rings"]) == 10
    p = validate_params(single.controller.params)
    assert (p["eta"], p["zeta"], p["rho"], p["r_torque"]) == (0.1, 0.1, 1.0, 100.0)
    three = load_scenario(ROOT / "scenarios" / "race3.toml")
    assert three.fleet.n_drones == 3
    cfgs = [params_for_drone(three.controller.params, i) for i in range(3)]
    assert [c["name"] for c in cfgs] == ["Qwak", "Wark", "Kupo"]
    assert cfgs[1]["zeta"] > cfgs[0]["zeta"] and cfgs[2]["rho"] > cfgs[0]["rho"]


def test_unknown_preset_rejected() -> None:
    with pytest.raises(LqrParamError, match="drone_presets"):
        validate_params({"drone_presets": "qwak,zork"})
