"""Landed and crashed neighbours leave the consensus terms but stay obstacles (issue 12: a swarm
followed the frozen wrecks' altitude because crashed drones stayed in the consensus)."""

from __future__ import annotations

import numpy as np

from fleet.controllers import make_controller
from fleet.controllers.base import Neighbour, Observation, VehicleInfo, flying_only
from swarm_wire.codec import STATUS_CRASHED, STATUS_FLYING, STATUS_LANDED

VEH = VehicleInfo(1.3, 25.0)


def _obs(t: float, pos) -> Observation:
    return Observation(t, 0, np.asarray(pos, dtype=float), np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3))


def test_flying_only_keeps_flying_neighbours():
    nbs = [Neighbour(j, 1.0, np.zeros(3), np.zeros(3), np.zeros(0), status=s)
           for j, s in enumerate((STATUS_FLYING, STATUS_LANDED, STATUS_CRASHED, STATUS_FLYING))]
    assert [nb.drone_id for nb in flying_only(nbs)] == [0, 3]


def test_consensus_centroid_ignores_a_crashed_neighbour_that_still_repels():
    """Drone 1 crashed 30 m below the formation: drone 0's centroid is its own estimate alone; the
    same neighbour 1 m away (in the separation radius) still pushes drone 0 off."""
    n = 2
    for status, expect_own in ((STATUS_FLYING, False), (STATUS_CRASHED, True), (STATUS_LANDED, True)):
        c = make_controller("consensus", 0, n, {}, VEH)
        o = _obs(10.0, [0.0, 0.0, -10.0])
        c.on_mission_start(o)
        wreck = o.pos_ned_m + np.array([0.0, 0.0, 30.0]) + c.slots[1] - c.slots[0]
        c.update(o, [Neighbour(1, 10.0, wreck, np.zeros(3), np.zeros(3), status=status)])
        own = o.pos_ned_m - c.slots[0]
        assert np.allclose(c.centroid, own) == expect_own, status
    near = Neighbour(1, 10.0, np.array([0.0, 1.0, -10.0]), np.zeros(3), np.zeros(3), status=STATUS_CRASHED)
    sep_on = make_controller("consensus", 0, n, {}, VEH)
    sep_off = make_controller("consensus", 0, n, {"separation": False}, VEH)
    o = _obs(10.0, [0.0, 0.0, -10.0])
    a_on = sep_on.update(o, [near]).accel_cmd_ned_mps2
    a_off = sep_off.update(o, [near]).accel_cmd_ned_mps2
    assert a_on[1] < a_off[1]  # pushed away from the wreck (east of it), westward


def test_formation_consensus_term_drops_a_crashed_neighbour_repulsion_keeps_it():
    o = _obs(1.0, [0.0, 0.0, -10.0])
    out, shared = {}, {}  # shared: the plan is trained once for the five controllers
    for status in (STATUS_FLYING, STATUS_CRASHED):
        for dist in (1.0, 40.0):
            c = make_controller("formation", 0, 2, {}, VEH, shared)
            nb = Neighbour(1, 1.0, o.pos_ned_m + np.array([0.0, dist, 0.0]), np.zeros(3), np.zeros(c.block_size),
                           status=status)
            out[status, dist] = c.update(o, [nb]).accel_cmd_ned_mps2
    alone = make_controller("formation", 0, 2, {}, VEH, shared).update(o, []).accel_cmd_ned_mps2
    np.testing.assert_array_equal(out[STATUS_CRASHED, 40.0], alone)  # far wreck: no consensus pull
    assert not np.array_equal(out[STATUS_FLYING, 40.0], alone)  # a flying neighbour pulls
    assert not np.array_equal(out[STATUS_CRASHED, 1.0], alone)  # a near wreck still repels


