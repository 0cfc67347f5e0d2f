"""KcfFlockingController.update_batch equals the per-drone update loop (the scalar reference)."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from fleet.controllers import make_controller
from fleet.controllers.base import Controller, Neighbour, Observation, VehicleInfo
from fleet.controllers.flocking import FlockingParams, flocking_accel_batch, flocking_accel_one
from fleet.estimators.kcf import KalmanConsensusFilter, pack_rows, step_arrays_batch

VEH = VehicleInfo(mass_kg=1.5, max_thrust_N=30.0)
PARAMS = {"interaction_tau_s": 0.125, "coupling_cap": 0.5}


def _leader(t: float) -> np.ndarray:
    return np.array([10 * np.cos(0.1 * t), 10 * np.sin(0.1 * t), -20.0 - t, -np.sin(0.1 * t), np.cos(0.1 * t), -1.0,
                     -0.1 * np.cos(0.1 * t), -0.1 * np.sin(0.1 * t), 0.0])


def _scenario(rng: np.random.Generator, n: int, ticks: int, dt: float = 0.02):
    """Per tick: observations and neighbour lists (shared arrays across receivers, like a batch run)."""
    pos = rng.uniform(-40, 40, (n, 3))
    vel = rng.uniform(-2, 2, (n, 3))
    blocks = [np.full(9, np.nan) for _ in range(n)]
    for k in range(ticks):
        t = 1.0 + k * dt
        pos = pos + vel * dt
        obs = []
        for i in range(n):
            sensors = {}
            if rng.random() < 0.5 and i % 3 != 0:  # some drones never see the leader
                z = _leader(t) + rng.normal(0, 0.5, 9)
                if rng.random() < 0.05:
                    z[2] = np.nan  # a bad sample
                sensors["leader"] = z
            obs.append(Observation(t_s=t, drone_id=i, pos_ned_m=pos[i] + rng.normal(0, 0.1, 3),
                                   vel_ned_mps=vel[i] + rng.normal(0, 0.05, 3), quat_wxyz=np.array([1.0, 0, 0, 0]),
                                   omega_body_radps=np.zeros(3), sensors=sensors))
        msgs = []
        for j in range(n):
            age = rng.choice([0.0, 0.02, 0.3, 0.9, 1.5, -0.5]) if rng.random() < 0.3 else rng.uniform(0, 0.1)
            blk = blocks[j] if rng.random() < 0.8 else _leader(t) + rng.normal(0, 1, 9)
            if rng.random() < 0.05:
                blk = np.zeros(4)  # wrong-sized block
            p_j = pos[j].copy()
            if rng.random() < 0.03:
                p_j[1] = np.nan
            for a in (p_j, vel[j], blk):
                a.flags.writeable = False
            msgs.append(Neighbour(j, t - age, p_j, vel[j].copy(), blk))
        nbs = []
        for i in range(n):
            m = rng.random(n) < rng.uniform(0.2, 1.0)
            lst = [msgs[j] for j in np.flatnonzero(m) if j != i]
            if rng.random() < 0.05:
                lst.append(msgs[i])  # own message in the list: ignored
            if rng.random() < 0.05 and n > 1:
                lst = lst + [Neighbour(lst[0].drone_id if lst else 0, t, pos[i].copy(), vel[i].copy(), np.zeros(9))]
            nbs.append(lst)
        yield obs, nbs
        for j in range(n):  # what they would publish next
            blocks[j] = _leader(t) + rng.normal(0, 2, 9) if rng.random() < 0.7 else np.full(9, np.nan)


def _assert_same(a: Controller, b: Controller) -> None:
    ma, mb = a.metrics(), b.metrics()
    assert ma.keys() == mb.keys()
    for k in ma:
        assert ma[k] == mb[k] or (np.isnan(ma[k]) and np.isnan(mb[k])), k
    np.testing.assert_array_equal(a.block(), b.block())
    np.testing.assert_array_equal(a.kcf.P, b.kcf.P)
    assert a.kcf.initialised == b.kcf.initialised and a.gamma == b.gamma
    assert a.kcf.last_consensus_gain == b.kcf.last_consensus_gain
    np.testing.assert_array_equal(a.kcf.last_innovation, b.kcf.last_innovation)


@pytest.mark.parametrize("seed,n,params", [(0, 12, PARAMS), (1, 7, {}), (2, 20, {"potential": "near"}),
                                            (3, 9, {"coupling_dt_s": 0.02, "gamma_mode": "sensed"}),
                                            (4, 5, {"gamma_mode": "always", "mu": 0.0}),
                                            (5, 12, {"separation": True, "separation_radius_m": 30.0})])
def test_update_batch_equals_update_loop(seed: int, n: int, params: dict) -> None:
    rng = np.random.default_rng(seed)
    ref = [make_controller("kcf", i, n, {**PARAMS, **params}, VEH) for i in range(n)]
    bat = copy.deepcopy(ref)
    for obs, nbs in _scenario(rng, n, 60):
        sa = [c.update(o, nb) for c, o, nb in zip(ref, obs, nbs, strict=True)]
        sb = type(bat[0]).update_batch(bat, obs, nbs)
        for x, y, a, b in zip(sa, sb, ref, bat, strict=True):
            # the contract is allclose(atol=1e-12); the implementation is exact, so check that
            np.testing.assert_array_equal(x.quat_wxyz, y.quat_wxyz)
            assert x.thrust_01 == y.thrust_01
            np.testing.assert_array_equal(x.accel_cmd_ned_mps2, y.accel_cmd_ned_mps2)
            assert np.allclose(x.quat_wxyz, y.quat_wxyz, rtol=0, atol=1e-12)
            _assert_same(a, b)


def test_update_batch_edge_groups() -> None:
    """Empty group, one controller, mismatched lengths, mixed parameters (loop fallback)."""
    cls = type(make_controller("kcf", 0, 2, {}, VEH))
    assert cls.update_batch([], [], []) == []
    a = [make_controller("kcf", 0, 2, {}, VEH), make_controller("kcf", 1, 2, {"k1": 1.0}, VEH)]
    o = [Observation(1.0, i, np.zeros(3) + i, np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3)) for i in range(2)]
    sp = cls.update_batch(a, o, [[], []])
    assert len(sp) == 2 and np.isfinite(sp[0].thrust_01)
    with pytest.raises(ValueError):
        cls.update_batch(a, o[:1], [[], []])
    with pytest.raises(ValueError):
        Controller.update_batch(a, o[:1], [[], []])


def test_default_update_batch_is_the_loop() -> None:
    """Controller.update_batch is the update loop; hover's override equals it bit for bit."""
    n = 40
    rng = np.random.default_rng(9)
    ref = [make_controller("hover", i, n, {"kp": 1.0 + i % 3, "max_tilt_deg": 20.0 + i}, VEH) for i in range(n)]
    for c in ref[::2]:
        c.target = rng.normal(0, 5, 3)
    bat = copy.deepcopy(ref)
    for _ in range(5):
        obs = [Observation(0.5, i, rng.normal(0, 30, 3), rng.normal(0, 3, 3), np.array([1.0, 0, 0, 0]), np.zeros(3))
               for i in range(n)]
        sa = [c.update(o, []) for c, o in zip(ref, obs, strict=True)]
        sb = type(bat[0]).update_batch(bat, obs, [[]] * n)
        sc = Controller.update_batch.__func__(type(bat[0]), bat, obs, [[]] * n)
        for x, y, z in zip(sa, sb, sc, strict=True):
            for other in (y, z):
                np.testing.assert_array_equal(x.quat_wxyz, other.quat_wxyz)
                assert x.thrust_01 == other.thrust_01
                np.testing.assert_array_equal(x.accel_cmd_ned_mps2, other.accel_cmd_ned_mps2)


