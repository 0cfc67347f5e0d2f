"""ESO + backstepping: disturbance estimate on a single-axis plant, step tracking, full controller."""

from __future__ import annotations

import numpy as np

from simulator.autopilot.attitude.eso import EsoAttitude, backstepping_accel, eso_step
from simulator.physics import quaternion as quat
from simulator.physics.airframe import Airframe

JX = 6.23e-3


def test_eso_converges_to_constant_disturbance_and_step_is_tracked() -> None:
    """J theta_dd = tau + d (d = 0.05 N m); closed loop with the paper's law, step of 0.3 rad."""
    dt, d_true = 0.002, 0.05
    theta, omega = 0.0, 0.0
    w_hat, d_hat, tau = np.zeros(1), np.zeros(1), 0.0
    c1, c2, wo = 10.0, 25.0, 40.0
    log = []
    for _ in range(2000):
        w_hat, d_hat = eso_step(w_hat, d_hat, np.array([omega]), 0.0, np.array([tau / JX]), wo, dt)
        e = theta - 0.3
        acc = backstepping_accel(np.array([e]), np.array([omega]), np.array([-c1 * e]), np.array([-c1 * omega]),
                                 0.0, d_hat, c2)
        tau = float(JX * acc[0])
        omega += dt * (tau + d_true) / JX
        theta += dt * omega
        log.append((theta, d_hat[0] * JX))
    assert abs(log[-1][1] - d_true) < 1e-3  # estimate in N m
    assert abs(log[-1][0] - 0.3) < 2e-3  # no steady-state error despite d
    assert max(x[0] for x in log) < 0.36  # modest overshoot


def test_controller_rejects_torque_disturbance_on_rigid_body() -> None:
    af = Airframe()
    params = {d.name: d.default for d in EsoAttitude.PARAM_DEFS}
    ctl = EsoAttitude(2, af, params)
    J = np.asarray(af.inertia_diag_kgm2)
    d = np.array([[0.03, -0.02, 0.005], [0.0, 0.0, 0.0]])
    q = np.tile([1.0, 0.0, 0.0, 0.0], (2, 1))
    om = np.zeros((2, 3))
    q_sp = quat.from_euler(np.array([0.2, 0.0]), np.array([0.0, -0.1]), np.array([0.0, 0.3]))
    dt = 0.002
    for _ in range(2500):
        tau = ctl.update(dt, q_sp, np.zeros((2, 3)), np.zeros((2, 3), dtype=bool), q, om)
        om_dot = (tau + d - np.cross(om, J * om)) / J
        om = om + dt * om_dot
        q = quat.normalize(quat.multiply(q, quat.from_rotvec(om * dt)))
    assert np.all(quat.angle_between(q, q_sp) < 0.01)
    np.testing.assert_allclose(ctl.telemetry()["eso_disturbance_Nm"], d, atol=2e-3)


def test_rate_only_axis_tracks_rate() -> None:
    af = Airframe()
    ctl = EsoAttitude(1, af, {d.name: d.default for d in EsoAttitude.PARAM_DEFS})
    J = np.asarray(af.inertia_diag_kgm2)
    q, om = np.array([[1.0, 0, 0, 0]]), np.zeros((1, 3))
    ro = np.array([[False, False, True]])
    for _ in range(1000):
        tau = ctl.update(0.002, q, np.array([[0.0, 0.0, 0.5]]), ro, q, om)
        om = om + 0.002 * (tau - np.cross(om, J * om)) / J
        q = quat.normalize(quat.multiply(q, quat.from_rotvec(om * 0.002)))
    assert abs(om[0, 2] - 0.5) < 0.01
    assert EsoAttitude.param_id == 2 and all(len(d.name) <= 16 for d in EsoAttitude.PARAM_DEFS)


def test_compiled_update_equals_numpy_reference() -> None:
    """The compiled ESO + backstepping loop is bit-identical to the numpy reference: random attitudes
    and rates, rate-only axes, per-drone gains, saturated torques, a reset in the middle."""
    from simulator.autopilot.params import FleetParams, ParamStore

    n = 150
    stores = [ParamStore(EsoAttitude.PARAM_DEFS) for _ in range(n)]
    for i in range(0, n, 5):
        stores[i].set("ESO_WO", 80.0)
        stores[i].set("ESO_C1_Y", 2.0)
        stores[i].set("ESO_TAU_RP", 0.2)
    ctls = [EsoAttitude(n, Airframe(), FleetParams(stores)) for _ in range(2)]
    ctls[1].compiled = False
    rng = np.random.default_rng(4)
    for step in range(50):
        q_sp = quat.normalize(rng.normal(size=(n, 4)))
        q = quat.normalize(rng.normal(size=(n, 4)))
        q[:3] = q_sp[:3]  # zero error: the small-angle branch of the rotation vector
        rate_sp = rng.normal(0, 2, (n, 3))
        omega = rng.normal(0, 3, (n, 3))
        rate_only = rng.random((n, 3)) < 0.25
        outs = [c.update(0.002, q_sp, rate_sp, rate_only, q, omega) for c in ctls]
        np.testing.assert_array_equal(outs[0], outs[1])
        if step == 20:
            for c in ctls:
                c.reset(np.arange(n) % 4 == 1)
    for name in ("w_hat", "d_hat", "u_prev", "started"):
        np.testing.assert_array_equal(getattr(ctls[0], name), getattr(ctls[1], name))