def test_batch_consensus_does_not_follow_a_wreck():
    """Five drones in the consensus ring at 10 m; drone 4 becomes a wreck frozen at 3 m. Its crashed
    status reaches the others over the emulated bus and they keep their 10 m; before, the centroid
    (altitude consensus) pulled all of them to the average with the wreck, (4 x 10 + 3) / 5 = 8.6 m."""
    from fleet.batch import BatchRunner, apply_overrides
    from fleet.scenario import parse_scenario

    sc = parse_scenario({"fleet": {"n_drones": 5, "duration_s": 30.0, "seed": 0}, "world": {"kind": "empty"},
                         "controller": {"name": "consensus"}})
    sc, runner = apply_overrides(sc, None)
    br = BatchRunner(sc, 5, 0, runner, 10.0, 0.1)
    br.takeoff()
    br.start_mission()
    br.run_mission(10.0)
    ph = br.sim.physics
    alt_before = -ph.pos_ned_m[:4, 2].copy()
    ph.pos_ned_m[4, 2] = -3.0
    ph.set_crashed(np.arange(5) == 4)
    br.run_mission(10.0)
    alt_after = -ph.pos_ned_m[:4, 2]
    assert np.all(np.abs(alt_before - 10.0) < 0.5)
    assert np.all(np.abs(alt_after - alt_before) < 0.3), alt_after
    assert not np.any(ph.crashed[:4])


def test_kcf_flocking_treats_a_wreck_as_an_obstacle_only():
    """KCF flocking (paper 000's law): a crashed neighbour beyond R0 (15 m) no longer pulls (the spring's
    attractive half and the velocity coupling are off), one inside R0 still pushes away, and its
    leader estimate stays out of the Kalman consensus; a flying one does all of that as the paper says."""
    def run(dist: float | None, status: int = STATUS_FLYING):
        c = make_controller("kcf", 0, 2, {"gamma_mode": "always"}, VEH)
        for t in (1.0, 1.02):  # the first tick initialises the filter from the leader sensor
            o = _obs(t, [0.0, 0.0, -10.0])
            o.vel_ned_mps = np.array([1.0, 0.0, 0.0])
            o.sensors = {"leader": np.array([100.0, 0.0, -20.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0])}
            nbs = [] if dist is None else [Neighbour(1, t, o.pos_ned_m + np.array([0.0, dist, 0.0]), np.zeros(3),
                                                     np.full(9, 50.0), status=status)]
            sp = c.update(o, nbs)
        assert c.kcf.initialised
        return sp.accel_cmd_ned_mps2, c.kcf.x.copy(), c
    alone_u, alone_x, _ = run(None)
    far_fly, x_fly, _ = run(40.0)
    far_wreck, x_wreck, _ = run(40.0, STATUS_CRASHED)
    near_wreck, _, _ = run(5.0, STATUS_CRASHED)
    assert far_fly[1] > 0 and not np.allclose(far_fly, alone_u)  # attraction and velocity coupling
    np.testing.assert_array_equal(far_wreck, alone_u)  # nothing from a far wreck
    assert near_wreck[1] < alone_u[1]  # pushed away from a near one
    np.testing.assert_array_equal(x_wreck, alone_x)  # its estimate is not fused ...
    assert not np.array_equal(x_fly, alone_x)  # ... a flying neighbour's is
    # the batch path gives the scalar law's answer with a wreck among the neighbours
    cs = [make_controller("kcf", i, 3, {}, VEH) for i in range(2)]
    ref = [make_controller("kcf", i, 3, {}, VEH) for i in range(2)]
    obs = [_obs(1.0, [0.0, 0.0, -10.0]), _obs(1.0, [0.0, 8.0, -10.0])]
    wreck = Neighbour(2, 1.0, np.array([0.0, 4.0, -10.0]), np.zeros(3), np.full(9, 50.0), status=STATUS_CRASHED)
    nbs = [[Neighbour(1, 1.0, obs[1].pos_ned_m, np.zeros(3), np.full(9, 1.0)), wreck],
           [Neighbour(0, 1.0, obs[0].pos_ned_m, np.zeros(3), np.full(9, 1.0)), wreck]]
    out = type(cs[0]).update_batch(cs, obs, nbs)
    for c, o_, nb, sp in zip(ref, obs, nbs, out, strict=True):
        np.testing.assert_array_equal(c.update(o_, nb).accel_cmd_ned_mps2, sp.accel_cmd_ned_mps2)