def test_attitude_fast_batch_rows_equal_attitude_fast() -> None:
    import math

    from fleet.control.accel_to_attitude import attitude_fast, attitude_fast_batch

    rng = np.random.default_rng(10)
    b = 5000
    u = rng.normal(0, 6, (b, 3))
    u[::50, 0] = np.nan
    u[::77] = 0.0
    yaw = rng.uniform(-3, 3, b)
    tmax = rng.uniform(15, 40, b)
    q, thr, ulim = attitude_fast_batch(u, yaw, 1.5, tmax, 9.81, math.radians(40.0), 0.05 * tmax)
    for r in range(b):
        qr, tr, ur = attitude_fast(u[r], yaw[r], 1.5, tmax[r], 9.81, math.radians(40.0), 0.05 * tmax[r])
        np.testing.assert_array_equal(q[r], qr)
        assert thr[r] == tr
        np.testing.assert_array_equal(ulim[r], ur)


@pytest.mark.parametrize("leader", ["some", "all"])
def test_flocking_accel_batch_rows_equal_one(leader: str) -> None:
    rng = np.random.default_rng(5)
    prm = FlockingParams(interaction_tau_s=0.125)
    b, k = 30, 12
    qi, pi = rng.normal(0, 20, (b, 3)), rng.normal(0, 2, (b, 3))
    qj, pj = rng.normal(0, 20, (b, k, 3)), rng.normal(0, 2, (b, k, 3))
    cnt = rng.integers(0, k + 1, b)
    qj[3, 0] = qi[3]  # a coincident neighbour: scalar path
    cnt[3] = max(cnt[3], 1)
    lq, lp, lu = rng.normal(0, 20, (b, 3)), rng.normal(0, 2, (b, 3)), rng.normal(0, 0.2, (b, 3))
    if leader == "some":
        lq[4] = np.nan
        g = (rng.random(b) < 0.7).astype(float)
    else:  # every agent tracks the leader: the no-selection path
        g = np.ones(b)
    u = flocking_accel_batch(qi, pi, qj, pj, cnt, lq, lp, lu, g, prm)
    for r in range(b):
        one = flocking_accel_one(qi[r], pi[r], qj[r, :cnt[r]], pj[r, :cnt[r]], lq[r], lp[r], lu[r], g[r], prm)
        np.testing.assert_array_equal(u[r], one)


