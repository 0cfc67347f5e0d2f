"""QuadPhysics: equilibrium, free fall, Euler's equation, ground contact, long-run drift, and the
numba kernel against a straightforward numpy implementation of the same step."""

import math

import numpy as np
import pytest
from numba import njit

from simulator.physics import quaternion as Q
from simulator.physics import rigid_body as RB
from simulator.physics.airframe import Airframe, default_airframe
from simulator.physics.mixer import Mixer
from simulator.physics.rigid_body import QuadPhysics
from simulator.physics.wind import Wind, WindConfig

AF = default_airframe()
G = AF.gravity_mps2
J = np.array(AF.inertia_diag_kgm2)


def hover_cmd(n: int = 1) -> np.ndarray:
    return np.full((n, 4), AF.hover_omega_radps)


def airborne(af: Airframe = AF, n: int = 1, z_m: float = -100.0, **kw) -> QuadPhysics:
    phys = QuadPhysics(af, n, **kw)
    for i in range(n):
        phys.reset_drone(i, [3.0 * i, 0.0, z_m])
    return phys


# ---- equilibrium and translation ----------------------------------------------------------------
def test_hover_equilibrium_holds():
    phys = airborne(n=2)
    phys.reset_drone(1, [5.0, 0.0, -20.0], yaw_rad=1.0)
    start = phys.pos_ned_m.copy()
    cmd = hover_cmd(2)
    for _ in range(2500):  # 5 s
        phys.step(cmd)
    assert phys.t_s == pytest.approx(5.0)
    np.testing.assert_allclose(phys.pos_ned_m, start, atol=1e-9)
    np.testing.assert_allclose(phys.vel_ned_mps, 0.0, atol=1e-9)
    np.testing.assert_allclose(phys.specific_force_body_mps2, [[0, 0, -G]] * 2, atol=1e-9)
    np.testing.assert_allclose(phys.thrust_N, AF.weight_N, rtol=1e-12)
    assert Q.yaw(phys.quat_wxyz[1]) == pytest.approx(1.0, abs=1e-9)
    assert not phys.landed.any()


def test_free_fall_without_drag_is_exact_and_accelerometer_reads_zero():
    af = AF.replace(drag_body_Ns_per_m=(0.0, 0.0, 0.0))
    phys = airborne(af, z_m=-100.0)
    phys.rotor_omega_radps[:] = 0.0
    cmd = np.zeros((1, 4))
    for _ in range(750):  # 1.5 s
        phys.step(cmd)
    t = phys.t_s
    assert phys.pos_ned_m[0, 2] == pytest.approx(-100.0 + 0.5 * G * t * t, abs=1e-9)
    assert phys.vel_ned_mps[0, 2] == pytest.approx(G * t, abs=1e-9)
    np.testing.assert_allclose(phys.specific_force_body_mps2[0], 0.0, atol=1e-12)


def test_linear_drag_gives_terminal_velocity():
    phys = airborne(z_m=-1e5)
    phys.rotor_omega_radps[:] = 0.0
    cmd = np.zeros((1, 4))
    for _ in range(15000):  # 30 s ~ 10 time constants m / c_z
        phys.step(cmd)
    assert phys.vel_ned_mps[0, 2] == pytest.approx(AF.weight_N / AF.drag_body_Ns_per_m[2], rel=1e-3)


def test_motor_lag_first_order():
    phys = airborne()
    phys.rotor_omega_radps[:] = 500.0
    tau_steps = round(AF.motor_tau_s / phys.dt_s)
    for _ in range(tau_steps):
        phys.step(np.full((1, 4), 900.0))
    np.testing.assert_allclose(
        phys.rotor_omega_radps,
        500.0 + 400.0 * (1 - math.exp(-tau_steps * phys.dt_s / AF.motor_tau_s)),
        rtol=1e-12,
    )
    phys.step(np.full((1, 4), 5000.0))  # saturates at omega_max: approaches it, never above
    assert np.all(phys.rotor_omega_radps < AF.omega_max_radps)
    for _ in range(500):
        phys.step(np.array([[5000.0, 10.0, 0.0, np.nan]]))  # above max, below idle, off, invalid
    np.testing.assert_allclose(
        phys.rotor_omega_radps[0], [AF.omega_max_radps, AF.omega_min_radps, 0, 0], atol=1e-6
    )


