"""Obstacle geometry: signed distances and closest points of spheres, boxes, columns."""

from __future__ import annotations

import numpy as np
import pytest

from simulator.worlds.obstacles import GridSpec, ObstacleError, ObstacleSet


def one_of_each() -> ObstacleSet:
    return ObstacleSet.from_dict({
        "sphere": [{"name": "s", "center_ned_m": [0.0, 0.0, -10.0], "radius_m": 2.0}],
        "box": [{"name": "b", "min_ned_m": [10.0, 0.0, -4.0], "max_ned_m": [12.0, 4.0, 0.0]}],
        "column": [{"name": "c", "center_ne_m": [0.0, 20.0], "radius_m": 1.0, "top_alt_m": 10.0}],
    })


def test_signed_distances_known_points() -> None:
    obs = one_of_each()
    pts = np.array([[0.0, 0.0, -15.0], [0.0, 0.0, -10.0], [14.0, 2.0, -2.0], [11.0, 2.0, -2.0],
                    [0.0, 23.0, -5.0], [0.0, 20.0, -13.0], [0.0, 20.0, -5.0]])
    d = obs.signed_distance(pts)
    assert d.shape == (7, 3)
    assert d[0, 0] == pytest.approx(3.0) and d[1, 0] == pytest.approx(-2.0)
    assert d[2, 1] == pytest.approx(2.0) and d[3, 1] == pytest.approx(-1.0)
    assert d[4, 2] == pytest.approx(2.0) and d[5, 2] == pytest.approx(3.0) and d[6, 2] == pytest.approx(-1.0)


def test_closest_points_lie_on_surface_at_reported_distance() -> None:
    obs = one_of_each()
    rng = np.random.default_rng(0)
    pts = rng.uniform([-5, -5, -20], [25, 25, 0], size=(300, 3))
    d, cp = obs.query(pts)
    np.testing.assert_allclose(np.abs(obs.signed_distance(cp.reshape(-1, 3)).reshape(300, 3, 3)
                                      [:, np.arange(3), np.arange(3)]), 0.0, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(cp - pts[:, None], axis=-1), np.abs(d), atol=1e-9)


def test_file_errors_name_the_key() -> None:
    with pytest.raises(ObstacleError, match="radius_m"):
        ObstacleSet.from_dict({"sphere": [{"center_ned_m": [0, 0, 0], "radius_m": -1}]})
    with pytest.raises(ObstacleError, match="colour"):
        ObstacleSet.from_dict({"box": [{"min_ned_m": [0, 0, 0], "max_ned_m": [1, 1, 1], "colour": 1}]})


def test_occupancy_and_generation_are_seeded() -> None:
    g = GridSpec((10, 10, 5), 2.0)
    occ = one_of_each().occupancy(g, 0.0)
    assert occ[tuple(g.cell_of(np.array([11.0, 2.0, -1.0])))] and not occ[9, 0, 4]
    a = ObstacleSet.generate(3, g, 3, 1, 1).to_dict()
    b = ObstacleSet.generate(3, g, 3, 1, 1).to_dict()
    assert a == b and len(a["column"]) == 3
