"""The batch runner's array paths for hover, each against its per-drone reference, exactly:
ObservationBatch == the Observation list, SetpointBatch == its Setpoints, CommandTable.accept on a
SetpointBatch == on the list, HoverController.update_batch (stacked parameters, arrays) == update,
and a batch run with the fast paths == one with the per-drone paths."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from fleet.agent import Agent, CommandTable
from fleet.controllers import make_controller
from fleet.controllers.base import Controller, Neighbour, Observation, ObservationBatch, SetpointBatch, VehicleInfo
from fleet.controllers.hover import HoverController

VEH = VehicleInfo(mass_kg=1.5, max_thrust_N=30.0)


def _arrays(rng: np.random.Generator, n: int) -> tuple[np.ndarray, ...]:
    pos = rng.normal(0, 20, (n, 3))
    vel = rng.normal(0, 3, (n, 3))
    q = rng.normal(0, 1, (n, 4))
    w = rng.normal(0, 1, (n, 3))
    return pos, vel, q, w


def _same_obs(a: Observation, b: Observation) -> None:
    assert (a.t_s, a.drone_id, a.armed, a.mode) == (b.t_s, b.drone_id, b.armed, b.mode)
    for f in ("pos_ned_m", "vel_ned_mps", "quat_wxyz", "omega_body_radps"):
        x, y = getattr(a, f), getattr(b, f)
        assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y)
    assert list(a.sensors) == list(b.sensors) and all(a.sensors[k] is b.sensors[k] for k in a.sensors)


def test_observation_batch_items_equal_the_list() -> None:
    rng = np.random.default_rng(1)
    n = 7
    pos, vel, q, w = _arrays(rng, n)
    armed = rng.random(n) < 0.5
    off = rng.random(n) < 0.5
    leader = {0: np.arange(9.0), 3: np.ones(9)}
    for sensors in ([{"leader": leader[i]} if i in leader else {} for i in range(n)],
                    lambda i: {"leader": leader[i]} if i in leader else {}):
        want = [Observation(2.5, i, p, v, qq, ww, a, m, s) for i, (p, v, qq, ww, a, m, s) in enumerate(zip(
            pos, vel, q, w, armed.tolist(), np.where(off, "OFFBOARD", "OTHER").tolist(),
            [{"leader": leader[i]} if i in leader else {} for i in range(n)], strict=True))]
        ob = ObservationBatch(2.5, pos, vel, q, w, armed, off, sensors)
        assert ob.untouched and len(ob) == n
        got = ob[-1]
        assert not ob.untouched and got is ob[n - 1]
        _same_obs(got, want[-1])
        assert got.pos_ned_m.base is pos  # a row view, as the list held
        for a, b in zip(ob, want, strict=True):
            _same_obs(a, b)
        assert [o.drone_id for o in ob[1:4]] == [1, 2, 3] and ob[2] is list(ob)[2]
        with pytest.raises(IndexError):
            ob[n]


def test_setpoint_batch_items() -> None:
    rng = np.random.default_rng(2)
    q, thr, acc = rng.normal(0, 1, (5, 4)), rng.random(5), rng.normal(0, 1, (5, 3))
    sb = SetpointBatch(q, thr, acc)
    assert sb.untouched and len(sb) == 5
    sp = sb[3]
    assert not sb.untouched and sp is sb[-2] and type(sp.thrust_01) is float and sp.thrust_01 == thr[3]
    assert np.array_equal(sp.quat_wxyz, q[3]) and np.array_equal(sp.accel_cmd_ned_mps2, acc[3])
    assert sp.body_rates_radps is None and [s.thrust_01 for s in sb] == thr.tolist()
    assert SetpointBatch(q, thr, None)[0].accel_cmd_ned_mps2 is None


def _table(n: int) -> CommandTable:
    ctrls = [make_controller("hover", i, n, {"separation": False}, VEH) for i in range(n)]
    return CommandTable([Agent(i, c, 50.0, 20.0, 0.0) for i, c in enumerate(ctrls)])


def test_command_table_accepts_a_setpoint_batch_like_its_list() -> None:
    """The array read of an untouched SetpointBatch == the per-setpoint read of the same items
    (NaN / inf rows rejected, thrust clipped incl. -0.0, float32 rounding, first-setpoint times)."""
    rng = np.random.default_rng(3)
    n = 30
    ta, tb = _table(n), _table(n)
    for k in range(6):
        q, thr = rng.normal(0, 1, (n, 4)), rng.normal(0.5, 0.7, n)
        q[rng.random(n) < 0.1, 1] = np.nan
        thr[rng.random(n) < 0.1] = np.inf
        thr[rng.random(n) < 0.1] = -0.0
        if k == 0:
            q[:] = np.nan  # nobody valid on the first tick
        ra = ta.accept(0.02 * k, SetpointBatch(q, thr, None))
        rb = tb.accept(0.02 * k, list(SetpointBatch(q, thr, None)))
        assert np.array_equal(ra, rb)
        for f in ("has", "type_mask", "q_wxyz", "rates_body_radps", "thrust_01", "_started"):
            x, y = getattr(ta, f), getattr(tb, f)
            assert x.dtype == y.dtype and x.tobytes() == y.tobytes(), f
        assert [a.first_setpoint_t_s for a in ta.agents] == [a.first_setpoint_t_s for a in tb.agents]


def _nbs(rng: np.random.Generator, n: int, t: float) -> list[list[Neighbour]]:
    out = []
    for i in range(n):
        ids = [j for j in range(n) if j != i and rng.random() < 0.3]
        out.append([Neighbour(j, t - rng.uniform(0, 1.5), rng.normal(0, 2, 3), rng.normal(0, 1, 3), np.zeros(0),
                              int(rng.integers(0, 3))) for j in ids])
    return out


def _same_sp(x, y) -> None:
    assert x.quat_wxyz.tobytes() == y.quat_wxyz.tobytes() and x.thrust_01 == y.thrust_01
    assert type(x.thrust_01) is type(y.thrust_01) and x.body_rates_radps is y.body_rates_radps is None
    assert x.accel_cmd_ned_mps2.tobytes() == y.accel_cmd_ned_mps2.tobytes()


@pytest.mark.parametrize("sep", [False, True])
def test_hover_update_batch_equals_update(sep: bool) -> None:
    """update_batch on an ObservationBatch (arrays) and on a list == update per drone, while
    targets are set at mission start, assigned (writable) and parameters change between ticks."""
    rng = np.random.default_rng(4)
    n = 25
    prm = {"separation": sep, "separation_radius_m": 3.0}
    ref = [make_controller("hover", i, n, {**prm, "kp": 1.0 + i % 3, "max_tilt_deg": 10.0 + i}, VEH)
           for i in range(n)]
    bat = copy.deepcopy(ref)
    lst = copy.deepcopy(ref)
    cls = type(bat[0])
    for k in range(8):
        t = 0.02 * k
        pos, vel, q, w = _arrays(rng, n)
        pos[:, :2] *= 0.1 if sep else 1.0  # close enough for the separation term to act
        armed, off = np.ones(n, dtype=bool), np.ones(n, dtype=bool)
        obs = [Observation(t, i, pos[i], vel[i], q[i], w[i]) for i in range(n)]
        nbs = _nbs(rng, n, t)
        if k == 2:  # mission start of half the group: read-only targets
            for cs in (ref, bat, lst):
                for c, o in zip(cs[::2], obs[::2], strict=True):
                    c.on_mission_start(o)
        if k == 4:  # a caller's writable target, then changed in place
            for cs in (ref, bat, lst):
                cs[1].target = np.array([1.0, 2.0, -3.0])
        if k == 5:
            for cs in (ref, bat, lst):
                cs[1].target[2] = -7.0
                cs[3].kp = 4.0
                cs[4].vehicle = VehicleInfo(mass_kg=2.0, max_thrust_N=35.0)
        sa = [c.update(o, nb) for c, o, nb in zip(ref, obs, nbs, strict=True)]
        ob = ObservationBatch(t, pos, vel, q, w, armed, off, [{}] * n)
        sb = cls.update_batch(bat, ob, nbs)
        assert type(sb) is SetpointBatch and ob.untouched  # the array path ran
        sc = cls.update_batch(lst, obs, nbs)
        for x, y, z in zip(sa, sb, sc, strict=True):
            _same_sp(x, y)
            _same_sp(x, z)


def test_hover_update_batch_fallbacks() -> None:
    """Groups the array path does not take give the loop's results (mixed separation, one drone, a
    subclass)."""
    rng = np.random.default_rng(5)
    n = 6
    ctrls = [make_controller("hover", i, n, {"separation": i % 2 == 0}, VEH) for i in range(n)]
    pos, vel, q, w = _arrays(rng, n)
    ob = ObservationBatch(0.1, pos, vel, q, w, np.ones(n, bool), np.ones(n, bool), [{}] * n)
    nbs = _nbs(rng, n, 0.1)
    got = HoverController.update_batch(ctrls, ob, nbs)
    assert type(got) is list
    for x, y in zip(got, [c.update(o, nb) for c, o, nb in zip(ctrls, ob, nbs, strict=True)], strict=True):
        _same_sp(x, y)
    one = HoverController.update_batch(ctrls[:1], [ob[0]], nbs[:1])
    _same_sp(one[0], ctrls[0].update(ob[0], nbs[0]))


def test_batch_run_fast_paths_equal_per_drone(monkeypatch) -> None:
    """A hover batch run (no bus, and with separation on the bus) equals one where the runner builds an
    Observation list, hover steps per drone and the table reads every setpoint (the old paths)."""
    import fleet.batch as fb
    from fleet.scenario import parse_scenario

    def run(sep: bool):
        sc = parse_scenario({"fleet": {"n_drones": 9, "duration_s": 2.0, "seed": 4, "rate_hz": 50.0},
                             "world": {"kind": "empty"},
                             "controller": {"name": "hover", "params": {"separation": sep}}})
        return fb.run_batch(sc, overrides={"physics_hz": 500.0}, takeoff_alt_m=2.0)

    reads = []
    orig_wire = CommandTable._wire

    def wire(self, sps):
        reads.append(type(sps) is SetpointBatch and sps.untouched)
        return orig_wire(self, sps)

    monkeypatch.setattr(CommandTable, "_wire", wire)
    fast = [run(False), run(True)]
    assert reads and sum(reads) > 0.9 * len(reads)  # the array paths ran
    orig_obs = fb.BatchRunner._observations
    monkeypatch.setattr(fb.BatchRunner, "_observations", lambda self, t: list(orig_obs(self, t)))
    monkeypatch.setattr(HoverController, "update_batch", classmethod(Controller.update_batch.__func__))
    reads.clear()
    slow = [run(False), run(True)]
    assert not any(reads)
    for a, b in zip(fast, slow, strict=True):
        assert a.pos.tobytes() == b.pos.tobytes() and a.vel.tobytes() == b.vel.tobytes()
        assert a.mission_start_t_s == b.mission_start_t_s and a.ticks == b.ticks
        assert a.bus["totals"] == b.bus["totals"]
        for f in a.bus["links"]:
            assert np.array_equal(a.bus["links"][f], b.bus["links"][f])


def test_hover_group_cache_is_bounded() -> None:
    for k in range(HoverController._MAX_GROUPS + 3):
        cs = [make_controller("hover", i, 2, {"separation": False}, VEH) for i in range(2)]
        o = [Observation(0.0, i, np.zeros(3) + k, np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3)) for i in range(2)]
        HoverController.update_batch(cs, o, [[], []])
    assert len(HoverController._groups) <= HoverController._MAX_GROUPS