# ---- rotation ------------------------------------------------------------------------------------
@pytest.mark.parametrize("axis", [0, 1, 2])
def test_torque_step_response_matches_inertia(axis):
    phys = airborne()
    tau = np.zeros(3)
    tau[axis] = 0.02
    cmd = phys.mixer.wrench_to_rotor_cmd(np.array([AF.weight_N]), tau[None])
    phys.rotor_omega_radps[:] = cmd  # motors already at speed: torque is a clean step
    steps = 25
    for _ in range(steps):
        phys.step(cmd)
    t = steps * phys.dt_s
    expected = np.zeros(3)
    expected[axis] = tau[axis] / J[axis] * t
    np.testing.assert_allclose(phys.omega_body_radps[0], expected, rtol=1e-9, atol=1e-12)
    rpy = Q.to_euler(phys.quat_wxyz[0])
    assert rpy[axis] == pytest.approx(0.5 * tau[axis] / J[axis] * t * t, rel=1e-3)  # positive sense


def test_gyroscopic_coupling_symmetric_top():
    """Torque-free axisymmetric body (Jx = Jy): w_z constant, (w_x, w_y) precess at
    lambda = (Jx - Jz) / Jx * w_z, from the (J_y - J_z) w_y w_z terms of Euler's equation."""
    af = AF.replace(drag_body_Ns_per_m=(0.0, 0.0, 0.0))
    phys = airborne(af, z_m=-1e6)
    phys.rotor_omega_radps[:] = 0.0
    w0 = np.array([1.5, -0.7, 8.0])
    phys.omega_body_radps[0] = w0
    cmd = np.zeros((1, 4))
    for _ in range(1000):
        phys.step(cmd)
    lam = (J[0] - J[2]) / J[0] * w0[2]
    t = phys.t_s
    c, s = math.cos(lam * t), math.sin(lam * t)
    expected = [w0[0] * c + w0[1] * s, w0[1] * c - w0[0] * s, w0[2]]
    np.testing.assert_allclose(phys.omega_body_radps[0], expected, atol=1e-9)
    # one step from rest of the coupling: the first angular acceleration is -J^-1 (w x J w)
    phys.omega_body_radps[0] = w0
    phys.step(cmd)
    acc = (phys.omega_body_radps[0] - w0) / phys.dt_s
    np.testing.assert_allclose(acc, -np.cross(w0, J * w0) / J, rtol=2e-2)


def test_tumbling_keeps_unit_quaternion_and_angular_momentum():
    n = 8
    rng = np.random.default_rng(3)
    af = AF.replace(drag_body_Ns_per_m=(0.0, 0.0, 0.0))
    phys = airborne(af, n=n, z_m=-1e7)
    phys.rotor_omega_radps[:] = 0.0
    phys.quat_wxyz[:] = Q.normalize(rng.standard_normal((n, 4)))
    phys.omega_body_radps[:] = rng.uniform(-15, 15, (n, 3))
    L0 = Q.rotate_body_to_world(phys.quat_wxyz, J * phys.omega_body_radps)
    cmd = np.zeros((n, 4))
    worst = 0.0
    for k in range(50_000):  # 100 s of tumbling
        phys.step(cmd)
        if k % 500 == 0:
            worst = max(worst, np.abs(np.linalg.norm(phys.quat_wxyz, axis=1) - 1).max())
    assert worst < 1e-9
    L1 = Q.rotate_body_to_world(phys.quat_wxyz, J * phys.omega_body_radps)
    np.testing.assert_allclose(L1, L0, rtol=0, atol=1e-3 * np.abs(L0).max())