def test_kcf_step_arrays_batch_equals_step_arrays() -> None:
    rng = np.random.default_rng(6)
    mk = lambda: KalmanConsensusFilter(q_psd=1.0, r_meas=0.5, mu=1.0)  # noqa: E731
    ref = [mk() for _ in range(15)]
    bat = copy.deepcopy(ref)
    for tick in range(40):
        n = len(ref)
        k = 10
        ests = rng.normal(0, 5, (n * k, 9))
        ests[rng.random(n * k) < 0.1, 3] = np.nan
        ages = rng.uniform(-0.1, 1.2, n * k)
        owner = np.repeat(np.arange(n), k)
        sel = rng.random(n * k) < 0.6
        if tick < 3:
            sel[:] = False
        e, cnt = pack_rows(owner, sel, ests, n)
        a, _ = pack_rows(owner, sel, ages, n)
        zs = [rng.normal(0, 3, 9) if rng.random() < 0.3 else None for _ in range(n)]
        dt = np.full(n, 0.02) if tick % 7 else np.zeros(n)
        xr = np.array([f.step_arrays(dt[i], zs[i], e[i, :cnt[i]], a[i, :cnt[i]]) for i, f in enumerate(ref)])
        xb = step_arrays_batch(bat, dt, zs, e, a, cnt)
        np.testing.assert_array_equal(xr, xb)
        for f, g in zip(ref, bat, strict=True):
            np.testing.assert_array_equal(f.P, g.P)
            assert f.last_n_neighbours == g.last_n_neighbours


def test_batch_runner_trajectories_do_not_depend_on_batching(monkeypatch: pytest.MonkeyPatch) -> None:
    """Same seed, same trajectories: the batched KCF step gives bit-identical runs to the per-drone loop."""
    from pathlib import Path

    from fleet.batch import run_batch
    from fleet.controllers.kcf_flocking import KcfFlockingController

    scen = Path(__file__).resolve().parents[2] / "scenarios" / "flock8.toml"
    a = run_batch(scen, n_drones=6, duration_s=3.0, seed=4)
    monkeypatch.setattr(KcfFlockingController, "update_batch", classmethod(Controller.update_batch.__func__))
    b = run_batch(scen, n_drones=6, duration_s=3.0, seed=4)
    np.testing.assert_array_equal(a.pos, b.pos)
    np.testing.assert_array_equal(a.vel, b.vel)
    assert a.ctrl_metrics.keys() == b.ctrl_metrics.keys()
    for k in a.ctrl_metrics:
        np.testing.assert_array_equal(a.ctrl_metrics[k], b.ctrl_metrics[k])
    assert a.bus["totals"] == b.bus["totals"]


