"""Collision safety of the shipped controllers' pure logic: the consensus slot assignment (a
permutation, the same on every drone, non-crossing from the default spawn) and the shared
short-range separation layer (fleet/control/separation.py)."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from fleet.control.separation import SeparationParams, neighbour_rows, separation_accel, separation_for
from fleet.controllers import make_controller
from fleet.controllers.base import Neighbour, Observation, VehicleInfo
from fleet.controllers.consensus import assign_slots, drone_slots, slot_offsets, spawn_grid
from simulator.worlds.base import World
from tests.unit.test_kcf_batch import _scenario

VEH = VehicleInfo(mass_kg=1.5, max_thrust_N=30.0)
SP = SeparationParams()


def sync_min_distance(start: np.ndarray, goal: np.ndarray, steps: int = 201) -> float:
    """Closest approach of any two drones flying straight start -> goal in sync (same fraction at once)."""
    n = len(start)
    if n < 2:
        return np.inf
    s = np.linspace(0.0, 1.0, steps)[:, None, None]
    traj = start[None] + (goal - start)[None] * s
    d = np.linalg.norm(traj[:, :, None, :] - traj[:, None, :, :], axis=-1)
    iu = np.triu_indices(n, 1)
    return float(d[:, iu[0], iu[1]].min())


# ---- consensus slot assignment -----------------------------------------------------------------

def test_spawn_grid_is_the_empty_worlds_spawn() -> None:
    for n in (1, 2, 5, 10, 50):
        np.testing.assert_array_equal(spawn_grid(n), World({}, n, 0).spawn(np.random.default_rng(0)).pos_ned_m)


@pytest.mark.parametrize("layout", ["ring", "grid", "line"])
def test_assignment_is_a_permutation_and_non_crossing_from_the_spawn(layout: str) -> None:
    for n in range(1, 51):
        slots = drone_slots(n, {"layout": layout})
        base = slot_offsets(n, 4.0, layout, 3.0)
        perm = assign_slots(spawn_grid(n), base)
        assert sorted(perm.tolist()) == list(range(n))
        np.testing.assert_array_equal(slots, base[perm])
        # slots are at least min_spacing_m apart, so (CAPT) synchronised paths keep >= 3 / sqrt(2)
        if n > 1:
            d = np.linalg.norm(base[:, None] - base[None], axis=-1)[np.triu_indices(n, 1)]
            assert d.min() >= 3.0 - 1e-9, (n, d.min())
        start = spawn_grid(n) + np.array([5.0, -7.0, -10.0])  # anywhere: takeoff to 10 m, any origin
        goal = start.mean(axis=0) + slots
        assert sync_min_distance(start, goal) >= 3.0 / np.sqrt(2) - 1e-6, n


def test_index_assignment_crossed_in_the_readme_flow() -> None:
    """The old slot i for drone i: drones 0 and 4 of 5 meet on the way to the ring (the issue-12 crash)."""
    start = spawn_grid(5)
    goal = start.mean(axis=0) + drone_slots(5, {"assignment": "index"})
    assert sync_min_distance(start, goal) < 0.5
    assert sync_min_distance(start, start.mean(axis=0) + drone_slots(5, {})) > 2.1


def test_every_drone_agrees_on_the_assignment() -> None:
    for n, params in ((5, {}), (25, {"layout": "grid"}), (50, {"radius_m": 10.0})):
        ctrls = [make_controller("consensus", i, n, params, VEH) for i in range(n)]
        for c in ctrls:
            np.testing.assert_array_equal(c.slots, ctrls[0].slots)
            np.testing.assert_array_equal(c.assignment, ctrls[0].assignment)
            assert c.transfer_s == ctrls[0].transfer_s
        assert sorted(ctrls[0].assignment.tolist()) == list(range(n))


def test_grid_layout_from_the_spawn_grid_keeps_index_order() -> None:
    """scenarios/consensus5.toml (grid of 5 m from the 3 m spawn grid): the identity is optimal."""
    np.testing.assert_array_equal(drone_slots(5, {"layout": "grid", "radius_m": 5.0}), slot_offsets(5, 5.0, "grid"))


def test_ring_widens_to_the_minimum_spacing() -> None:
    s = slot_offsets(50, 4.0, "ring", 3.0)
    r = np.linalg.norm(s[:, :2], axis=1)
    assert np.allclose(r, 3.0 / (2 * np.sin(np.pi / 50)))
    assert np.allclose(np.linalg.norm(slot_offsets(5, 4.0, "ring", 3.0)[:, :2], axis=1), 4.0)  # 4.7 m apart: kept


def test_transfer_tracks_a_synchronised_straight_line() -> None:
    """During the transfer the reference is p0 + s(t) (goal - p0), s the shared smoothstep over T:
    at T / 2 half way with no acceleration feed-forward; after T the goal itself."""
    n = 2
    c = make_controller("consensus", 0, n, {"separation": False, "kp": 1.0, "kd": 0.0}, VEH)
    start = spawn_grid(n) + np.array([0.0, 0.0, -10.0])
    o = Observation(10.0, 0, start[0].copy(), np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3))
    nb = Neighbour(1, 10.0, start[1].copy(), np.zeros(3), np.zeros(3))
    c.on_mission_start(o)
    goal = start.mean(axis=0) + c.slots[0]
    assert c.transfer_s == pytest.approx(max(2.0, 1.5 * np.linalg.norm(goal - start[0]) / 2.0))
    o.t_s = 10.0 + c.transfer_s / 2
    np.testing.assert_allclose(c.update(o, [nb]).accel_cmd_ned_mps2, 0.5 * (goal - start[0]), atol=1e-9)
    o.t_s = 10.0 + c.transfer_s + 0.1
    np.testing.assert_allclose(c.update(o, [nb]).accel_cmd_ned_mps2, goal - start[0], atol=1e-9)


# ---- the separation layer ----------------------------------------------------------------------

def _pair(d: np.ndarray, v_rel: np.ndarray | None = None) -> np.ndarray:
    """Separation of drones 0 (at the origin, still) and 1 (at +d, moving at v_rel), each from the other."""
    v_rel = np.zeros(3) if v_rel is None else v_rel
    pos = np.array([[0.0, 0.0, -10.0], [0.0, 0.0, -10.0]]) + np.stack([np.zeros(3), d])
    vel = np.stack([np.zeros(3), v_rel])
    owner = np.array([0, 1])
    return separation_accel(pos, vel, owner, pos[[1, 0]], vel[[1, 0]], SP)


def test_separation_zero_outside_the_radius_and_continuous_at_it() -> None:
    for dist in (2.0, 2.5, 10.0):
        np.testing.assert_array_equal(_pair(np.array([dist, 0.0, 0.0]), np.array([-5.0, 0, 0])), 0.0)
    a = _pair(np.array([2.0 - 1e-9, 0.0, 0.0]), np.array([-5.0, 0, 0]))
    assert np.abs(a).max() < 1e-6


def test_separation_is_antisymmetric_and_pushes_apart() -> None:
    rng = np.random.default_rng(1)
    for _ in range(50):
        d = rng.normal(0, 1.0, 3)
        a = _pair(d, rng.normal(0, 2.0, 3))
        np.testing.assert_allclose(a[0], -a[1], atol=1e-12)
        if 1e-3 < np.linalg.norm(d) < SP.radius_m:
            assert np.dot(a[1], d) > 0  # drone 1 (at +d) is pushed further along +d


def test_separation_grows_with_depth_and_closing_speed_and_is_bounded() -> None:
    m = [np.linalg.norm(_pair(np.array([x, 0.0, 0.0]))[1]) for x in (1.9, 1.7, 1.5, 1.2)]
    assert all(b > a for a, b in zip(m, m[1:], strict=False))
    assert np.linalg.norm(_pair(np.array([1.5, 0, 0]), np.array([-2.0, 0, 0]))[1]) > m[2]  # approaching
    assert np.linalg.norm(_pair(np.array([1.5, 0, 0]), np.array([2.0, 0, 0]))[1]) == pytest.approx(m[2])  # leaving
    # many close neighbours: still at most max_accel_mps2
    pos = np.zeros((1, 3))
    nbp = np.random.default_rng(2).normal(0, 0.3, (30, 3))
    a = separation_accel(pos, np.zeros((1, 3)), np.zeros(30, dtype=np.int64), nbp, np.zeros((30, 3)), SP)
    assert np.linalg.norm(a) <= SP.max_accel_mps2 + 1e-12
    assert np.all(np.isfinite(a))


def test_separation_ignores_self_stale_nonfinite_and_coincident_rows() -> None:
    o = Observation(5.0, 0, np.zeros(3), np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3))
    near = np.array([1.0, 0.0, 0.0])
    nbs = [Neighbour(0, 5.0, near, np.zeros(3), np.zeros(0)),  # itself
           Neighbour(1, 3.0, near, np.zeros(3), np.zeros(0)),  # 2 s old
           Neighbour(2, 5.0, np.array([np.nan, 0.0, 0.0]), np.zeros(3), np.zeros(0)),
           Neighbour(3, 5.0, np.zeros(3), np.zeros(3), np.zeros(0))]  # coincident: no direction
    np.testing.assert_array_equal(separation_for(5.0, 0, o.pos_ned_m, o.vel_ned_mps, nbs, SP), 0.0)
    fresh = Neighbour(4, 4.9, near - np.array([0.5, 0, 0]), np.array([5.0, 0, 0]), np.zeros(0))  # 0.1 s: at 1.0
    a = separation_for(5.0, 0, o.pos_ned_m, o.vel_ned_mps, nbs + [fresh], SP)
    assert a[0] < 0 and a[1] == 0 and a[2] == 0
    off = SeparationParams(enabled=False)
    np.testing.assert_array_equal(separation_for(5.0, 0, o.pos_ned_m, o.vel_ned_mps, [fresh], off), 0.0)


def test_separation_group_equals_one_call_per_drone() -> None:
    rng = np.random.default_rng(3)
    for obs, nbs in _scenario(rng, 12, 5):
        sp = SeparationParams(radius_m=30.0)
        owner, nbp, nbv = neighbour_rows([o.t_s for o in obs], [o.drone_id for o in obs], nbs, sp.max_age_s)
        pos = np.array([o.pos_ned_m for o in obs])
        vel = np.array([o.vel_ned_mps for o in obs])
        group = separation_accel(pos, vel, owner, nbp, nbv, sp)
        for b, (o, nb) in enumerate(zip(obs, nbs, strict=True)):
            np.testing.assert_array_equal(group[b], separation_for(o.t_s, o.drone_id, o.pos_ned_m, o.vel_ned_mps,
                                                                   nb, sp))


def test_hover_batch_with_separation_equals_the_loop() -> None:
    rng = np.random.default_rng(4)
    n = 12
    ref = [make_controller("hover", i, n, {"separation_radius_m": 30.0}, VEH) for i in range(n)]
    bat = copy.deepcopy(ref)
    engaged = False
    for obs, nbs in _scenario(rng, n, 10):
        sa = [c.update(o, nb) for c, o, nb in zip(ref, obs, nbs, strict=True)]
        sb = type(bat[0]).update_batch(bat, obs, nbs)
        for x, y in zip(sa, sb, strict=True):
            np.testing.assert_array_equal(x.quat_wxyz, y.quat_wxyz)
            assert x.thrust_01 == y.thrust_01
            np.testing.assert_array_equal(x.accel_cmd_ned_mps2, y.accel_cmd_ned_mps2)
        sc = [make_controller("hover", i, n, {"separation": False}, VEH).update(o, nb)
              for i, (o, nb) in enumerate(zip(obs, nbs, strict=True))]
        engaged |= any(not np.array_equal(x.accel_cmd_ned_mps2, z.accel_cmd_ned_mps2) for x, z in zip(sa, sc,
                                                                                                       strict=True))
    assert engaged


def test_defaults_on_for_hover_and_consensus_off_for_the_papers() -> None:
    assert make_controller("hover", 0, 2, {}, VEH).sep.enabled
    assert make_controller("consensus", 0, 2, {}, VEH).sep.enabled
    assert make_controller("hover", 0, 2, {}, VEH).uses_neighbours
    assert not make_controller("hover", 0, 2, {"separation": False}, VEH).uses_neighbours
    swarm: dict = {}  # one formation plan for both
    for name in ("kcf", "lqr_race", "formation"):
        assert not make_controller(name, 0, 2, {}, VEH, swarm).sep.enabled, name
        assert make_controller(name, 0, 2, {"separation": True}, VEH, swarm).sep.enabled, name


def test_scenario_switch_validates() -> None:
    from fleet.scenario import ScenarioError, parse_scenario

    for name in ("hover", "consensus", "kcf", "lqr_race", "formation"):
        sc = parse_scenario({"controller": {"name": name, "params": {"separation": True,
                                                                     "separation_radius_m": 1.5}}})
        assert sc.controller.params["separation"] is True and sc.controller.params["separation_radius_m"] == 1.5
        with pytest.raises(ScenarioError, match="separation"):
            parse_scenario({"controller": {"name": name, "params": {"separation": "yes"}}})
        with pytest.raises(ScenarioError, match="separation_gain"):
            parse_scenario({"controller": {"name": name, "params": {"separation_gain": -1.0}}})


def test_papers_controllers_separation_acts_when_switched_on() -> None:
    """kcf, formation and lqr_race with separation = true react to a neighbour 1 m away, not at 5 m."""
    o = Observation(1.0, 0, np.array([0.0, 0.0, -10.0]), np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3),
                    sensors={"next_ring": np.array([20.0, 0, -10, 1, 0, 0, 0, 1.0, 0])})
    extra = {"kcf": {"k1": 0.0, "k2": 0.0}}  # the paper's own potential saturates u at 1 m otherwise
    for name in ("kcf", "formation", "lqr_race"):
        out = {}
        swarm: dict = {}  # formation's leader plan does not depend on `separation`: trained once, not 4 times
        for sep in (False, True):
            for dist in (1.0, 5.0):
                c = make_controller(name, 0, 2, {"separation": sep, **extra.get(name, {})}, VEH, swarm)
                nb = Neighbour(1, 1.0, o.pos_ned_m + np.array([0.0, dist, 0.0]), np.zeros(3), np.zeros(c.block_size))
                c.update(o, [nb])
                out[sep, dist] = c.update(o, [nb])
        far_same = np.array_equal(out[False, 5.0].quat_wxyz, out[True, 5.0].quat_wxyz)
        near_diff = not np.array_equal(out[False, 1.0].quat_wxyz, out[True, 1.0].quat_wxyz)
        assert far_same and near_diff, name