# ---- ground -------------------------------------------------------------------------------------
def test_gentle_landing_stays_on_ground_then_takes_off():
    phys = airborne(z_m=-0.3)
    phys.rotor_omega_radps[:] = 0.0
    idle = np.full((1, 4), AF.omega_min_radps)
    zs = []
    for _ in range(1500):
        phys.step(idle)
        zs.append(phys.pos_ned_m[0, 2])
    zs = np.array(zs)
    first = int(np.argmax(zs >= 0.0))
    assert 0 < first < 300
    assert np.all(zs <= 0.0)  # never below the ground
    np.testing.assert_array_equal(zs[first:], 0.0)  # no bounce
    assert phys.landed[0] and not phys.crashed[0]
    np.testing.assert_array_equal(phys.vel_ned_mps[0], 0.0)
    np.testing.assert_allclose(phys.specific_force_body_mps2[0], [0, 0, -G], atol=1e-9)
    for _ in range(500):
        phys.step(hover_cmd() * 1.3)
    assert not phys.landed[0] and phys.pos_ned_m[0, 2] < -0.1


def test_landed_attitude_levels_and_keeps_heading():
    phys = QuadPhysics(AF, 1)
    phys.reset_drone(0, [0, 0, 0], yaw_rad=0.8)
    phys.quat_wxyz[0] = Q.from_euler(0.15, -0.1, 0.8)
    for _ in range(500):
        phys.step(np.zeros((1, 4)))
    assert phys.landed[0]
    assert Q.tilt_rad(phys.quat_wxyz[0]) < 1e-3
    assert Q.yaw(phys.quat_wxyz[0]) == pytest.approx(0.8, abs=2e-2)


def test_hard_landing_crashes_and_freezes():
    phys = airborne(n=2, z_m=-1.0)
    phys.reset_drone(1, [3.0, 0.0, -0.2])
    phys.vel_ned_mps[0] = [0.0, 0.0, 5.0]  # 5 m/s down: above crash_speed_mps
    phys.vel_ned_mps[1] = [0.0, 0.0, 1.0]
    phys.rotor_omega_radps[:] = 0.0
    cmd = np.zeros((2, 4))
    for _ in range(500):
        phys.step(cmd)
    assert phys.crashed.tolist() == [True, False]
    assert phys.landed.tolist() == [False, True]
    frozen = phys.pos_ned_m[0].copy()
    assert frozen[2] == 0.0
    for _ in range(100):
        phys.step(hover_cmd(2) * 1.5)
    np.testing.assert_array_equal(phys.pos_ned_m[0], frozen)
    np.testing.assert_array_equal(phys.rotor_omega_radps[0], 0.0)
    phys.reset_drone(0, [0.0, 0.0, 0.0])
    assert not phys.crashed[0] and phys.landed[0]


def test_set_crashed_freezes_in_the_air():
    phys = airborne(n=3)
    phys.vel_ned_mps[:] = 1.0
    phys.set_crashed(np.array([False, True, False]))
    p1 = phys.pos_ned_m[1].copy()
    for _ in range(50):
        phys.step(hover_cmd(3))
    np.testing.assert_array_equal(phys.pos_ned_m[1], p1)
    assert phys.pos_ned_m[0, 0] > 0.09  # others keep flying
    assert phys.crashed.tolist() == [False, True, False]


def test_reset_drone_in_air_with_velocity_and_shape_check():
    phys = QuadPhysics(AF, 2)
    assert phys.landed.all()
    phys.reset_drone(1, [1, 2, -5], yaw_rad=0.5, vel_ned_mps=[3, 0, 0])
    assert not phys.landed[1] and phys.vel_ned_mps[1, 0] == 3.0
    np.testing.assert_allclose(phys.rotor_omega_radps[1], AF.hover_omega_radps)
    with pytest.raises(ValueError, match="shape"):
        phys.step(np.zeros((3, 4)))


