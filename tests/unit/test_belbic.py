"""BELBIC: step tracking on J theta'' = tau, learning-rate bound, vectorisation, registration."""

import math

import numpy as np
import pytest

from simulator.autopilot.attitude.belbic import PARAM_DEFS, BelbicAttitude, BelbicCore
from simulator.autopilot.params import ParamStore

J = 6.23e-3


class _Airframe:
    inertia_diag_kgm2 = (J, J, 1.12e-3)


def _defaults(**over):
    d = {p.name: p.default for p in PARAM_DEFS}
    d.update(over)
    return d


def _step_response(params, step=0.2, T=4.0, dt=0.002):
    core = BelbicCore((1, 1), params)
    th = om = 0.0
    hist, wmax = [], 0.0
    for _ in range(int(T / dt)):
        eb = core.step(np.array([[step - th]]), dt)[0, 0]
        tau = J * (params["BEL_OUT_K"] * eb - params["BEL_KD"] * om)
        om += tau / J * dt
        th += om * dt
        hist.append(th)
        wmax = max(wmax, float(np.abs(core.V).max()), float(np.abs(core.W).max()))
    return np.array(hist), wmax


def test_tracks_02_rad_step_with_bounded_weights():
    th, wmax = _step_response(_defaults())
    assert abs(th[-1] - 0.2) < 0.005
    assert th.max() < 0.2 * 1.25  # modest overshoot
    assert np.all(np.abs(th[-250:] - 0.2) < 0.01)  # settled for the last 0.5 s
    assert np.isfinite(wmax) and wmax < 10.0


def test_paper_literal_ofc_rule_diverges():
    with np.errstate(all="ignore"):
        th, wmax = _step_response(_defaults(BEL_W_RULE=1), T=1.0)
    assert not (np.isfinite(wmax) and wmax < 1e3 and abs(th[-1] - 0.2) < 0.05)


def test_learning_rate_bound_keeps_weights_bounded_with_huge_si():
    p = _defaults(BEL_ALPHA_V=10.0, BEL_ALPHA_W=10.0, BEL_KS1=1e4, BEL_KS2=1e4, BEL_I_MAX=100.0)
    core = BelbicCore((1, 3), p)
    rng = np.random.default_rng(0)
    for _ in range(2000):
        core.step(rng.uniform(-3, 3, (1, 3)), 0.002)
    assert np.all(np.isfinite(core.V)) and np.all(np.isfinite(core.W))
    assert np.abs(core.V).max() < 1.0 and np.abs(core.W).max() < 1.0
    # without the clip (LR_FRAC close to its max is still inside the bound); the output stays bounded
    assert np.all(np.abs(core.u_prev) < 1e6)


def test_vectorised_controller_matches_per_drone_and_registers():
    from simulator.autopilot.attitude.base import REGISTRY

    assert REGISTRY[1] is BelbicAttitude and BelbicAttitude.name == "belbic"
    assert all(len(d.name) <= 16 for d in PARAM_DEFS)
    ParamStore(PARAM_DEFS)  # names valid, unique
    n = 4
    store = ParamStore(PARAM_DEFS)
    ctl = BelbicAttitude(n, _Airframe(), store)
    singles = [BelbicAttitude(1, _Airframe(), store) for _ in range(n)]
    rng = np.random.default_rng(1)
    eul = rng.uniform(-0.3, 0.3, (n, 3))
    from fleet.control.accel_to_attitude import euler_zyx_to_quat_wxyz

    q_sp = euler_zyx_to_quat_wxyz(eul[:, 0], eul[:, 1], eul[:, 2])
    q = np.tile([1.0, 0, 0, 0], (n, 1))
    om = rng.normal(0, 0.1, (n, 3))
    rate_only = np.zeros((n, 3), bool)
    rate_only[2, 2] = True
    rate_sp = np.zeros((n, 3))
    rate_sp[2, 2] = 0.5
    for _ in range(5):
        tau = ctl.update(0.002, q_sp, rate_sp, rate_only, q, om)
        for i, s in enumerate(singles):
            t1 = s.update(0.002, q_sp[i:i + 1], rate_sp[i:i + 1], rate_only[i:i + 1], q[i:i + 1], om[i:i + 1])
            np.testing.assert_allclose(tau[i], t1[0], rtol=1e-12, atol=1e-15)
    # rate-only axis: plain rate P loop
    assert tau[2, 2] == pytest.approx(1.12e-3 * 20.0 * (0.5 - om[2, 2]))
    # positive roll error -> positive roll torque
    assert np.sign(tau[0, 0]) == np.sign(eul[0, 0])
    ctl.reset(np.array([True, False, False, False]))
    assert np.all(ctl.core.V[0] == 0) and np.any(ctl.core.V[1] != 0)


def test_yaw_error_wraps():
    ctl = BelbicAttitude(1, _Airframe(), _defaults(BEL_KD=0.0))
    from fleet.control.accel_to_attitude import euler_zyx_to_quat_wxyz

    q_sp = euler_zyx_to_quat_wxyz(0.0, 0.0, math.pi - 0.05)[None]
    q = euler_zyx_to_quat_wxyz(0.0, 0.0, -math.pi + 0.05)[None]
    ctl.update(0.002, q_sp, np.zeros((1, 3)), np.zeros((1, 3), bool), q, np.zeros((1, 3)))
    assert ctl.last_error[0, 2] == pytest.approx(-0.1)


@pytest.mark.parametrize("rule", [0, 1])
def test_compiled_update_equals_numpy_reference(rule):
    """The compiled BELBIC loop (euler arithmetic and the whole learning law in numba, numpy's
    arctan2/arcsin) is bit-identical to the numpy reference over many steps, with rate-only axes,
    large errors that wrap, and non-finite inputs."""
    n = 200
    rng = np.random.default_rng(rule)
    store = _defaults(BEL_W_RULE=rule)
    ctls = [BelbicAttitude(n, _Airframe(), store) for _ in range(2)]
    ctls[1].compiled = False
    for step in range(60):
        q_sp = rng.normal(size=(n, 4))
        q = rng.normal(size=(n, 4))
        q_sp[0] = (1.0, 0.0, 0.0, 0.0)
        q[0] = (1.0, 0.0, 0.0, 0.0)
        rate_sp = rng.normal(0, 2, (n, 3))
        omega = rng.normal(0, 2, (n, 3))
        rate_only = rng.random((n, 3)) < 0.2
        if step == 7:
            q[3, 1] = np.nan
            rate_sp[4, 2] = np.inf
        outs = [c.update(0.002, q_sp, rate_sp, rate_only, q, omega) for c in ctls]
        np.testing.assert_array_equal(outs[0], outs[1])
        np.testing.assert_array_equal(ctls[0].last_error, ctls[1].last_error)
        np.testing.assert_array_equal(ctls[0].last_output, ctls[1].last_output)
        if step == 30:
            for c in ctls:
                c.reset(np.arange(n) % 3 == 0)
    for name in ("V", "W", "integ", "u_prev"):
        np.testing.assert_array_equal(getattr(ctls[0].core, name), getattr(ctls[1].core, name))