def test_pack_index_and_scatter_rows_equal_pack_rows_many() -> None:
    """The shared packing of update_batch (one index, rows copied as void items) == pack_rows_many."""
    from fleet.estimators.kcf import pack_index, pack_rows_many, scatter_rows

    rng = np.random.default_rng(11)
    for trial in range(60):
        n = int(rng.integers(1, 12))
        cnt = rng.integers(0, 9, n)
        owner = np.repeat(np.arange(n), cnt)
        m = owner.size
        base = rng.normal(size=(m, 19))
        base[rng.random((m, 19)) < 0.05] = np.nan
        base[rng.random((m, 19)) < 0.05] = -0.0
        rows = base[:, :15] if trial % 2 else np.ascontiguousarray(base[:, :15])  # a view, as NeighbourArrays.vals
        age = rng.uniform(0, 1, m)
        sel = np.ones(m, dtype=bool) if trial % 3 == 0 else rng.random(m) < 0.7
        (want, want_age), want_cnt = pack_rows_many(owner, sel, (rows, age), n)
        dest, cnt, k = pack_index(owner, sel, n)
        got = scatter_rows(dest, rows, None if sel.all() else sel, n, k)
        got_age = np.zeros(n * k)
        got_age[dest] = age[sel]
        np.testing.assert_array_equal(cnt, want_cnt)
        assert got.shape == want.shape and got.tobytes() == want.tobytes()  # bit patterns: NaN, -0.0
        assert got_age.reshape(n, k).tobytes() == want_age.tobytes()
        for lo, hi in ((0, 3), (3, 6), (6, 15)):  # column slices (update_batch packs pos, vel, block apart)
            (want_part,), _ = pack_rows_many(owner, sel, (rows[:, lo:hi],), n)
            assert scatter_rows(dest, rows[:, lo:hi], None if sel.all() else sel, n, k).tobytes() == want_part.tobytes()
        # a source whose last axis is not contiguous takes the element-wise path, same result
        strided = np.asfortranarray(rows)
        if strided.shape[1] > 1 and m > 1:
            assert scatter_rows(dest, strided, None if sel.all() else sel, n, k).tobytes() == want.tobytes()


@pytest.mark.parametrize("p_scale", [1e-3, 3.0, 50.0])
def test_step_arrays_batch_state_bank_and_gain_bound(p_scale: float) -> None:
    """The batched step keeps x / P in one bank (kf.x / kf.P are views) and skips eigvalsh where the
    ||P||_F bound decides the consensus gain; both bit-identical to the scalar step, also when x / P
    are rebound between ticks, the filters are deep-copied, the group changes and dt differs."""
    rng = np.random.default_rng(int(p_scale * 10) + 3)
    n = 12
    mk = lambda: KalmanConsensusFilter(q_psd=0.01, r_meas=0.5, mu=1.0, p0_diag=p_scale)  # noqa: E731
    ref = [mk() for _ in range(n)]
    if p_scale == 3.0:  # one filter configured otherwise: it takes the scalar step inside the batch
        ref[7] = KalmanConsensusFilter(q_psd=0.01, r_meas=0.5, mu=0.5, p0_diag=p_scale)
    bat = copy.deepcopy(ref)
    easy = hard = 0
    for tick in range(60):
        k = 8
        ests = rng.normal(0, 2, (n * k, 9))
        ages = rng.uniform(0, 0.5, n * k)
        owner = np.repeat(np.arange(n), k)
        sel = rng.random(n * k) < (0.9 if tick % 5 else 0.2)
        e, cnt = pack_rows(owner, sel, ests, n)
        a, _ = pack_rows(owner, sel, ages, n)
        zs = [rng.normal(0, 1, 9) if rng.random() < (0.9 if tick < 2 else 0.1) else None for _ in range(n)]
        dt = np.full(n, 0.02) if tick % 4 else rng.choice([0.02, 0.04, 0.0], n)
        if tick == 20:  # a caller rebinds some filters' state (both copies alike)
            for f in (ref[3], bat[3]):
                f.kf.x = f.kf.x + 1.0
            for f in (ref[5], bat[5]):
                f.kf.P = f.kf.P * 2.0
        if tick == 30:
            bat = copy.deepcopy(bat)
        if tick == 40:  # another group: the bank follows
            ref, bat = ref[::-1], bat[::-1]
        xr = np.array([f.step_arrays(dt[i], zs[i], e[i, :cnt[i]], a[i, :cnt[i]]) for i, f in enumerate(ref)])
        xb = step_arrays_batch(bat, dt, zs, e, a, cnt, prepacked=bool(sel.all()))
        assert xr.tobytes() == xb.tobytes()
        for f, g in zip(ref, bat, strict=True):
            assert f.P.tobytes() == g.P.tobytes()
            assert f.last_consensus_gain == g.last_consensus_gain
            assert f.last_n_neighbours == g.last_n_neighbours
            if f.initialised and f.last_n_neighbours:
                easy += f.last_consensus_gain == f.mu * 0.02
                hard += 0 < f.last_consensus_gain < f.mu * 0.02
    if p_scale <= 3.0:
        assert easy > 0  # gains decided by the bound
    if p_scale >= 3.0:
        assert hard > 0  # gains from eigvalsh


