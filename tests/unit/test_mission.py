"""AUTO.MISSION executor (simulator/autopilot/mission.py) on the in-process Simulation, and the
geofence geometry (simulator/autopilot/geofence.py) on analytic cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from simulator.autopilot import geofence as gf
from simulator.autopilot.mission import (
    DO_CHANGE_SPEED,
    DO_JUMP,
    NAV_LAND,
    NAV_LOITER_UNLIM,
    NAV_TAKEOFF,
    NAV_WAYPOINT,
    MissionItem,
    MissionState,
)
from simulator.autopilot.modes import FlightMode
from simulator.sim import Simulation


def wp(n: float, e: float, alt: float = 5.0, **kw) -> MissionItem:
    return MissionItem(NAV_WAYPOINT, (n, e, -alt), acceptance_m=kw.pop("acc", 1.0), **kw)


def fly(sim: Simulation, seconds: float, until=None) -> list[tuple[float, int]]:
    """Run; returns (t, seq) of every MISSION_ITEM_REACHED, stops early when until(sim) holds."""
    ap = sim.autopilot
    reached = []
    for _ in range(int(seconds / 0.02)):
        sim.run_for(0.02)
        while ap.mission.reached:
            reached.append((sim.t_s, ap.mission.reached.popleft()[1]))
        if until is not None and until(sim):
            break
    return reached


def test_waypoints_from_the_ground_climb_first_then_reach_each_once_and_hold_at_the_end():
    sim = Simulation(1)
    ap = sim.autopilot
    assert ap.set_mode(0, 4, 4).result != 0  # AUTO.MISSION without a mission: denied (PX4)
    assert ap.set_mission(0, [wp(8, 0), wp(8, 8, hold_s=1.0), wp(0, 8)]).ok
    assert ap.mission_status(0) == (0, 3, MissionState.NOT_STARTED)
    assert ap.mission_start(0).ok  # arms, as PX4's MISSION_START
    assert ap.armed[0] and ap.mode[0] == FlightMode.MISSION
    alt_at_first_move = []

    def watch(s: Simulation) -> bool:
        p = s.physics.pos_ned_m[0]
        if not alt_at_first_move and abs(p[0]) > 0.5:
            alt_at_first_move.append(-p[2])
        return bool(s.autopilot.mission.finished[0])

    reached = fly(sim, 40, watch)
    assert [s for _, s in reached] == [0, 1, 2]
    assert alt_at_first_move[0] > 4.0, "PX4 climbs vertically to the first item's altitude before going there"
    t1, t2 = reached[1][0], reached[2][0]
    assert t2 - t1 > 1.0  # the 1 s hold at item 1 happened before moving on
    seq, total, state = ap.mission_status(0)
    assert (seq, total, state) == (2, 3, MissionState.COMPLETE)
    fly(sim, 2)
    p = sim.physics.pos_ned_m[0]
    assert np.hypot(p[0] - 0, p[1] - 8) < 1.0 and abs(-p[2] - 5) < 0.5  # MIS_END_ACT 0: hovers at the last one
    assert ap.mode[0] == FlightMode.MISSION


def test_do_jump_repeats_as_px4_counts_and_speed_item_sets_cruise_speed():
    sim = Simulation(1)
    ap = sim.autopilot
    items = [MissionItem(DO_CHANGE_SPEED, speed_mps=2.0), wp(0, 0, 3, acc=0.6), wp(3, 0, 3, acc=0.6),
             MissionItem(DO_JUMP, jump_to=1, jump_repeat=2), wp(3, 3, 3, acc=0.6)]
    assert ap.set_mission(0, items).ok
    assert ap.mission_start(0).ok
    reached = fly(sim, 60, lambda s: bool(s.autopilot.mission.finished[0]))
    assert ap.cruise_speed_mps[0] == 2.0
    # DO_JUMP with repeat 2 jumps twice: items 1, 2 flown three times; DO_JUMP itself is never "reached"
    assert [s for _, s in reached] == [0, 1, 2, 1, 2, 1, 2, 4]
    assert ap.mission.jump_count[0] == [0] * 5  # reset when the mission completed (PX4)


def test_pause_in_hold_and_resume_continues_the_current_item():
    sim = Simulation(1)
    ap = sim.autopilot
    assert ap.set_mission(0, [wp(0, 0, 4), wp(20, 0, 4, acc=1.0)]).ok
    assert ap.mission_start(0).ok
    fly(sim, 30, lambda s: s.autopilot.mission.current[0] == 1 and s.physics.pos_ned_m[0, 0] > 5)
    assert ap.set_mode(0, 4, 3).ok  # AUTO.LOITER = pause
    fly(sim, 4)
    x_paused = sim.physics.pos_ned_m[0, 0]
    fly(sim, 2)
    assert abs(sim.physics.pos_ned_m[0, 0] - x_paused) < 0.3, "HOLD stops the mission"
    assert ap.mission_status(0)[2] == MissionState.PAUSED
    assert ap.set_mode(0, 4, 4).ok  # back to MISSION: continue item 1, not restart at 0
    assert ap.mission_status(0)[0] == 1
    reached = fly(sim, 30, lambda s: bool(s.autopilot.mission.finished[0]))
    assert [s for _, s in reached] == [1]


@pytest.mark.parametrize("end_act, mode", [(1, FlightMode.RTL), (2, FlightMode.LAND)])
def test_mission_end_action(end_act, mode):
    sim = Simulation(1)
    ap = sim.autopilot
    ap.set_param(0, "MIS_END_ACT", end_act)
    assert ap.set_mission(0, [wp(3, 0, 3)]).ok
    assert ap.mission_start(0).ok
    fly(sim, 30, lambda s: bool(s.autopilot.mission.finished[0]))
    fly(sim, 0.1)
    assert ap.mode[0] == mode


def test_takeoff_land_items_set_current_and_loiter_unlim():
    sim = Simulation(1)
    ap = sim.autopilot
    items = [MissionItem(NAV_TAKEOFF, (math.nan, math.nan, -3.0)), MissionItem(NAV_LOITER_UNLIM, (2.0, 0.0, -3.0)),
             MissionItem(NAV_LAND, (2.0, 2.0, math.nan))]
    assert ap.set_mission(0, items).ok
    assert ap.mission_start(0).ok
    reached = fly(sim, 20, lambda s: np.hypot(*(s.physics.pos_ned_m[0, :2] - [2, 0])) < 0.3)
    assert [s for _, s in reached] == [0]
    fly(sim, 3)
    assert ap.mission.current[0] == 1  # LOITER_UNLIM: stays
    assert ap.set_mission_current(0, 2).ok
    assert not ap.set_mission_current(0, 3).ok
    reached = fly(sim, 30, lambda s: not s.autopilot.armed[0])
    assert [s for _, s in reached] == [2]
    p = sim.physics.pos_ned_m[0]
    assert np.hypot(p[0] - 2, p[1] - 2) < 0.5 and sim.physics.landed[0]


def test_bad_lists_are_refused_and_the_old_one_kept():
    sim = Simulation(1)
    ap = sim.autopilot
    assert ap.set_mission(0, [wp(1, 0)]).ok
    assert not ap.set_mission(0, [wp(1, 0), MissionItem(DO_JUMP, jump_to=7, jump_repeat=1)]).ok
    assert not ap.set_mission(0, [MissionItem(999)]).ok
    assert not ap.set_mission(0, [MissionItem(NAV_WAYPOINT, (1.0, 0.0, -2.0), hold_s=-1.0)]).ok
    assert ap.mission.count(0) == 1


# ---- geofence -------------------------------------------------------------------------------
SQUARE = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])


def test_point_in_polygon_square_and_concave():
    pts = np.array([[5, 5], [-1, 5], [11, 5], [5, -0.1], [9.9, 9.9], [0.1, 0.1]])
    assert gf.points_in_polygon(pts, SQUARE).tolist() == [True, False, False, False, True, True]
    assert gf.points_in_polygon(pts, SQUARE[::-1]).tolist() == [True, False, False, False, True, True]
    # a U shape: the notch (5, 8) is outside, the arms inside
    u = np.array([[0, 0], [10, 0], [10, 10], [7, 10], [7, 3], [3, 3], [3, 10], [0, 10]], float)
    assert gf.points_in_polygon(np.array([[5, 8], [1, 8], [9, 8], [5, 1]]), u).tolist() == [False, True, True, True]


def test_fence_inclusion_exclusion_rules():
    incl = gf.Polygon(SQUARE, inclusion=True)
    hole = gf.Circle((5.0, 5.0), 2.0, inclusion=False)
    f = gf.Fence.make([incl], [hole])
    pts = np.array([[1, 1], [5, 5], [5, 7.5], [12, 5]])
    assert f.allowed(pts).tolist() == [True, False, True, False]
    # two inclusion areas: inside either is allowed
    f2 = gf.Fence.make([], [gf.Circle((0.0, 0.0), 3.0), gf.Circle((10.0, 0.0), 3.0)])
    assert f2.allowed(np.array([[0, 2.9], [10, -2.9], [5, 0]])).tolist() == [True, True, False]
    # only exclusions: everywhere else is allowed
    f3 = gf.Fence.make([gf.Polygon(SQUARE, inclusion=False)])
    assert f3.allowed(np.array([[5, 5], [20, 20]])).tolist() == [False, True]
    with pytest.raises(ValueError):
        gf.Fence.make([gf.Polygon(SQUARE[:2])])
    with pytest.raises(ValueError):
        gf.Fence.make([], [gf.Circle((0.0, 0.0), 0.0)])


def test_distance_limits_and_one_breach_per_excursion():
    g = gf.Geofence(3)
    home = np.zeros((3, 3))
    hor = np.array([10.0, 0.0, 0.0])
    ver = np.array([0.0, 5.0, 0.0])
    active = np.ones(3, bool)
    pos = np.array([[11.0, 0, -1], [0, 0, -6], [100, 100, -100]])
    new = g.check(pos, home, active, hor, ver)
    assert [i for i, _ in new] == [0, 1]  # drone 2 has every limit off (0 = off)
    assert "from home" in new[0][1] and "above home" in new[1][1]
    assert g.check(pos, home, active, hor, ver) == []  # still outside: not again
    pos[0] = [5, 0, -1]
    assert g.check(pos, home, active, hor, ver) == []
    pos[0] = [12, 0, -1]
    assert [i for i, _ in g.check(pos, home, active, hor, ver)] == [0]
    assert g.breaches.tolist() == [2, 1, 0]


def test_breach_in_flight_takes_the_configured_action_once():
    sim = Simulation(1)
    ap = sim.autopilot
    ap.set_param(0, "GF_ACTION", gf.GF_RTL)
    ap.set_geofence(0, gf.Fence.make([], [gf.Circle((0.0, 0.0), 6.0)]))
    assert ap.set_mission(0, [wp(0, 0, 3), wp(12, 0, 3)]).ok
    assert ap.mission_start(0).ok
    texts = []
    for _ in range(int(20 / 0.02)):
        sim.run_for(0.02)
        while ap.events:
            texts.append(ap.events.popleft()[2])
        if ap.mode[0] == FlightMode.RTL:
            break
    assert ap.mode[0] == FlightMode.RTL
    assert 5.5 < np.hypot(*sim.physics.pos_ned_m[0, :2]) < 7.5
    assert [t for t in texts if t.startswith("Geofence")] == ["Geofence breach 1: outside fence, returning"]
    assert ap.geofence.breaches[0] == 1