# ---- disturbances --------------------------------------------------------------------------------
def test_wind_acts_through_drag_and_torque_disturbance_is_applied():
    cfg = WindConfig(mean_ned_mps=(5.0, 0.0, 0.0), torque_mean_Nm=(0.01, 0.0, -0.002))
    phys = airborne(wind=cfg)
    np.testing.assert_allclose(phys.wind_ned_mps[0], [5, 0, 0])
    phys.step(hover_cmd())
    assert phys.vel_ned_mps[0, 0] == pytest.approx(
        AF.drag_body_Ns_per_m[0] * 5.0 / AF.mass_kg * phys.dt_s, rel=1e-9
    )
    np.testing.assert_allclose(
        phys.omega_body_radps[0], np.array([0.01, 0, -0.002]) / J * phys.dt_s, rtol=1e-6, atol=1e-7
    )
    np.testing.assert_allclose(phys.disturbance_accel_radps2[0], np.array([0.01, 0, -0.002]) / J)
    assert phys.torque_disturbance_body_Nm is phys.wind.torque_body_Nm  # the true D_i, exposed


def test_disturbances_off_by_default():
    phys = airborne()
    assert phys.wind is None
    assert not phys.wind_ned_mps.any() and not phys.torque_disturbance_body_Nm.any()


# ---- long hover with an in-test PD law (numba, so 300k steps are quick) -------------------------
@njit(cache=False)
def _hover_pd(steps, target, pos, vel, q, omega, rotor, sf, landed, crashed, wind, tdist, alloc, ainv, p):
    n = pos.shape[0]
    m, g = p[RB.P_MASS], p[RB.P_G]
    jx, jy, jz = p[RB.P_JX], p[RB.P_JY], p[RB.P_JZ]
    cmd = np.empty((n, 4))
    u = np.empty(4)
    for _ in range(steps):
        for i in range(n):
            ax = -2.25 * (pos[i, 0] - target[i, 0]) - 2.4 * vel[i, 0]
            ay = -2.25 * (pos[i, 1] - target[i, 1]) - 2.4 * vel[i, 1]
            az = -2.25 * (pos[i, 2] - target[i, 2]) - 2.4 * vel[i, 2]
            sgn = 1.0 if q[i, 0] >= 0 else -1.0
            roll, pitch, yaw = 2 * sgn * q[i, 1], 2 * sgn * q[i, 2], 2 * sgn * q[i, 3]
            roll_sp, pitch_sp = ay / g, -ax / g
            u[0] = m * (g - az) / max(0.5, math.cos(roll) * math.cos(pitch))
            u[1] = jx * (100.0 * (roll_sp - roll) - 14.0 * omega[i, 0])
            u[2] = jy * (100.0 * (pitch_sp - pitch) - 14.0 * omega[i, 1])
            u[3] = jz * (100.0 * (0.0 - yaw) - 14.0 * omega[i, 2])
            for k in range(4):
                s = ainv[k, 0] * u[0] + ainv[k, 1] * u[1] + ainv[k, 2] * u[2] + ainv[k, 3] * u[3]
                cmd[i, k] = math.sqrt(max(s, 0.0))
        RB.step_kernel(cmd, pos, vel, q, omega, rotor, sf, landed, crashed, wind, tdist, alloc, p)