def test_neighbour_sums_kernel_equals_numpy_reference() -> None:
    """The compiled consensus sum (propagate by age, sum over k) == the numpy expression it
    replaced, bit for bit: strided and contiguous rows, -0.0 (numpy's sum starts from +0.0),
    zero / negative / NaN ages, K = 0 and 1, values over six orders of magnitude."""
    from fleet.estimators.kcf import _neighbour_sums_np, neighbour_sums

    rng = np.random.default_rng(21)
    for trial in range(400):
        nb, k = int(rng.integers(1, 60)), int(rng.integers(0, 50)) if trial % 5 else int(rng.integers(0, 2))
        base = rng.normal(0, 10, (nb, k, 15)) * rng.choice([1e-3, 1.0, 1e3], (nb, k, 15))
        xs = base[:, :, 6:] if trial % 2 else np.ascontiguousarray(base[:, :, 6:])
        ages = rng.uniform(-0.1, 1.0, (nb, k))
        ages[rng.random((nb, k)) < 0.1] = 0.0
        ages[rng.random((nb, k)) < 0.02] = np.nan
        xs[rng.random((nb, k, 9)) < 0.02] = -0.0
        if trial % 7 == 0:
            xs[...] = -0.0
        assert neighbour_sums(xs, ages).tobytes() == _neighbour_sums_np(xs, ages).tobytes(), trial


def test_metrics_batch_norms_equal_metrics_on_a_run() -> None:
    """metrics_batch's stacked norms (1 x 3 by 3 x 1 products) == metrics()' np.linalg.norm, on the
    controllers of a short flock run (initialised and not, with and without a leader sample)."""
    from pathlib import Path

    from fleet.batch import BatchRunner, apply_overrides
    from fleet.controllers.kcf_flocking import KcfFlockingController
    from fleet.scenario import load_scenario

    sc, runner = apply_overrides(load_scenario(Path(__file__).resolve().parents[2] / "scenarios" / "flock8.toml"), {})
    br = BatchRunner(sc, 8, 2, runner, 10.0, 0.1)
    br.takeoff()
    checked = 0
    for k in range(6):
        if k == 1:
            br.start_mission()
        br.advance_to(br.sim.t_s + 0.37)
        got, want = KcfFlockingController.metrics_batch(br.controllers), [c.metrics() for c in br.controllers]
        for g, w in zip(got, want, strict=True):
            assert g.keys() == w.keys()
            assert all(np.array([g[key]]).tobytes() == np.array([w[key]]).tobytes() for key in w)
            checked += "kcf_err_pos_m" in w
    assert checked > 0


def test_step_arrays_batch_p_max_scaling_equals_scalar() -> None:
    """Filters whose P grows past p_max (scaled down by lambda_max) and ones far below it (the
    9 max(diag) pre-check skips the trace): batch == scalar step, bit for bit."""
    rng = np.random.default_rng(8)
    n = 10
    ref = [KalmanConsensusFilter(q_psd=50.0 if i % 2 else 0.01, r_meas=0.5, mu=1.0, p0_diag=1.0, p_max=40.0)
           for i in range(n)]
    bat = copy.deepcopy(ref)
    scaled = 0
    for tick in range(50):
        k = 4
        owner = np.repeat(np.arange(n), k)
        sel = rng.random(n * k) < 0.8
        e, cnt = pack_rows(owner, sel, rng.normal(0, 2, (n * k, 9)), n)
        a, _ = pack_rows(owner, sel, rng.uniform(0, 0.3, n * k), n)
        zs = [rng.normal(0, 1, 9) if tick == 0 or (i % 2 == 0 and rng.random() < 0.3) else None for i in range(n)]
        dt = np.full(n, 0.05)
        xr = np.array([f.step_arrays(dt[i], zs[i], e[i, :cnt[i]], a[i, :cnt[i]]) for i, f in enumerate(ref)])
        xb = step_arrays_batch(bat, dt, zs, e, a, cnt)
        assert xr.tobytes() == xb.tobytes()
        for f, g in zip(ref, bat, strict=True):
            assert f.P.tobytes() == g.P.tobytes()
        scaled += sum(np.trace(f.P) > 0.9 * 40.0 for f in ref)
    assert scaled > 0
