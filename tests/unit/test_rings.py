"""Ring-course world: config validation, seeded heights, spawn, gate crossing, timing, sensor."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from simulator.worlds.rings import RingConfigError, RingWorld, load_ring_config, validate_ring_config

ROOT = Path(__file__).resolve().parents[2]
RACE10 = ROOT / "simulator" / "worlds" / "data" / "race10.toml"


def two_rings(**top) -> dict:
    """Ring 0 at 10 m north facing north, ring 1 at 20 m north facing north; no height jitter."""
    cfg = {
        "kind": "rings",
        "radius_m": 1.0,
        "frame_m": 0.2,
        "height_jitter_m": 0.0,
        "rings": [
            {"centre_ned_m": [10.0, 0.0, -3.0], "yaw_deg": 0.0},
            {"centre_ned_m": [20.0, 0.0, -3.0], "normal_ned": [1.0, 0.0, 0.0]},
        ],
    }
    cfg.update(top)
    return cfg


def fly_segment(world: RingWorld, a: np.ndarray, b: np.ndarray, t0: float = 1.0, dt: float = 0.1) -> None:
    """Two step() calls: the drones sit at a (n,3) at t0, then at b at t0 + dt."""
    world.step(t0, dt, np.atleast_2d(a).astype(float), np.zeros_like(np.atleast_2d(a), dtype=float))
    world.step(t0 + dt, dt, np.atleast_2d(b).astype(float), np.zeros_like(np.atleast_2d(b), dtype=float))


# ---------------------------------------------------------------- config


def test_race10_loads_with_ten_rings() -> None:
    cfg = load_ring_config(RACE10)
    assert len(cfg["rings"]) == 10
    w = RingWorld(cfg, 1, 0)
    assert w.n_rings == 10
    assert np.allclose(np.linalg.norm(w.normals, axis=1), 1.0)


@pytest.mark.parametrize(
    ("mutate", "needle"),
    [
        (lambda c: c.update(radius=1.0), "world.radius: unknown key"),
        (lambda c: c["rings"][1].update(centr_ned_m=[0, 0, 0]), "world.rings[1].centr_ned_m: unknown key"),
        (lambda c: c["rings"][0].pop("centre_ned_m"), "world.rings[0].centre_ned_m: required"),
        (lambda c: c["rings"][0].update(normal_ned=[1, 0, 0]), "world.rings[0].normal_ned: give exactly one"),
        (lambda c: c["rings"][1].update(normal_ned=[0, 0, 0]), "world.rings[1].normal_ned: must be a non-zero"),
        (lambda c: c.update(frame_m="wide"), "world.frame_m: expected a number"),
        (lambda c: c.update(radius_m=-1.0), "world.radius_m: -1.0 outside"),
        (lambda c: c.update(spawn={"half_extent_m": [1, 2]}), "world.spawn.half_extent_m: expected 3"),
        (lambda c: c.update(kind="leader"), "world.kind: expected 'rings'"),
        (lambda c: c.update(rings=[]), "world.rings: expected a non-empty array"),
    ],
)
def test_bad_config_names_the_key(mutate, needle: str) -> None:
    cfg = two_rings()
    mutate(cfg)
    with pytest.raises(RingConfigError, match=None) as exc:
        validate_ring_config(cfg)
    assert needle in str(exc.value)


def test_seed_changes_heights_not_xy() -> None:
    cfg = load_ring_config(RACE10)
    a, b = RingWorld(cfg, 1, 1), RingWorld(cfg, 1, 2)
    assert np.array_equal(a.centres[:, :2], b.centres[:, :2])
    assert np.array_equal(a.centres[:, :2], a.base_centres[:, :2])
    assert np.max(np.abs(a.centres[:, 2] - b.centres[:, 2])) > 0.1
    assert np.array_equal(RingWorld(cfg, 1, 1).centres, a.centres)  # same seed, same course
    # jitter bounded and the frame stays clear of the ground
    assert np.all(np.abs(a.centres[:, 2] - a.base_centres[:, 2]) <= cfg["height_jitter_m"] + 1.0)
    lowest = a.centres[:, 2] + a.radii + a.frames
    assert np.all(lowest <= cfg["ground_z_m"] - cfg["min_clearance_m"] + 1e-9)


def test_spawn_near_start_distinct_and_facing_ring0() -> None:
    cfg = load_ring_config(RACE10)
    w = RingWorld(cfg, 3, 0)
    sp = w.spawn(np.random.default_rng(5))
    centre = np.array(cfg["spawn"]["centre_ned_m"])
    assert np.all(np.abs(sp.pos_ned_m - centre) <= np.array(cfg["spawn"]["half_extent_m"]) + 1e-9)
    d = np.linalg.norm(sp.pos_ned_m[:, None] - sp.pos_ned_m[None], axis=2) + np.eye(3) * 1e9
    assert d.min() >= cfg["spawn"]["min_separation_m"]
    to_ring = w.centres[0] - centre
    base = math.atan2(to_ring[1], to_ring[0])
    jit = math.radians(cfg["spawn"]["yaw_jitter_deg"])
    assert np.all(np.abs(sp.yaw_rad - base) <= jit + 1e-12)
    assert len(set(np.round(sp.yaw_rad, 9))) == 3  # each drone its own heading
    sp2 = w.spawn(np.random.default_rng(6))
    assert not np.allclose(sp.pos_ned_m, sp2.pos_ned_m)


# ---------------------------------------------------------------- gate logic


def test_forward_crossing_inside_counts_with_interpolated_time() -> None:
    w = RingWorld(two_rings(), 1, 0)
    fly_segment(w, np.array([9.9, 0.3, -3.0]), np.array([10.3, 0.3, -3.0]), t0=2.0, dt=0.1)
    assert w.next_ring[0] == 1 and not w.dnf[0]
    assert w.ring_t_s[0, 0] == pytest.approx(2.0 + 0.1 * 0.25)
    assert w.pass_offset_m[0, 0] == pytest.approx(0.3)


def test_wrong_direction_does_not_count() -> None:
    w = RingWorld(two_rings(), 1, 0)
    fly_segment(w, np.array([10.3, 0.0, -3.0]), np.array([9.9, 0.0, -3.0]))
    assert w.next_ring[0] == 0 and not w.dnf[0] and not w.finished[0]


def test_outside_radius_and_frame_is_missed() -> None:
    w = RingWorld(two_rings(), 1, 0)
    fly_segment(w, np.array([9.9, 2.0, -3.0]), np.array([10.1, 2.0, -3.0]))
    assert w.dnf[0] and w.dnf_reason[0] == "missed ring 0"
    assert not w.hits(None, None, 0.0).hit[0]  # a miss is not a physical hit


def test_frame_hit_reported_once() -> None:
    w = RingWorld(two_rings(), 1, 0)
    fly_segment(w, np.array([9.9, 0.0, -4.1]), np.array([10.1, 0.0, -4.1]))  # r = 1.1 in [1, 1.2]
    assert w.dnf[0] and w.dnf_reason[0] == "hit ring frame"
    h = w.hits(None, None, 0.0)
    assert h.hit[0] and h.reasons == {0: "hit ring frame"}
    assert not w.hits(None, None, 0.0).hit[0]


def test_other_rings_frame_is_a_hit_and_vectorised_events() -> None:
    w = RingWorld(two_rings(), 4, 0)
    a = np.array([[9.9, 0.0, -3.0], [19.9, 1.1, -3.0], [9.9, 5.0, -3.0], [5.0, 0.0, -3.0]])
    b = a + np.array([0.2, 0.0, 0.0])
    fly_segment(w, a, b)
    assert w.next_ring.tolist()[0] == 1 and not w.dnf[0]  # passed ring 0
    assert w.dnf[1] and w.dnf_reason[1] == "hit ring frame"  # ring 1's frame, though ring 0 is next
    assert w.dnf[2] and w.dnf_reason[2] == "missed ring 0"
    assert not w.dnf[3] and w.next_ring[3] == 0  # nothing crossed
    assert w.hits(None, None, 0.0).hit.tolist() == [False, True, False, False]


def test_finish_timing_metrics_and_sensor() -> None:
    w = RingWorld(two_rings(start_t_s=1.0), 2, 0)
    pos = np.array([[8.0, 0.0, -3.0], [8.0, 3.0, -3.0]])
    w.step(0.5, 0.5, pos, np.zeros((2, 3)))
    s = w.sensors(0.5, pos, np.zeros((2, 3)), np.random.default_rng(0))["next_ring"]
    assert set(s) == {0, 1} and s[0].shape == (9,)
    assert np.allclose(s[0][:3], [10.0, 0.0, -3.0]) and s[0][7] == 1.0 and s[0][8] == 0.0
    for t, x in [(2.0, 12.0), (3.0, 22.0)]:
        pos = np.array([[x, 0.0, -3.0], [8.0, 3.0, -3.0]])
        w.step(t, 1.0, pos, np.zeros((2, 3)))
    assert w.finished[0] and not w.finished[1]
    assert w.elapsed_s()[0] == pytest.approx((2.0 + 0.8) - 1.0)  # crossed x = 20 at 80 % of the last step
    w.mark_dnf(1, "ground")
    w.mark_dnf(1, "something else")
    w.mark_dnf(0, "ground")  # finished: no effect
    m = w.metrics()
    assert m["n_finished"] == 1 and m["n_dnf"] == 1
    assert m["drones"][0]["finished"] and m["drones"][0]["rings_passed"] == 2 and m["drones"][0]["dnf_reason"] is None
    assert m["drones"][1]["dnf_reason"] == "ground" and m["drones"][1]["time_s"] is None
    assert w.sensors(3.0, pos, np.zeros((2, 3)), np.random.default_rng(0)) == {}


def test_crossings_before_race_start_do_not_count() -> None:
    w = RingWorld(two_rings(start_t_s=5.0), 1, 0)
    fly_segment(w, np.array([9.9, 0.0, -3.0]), np.array([10.1, 0.0, -3.0]), t0=1.0)
    assert w.next_ring[0] == 0


def test_ring_quaternion_rotates_x_onto_normal() -> None:
    cfg = two_rings()
    cfg["rings"][1]["normal_ned"] = [1.0, 1.0, -0.5]
    w = RingWorld(cfg, 1, 0)
    for q, n in zip(w.quats, w.normals, strict=True):
        qw, qx, qy, qz = q
        x_axis = np.array([1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy + qw * qz), 2 * (qx * qz - qw * qy)])
        assert np.allclose(x_axis, n, atol=1e-12)
        assert np.linalg.norm(q) == pytest.approx(1.0)


def test_mission_start_hook_starts_clock_and_clears_progress() -> None:
    from simulator.worlds.base import World

    World({}, 1, 0).on_mission_start(1.0)  # base: a no-op
    w = RingWorld(two_rings(), 2, 0)
    w.mark_dnf(1, "hard touchdown")
    w.next_ring[0] = 1
    w.on_mission_start(12.5)
    assert w.start_t_s == 12.5 and w.next_ring[0] == 0
    assert w.dnf[1] and w.dnf_reason[1] == "hard touchdown"  # a DNF from before the start stands


def test_scenario_world_file_by_name_and_overrides() -> None:
    from fleet.scenario import ScenarioError, parse_scenario

    doc = {"world": {"kind": "rings", "file": "race", "time_limit_s": 30.0, "spawn": {"yaw_jitter_deg": 0.0}},
           "controller": {"name": "lqr_race"}}
    sc = parse_scenario(doc)
    assert len(sc.world.params["rings"]) == 10 and sc.world.params["time_limit_s"] == 30.0
    assert sc.world.params["spawn"]["yaw_jitter_deg"] == 0.0
    assert sc.world.params["spawn"]["centre_ned_m"] == [-4.0, 0.0, 0.0]  # merged from the file
    assert "file" not in sc.world.params
    with pytest.raises(ScenarioError, match="world.time_limt_s: unknown key"):
        parse_scenario({"world": {"kind": "rings", "file": "race", "time_limt_s": 1.0},
                        "controller": {"name": "lqr_race"}})
    with pytest.raises(ScenarioError, match="world.file"):
        parse_scenario({"world": {"kind": "rings", "file": "nope.toml"}, "controller": {"name": "lqr_race"}})