def test_ten_minute_hover_drift_bounded():
    """Drone 0 undisturbed from a perturbed start, drone 1 in gusty wind with a torque disturbance.
    Over 600 s (300k steps): unit quaternion, no secular growth of energy or position error."""
    cfg = WindConfig(gust_std_mps=(1.0, 1.0, 0.3), gust_tau_s=2.0, torque_std_Nm=(2e-3, 2e-3, 5e-4))
    phys = airborne(n=2, z_m=-20.0, wind=Wind(cfg, 2, seed=4))
    phys.wind_ned_mps[0] = 0.0
    phys.torque_disturbance_body_Nm[0] = 0.0
    target = phys.pos_ned_m.copy()
    phys.pos_ned_m[0] += [0.5, -0.3, 0.2]
    phys.quat_wxyz[0] = Q.from_euler(0.1, -0.05, 0.2)
    phys.omega_body_radps[0] = [0.3, -0.2, 0.1]
    ainv = np.linalg.inv(phys.mixer.allocation)
    args = (
        phys.pos_ned_m,
        phys.vel_ned_mps,
        phys.quat_wxyz,
        phys.omega_body_radps,
        phys.rotor_omega_radps,
        phys.specific_force_body_mps2,
        phys.landed,
        phys.crashed,
        phys.wind_ned_mps,
        phys.torque_disturbance_body_Nm,
        phys._alloc,
        ainv,
        phys._params,
    )
    chunk = 50  # disturbances refreshed every 0.1 s
    err, energy, tilt, qnorm = [], [], [], []
    for _ in range(300_000 // chunk):
        phys.wind.step(chunk * phys.dt_s)
        phys.wind_ned_mps[0] = 0.0
        phys.torque_disturbance_body_Nm[0] = 0.0
        _hover_pd(chunk, target, *args)
        e = phys.pos_ned_m - target
        err.append(np.linalg.norm(e, axis=1))
        ke = 0.5 * AF.mass_kg * np.sum(phys.vel_ned_mps**2, axis=1) + 0.5 * np.sum(
            J * phys.omega_body_radps**2, axis=1
        )
        energy.append(ke + AF.mass_kg * G * np.abs(e[:, 2]))
        tilt.append(Q.tilt_rad(phys.quat_wxyz))
        qnorm.append(np.abs(np.linalg.norm(phys.quat_wxyz, axis=1) - 1))
    err, energy, tilt = np.array(err), np.array(energy), np.array(tilt)
    minute = 600
    assert not phys.crashed.any() and not phys.landed.any()
    assert max(map(np.max, qnorm)) < 1e-12
    # undisturbed: converges and stays converged (no numerical drift)
    assert err[-1, 0] < 1e-9 and energy[-600:, 0].max() < 1e-10 and tilt[-1, 0] < 1e-9
    # disturbed (max error ~0.3 m, tilt ~6 deg): bounded, last minute no worse than the second
    assert err[:, 1].max() < 1.5 and np.degrees(tilt[:, 1].max()) < 15.0
    assert err[-minute:, 1].max() < 2.0 * err[minute : 2 * minute, 1].max()
    assert energy[-minute:, 1].mean() < 2.0 * energy[minute : 2 * minute, 1].mean()


# ---- numba kernel == numpy reference --------------------------------------------------------------
def reference_step(cmd, pos, vel, q, omega, rotor, sf, landed, crashed, wind, tdist, alloc, p):
    """The same step written as plain vectorised numpy (slow path; mirrors the module docstring)."""
    m, g, dt, gz = p[RB.P_MASS], p[RB.P_G], p[RB.P_DT], p[RB.P_GROUND]
    jv = p[RB.P_JX : RB.P_JZ + 1]
    cv = p[RB.P_CX : RB.P_CZ + 1]
    live = ~crashed
    c = np.where(cmd > 0, np.clip(cmd, p[RB.P_WMIN], p[RB.P_WMAX]), 0.0)
    new_rotor = rotor + (c - rotor) * p[RB.P_MOTOR_ALPHA]
    u = (new_rotor**2) @ alloc.T
    thrust, tau = u[:, 0], u[:, 1:] + tdist
    r = Q.to_rotation_matrix(q)
    u_rel_b = np.einsum("nji,nj->ni", r, vel - wind)
    fb = -cv * u_rel_b
    fb[:, 2] -= thrust
    a = np.einsum("nij,nj->ni", r, fb) / m + [0.0, 0.0, g]
    stay = landed & (a[:, 2] >= 0)

    def rhs(w):
        return (tau - np.cross(w, jv * w)) / jv

    k1 = rhs(omega)
    k2 = rhs(omega + 0.5 * dt * k1)
    k3 = rhs(omega + 0.5 * dt * k2)
    k4 = rhs(omega + dt * k3)
    w1 = omega + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    theta = 0.5 * dt * (omega + w1) + dt * dt / 12 * np.cross(omega, w1)
    q1 = Q.normalize(Q.multiply(q, Q.from_rotvec(theta)))
    v1 = vel + a * dt
    p1 = pos + 0.5 * (vel + v1) * dt
    sf1 = fb / m
    landed1 = landed & stay
    crashed1 = crashed.copy()
    contact = ~stay & (p1[:, 2] >= gz)
    crash = contact & ((v1[:, 2] > p[RB.P_CRASH_V]) | (Q.to_rotation_matrix(q1)[:, 2, 2] < p[RB.P_CRASH_COS]))
    touch = contact & ~crash & (a[:, 2] >= 0)
    p1[contact, 2] = gz
    v1[contact, 2] = np.minimum(v1[contact, 2], 0.0)
    v1[crash | touch] = 0.0
    w1[crash | touch] = 0.0
    crashed1 |= crash
    landed1 |= touch
    new_rotor[crash] = 0.0
    sf1[crash] = Q.rotate_world_to_body(q1[crash], [0.0, 0.0, -g])
    # landed and staying: held, levelled toward the heading by nlerp
    lvl = Q.from_yaw(Q.yaw(q))
    lvl = np.where(np.sum(lvl * q, axis=1, keepdims=True) < 0, -lvl, lvl)
    q_stay = Q.normalize(q + (lvl - q) * p[RB.P_LEVEL_ALPHA])
    p1[stay] = pos[stay]
    p1[stay, 2] = gz
    v1[stay] = 0.0
    w1[stay] = 0.0
    q1[stay] = q_stay[stay]
    sf1[stay] = Q.rotate_world_to_body(q_stay[stay], [0.0, 0.0, -g])
    for arr, new in ((pos, p1), (vel, v1), (q, q1), (omega, w1), (rotor, new_rotor), (sf, sf1)):
        arr[live] = new[live]
    landed[live] = landed1[live]
    crashed[:] = crashed1


def random_state(n: int, rng: np.random.Generator) -> tuple:
    pos = rng.uniform(-5, 0, (n, 3))
    pos[: n // 4, 2] = 0.0  # some on the ground
    pos[n // 4 : n // 2, 2] = rng.uniform(-0.02, 0, n // 2 - n // 4)  # some about to touch
    vel = rng.uniform(-4, 4, (n, 3))
    q = Q.normalize(rng.standard_normal((n, 4)))
    q[: n // 3] = Q.from_euler(*(rng.uniform(-0.3, 0.3, (3, n // 3))))
    omega = rng.uniform(-6, 6, (n, 3))
    rotor = rng.uniform(0, AF.omega_max_radps, (n, 4))
    sf = rng.standard_normal((n, 3))
    landed = np.zeros(n, dtype=bool)
    landed[: n // 4] = rng.random(n // 4) < 0.7
    crashed = rng.random(n) < 0.1
    wind = rng.uniform(-3, 3, (n, 3))
    tdist = rng.uniform(-0.01, 0.01, (n, 3))
    return pos, vel, q, omega, rotor, sf, landed, crashed, wind, tdist


@pytest.mark.parametrize("layout", ["x", "+"])
def test_kernel_matches_numpy_reference(layout):
    rng = np.random.default_rng(11)
    af = AF.replace(layout=layout)
    alloc = Mixer(af).allocation
    params = RB.pack_params(af, 0.002, 0.0)
    n = 400
    state_k = random_state(n, rng)
    state_r = tuple(a.copy() for a in state_k)
    for step in range(30):
        cmd = rng.uniform(-200, 1300, (n, 4))
        cmd[rng.random((n, 4)) < 0.02] = np.nan
        RB.step_kernel(cmd, *state_k, alloc, params)
        reference_step(cmd, *state_r, alloc, params)
        for name, a, b in zip(
            ("pos", "vel", "q", "omega", "rotor", "sf", "landed", "crashed", "wind", "tdist"),
            state_k,
            state_r,
            strict=True,
        ):
            np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9, err_msg=f"{name} after step {step}")
    landed, crashed = state_k[6], state_k[7]
    assert landed.sum() > 10 and crashed.sum() > n * 0.1  # the ground branches were exercised


# ---- numba cache fallback ------------------------------------------------------------------------
def test_jit_falls_back_without_cache_location():
    ns: dict = {}
    exec("def f(x):\n    return 2.0 * x\n", ns)  # no source file: numba has no cache locator
    with pytest.warns(RuntimeWarning, match="numba cache unavailable"):
        f = RB.jit(ns["f"])
    assert f(3.0) == 6.0
