"""Collision and proximity helpers over drone positions (n, 3) in metres (any common frame).

Drones are spheres of radius `collision_radius_m`. Small swarms use dense broadcasting (O(n^2) but
no tree build); large ones use scipy's cKDTree. `BRUTE_FORCE_MAX_N` is the switch point.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

BRUTE_FORCE_MAX_N = 128


def _select(pos_m: np.ndarray, active: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    pos = np.asarray(pos_m, dtype=float).reshape(-1, 3)
    idx = np.arange(pos.shape[0]) if active is None else np.flatnonzero(np.asarray(active, dtype=bool))
    return pos[idx], idx


def pairs_within(pos_m: np.ndarray, dist_m: float, active: np.ndarray | None = None) -> np.ndarray:
    """Index pairs (k, 2), i < j, sorted, of drones strictly closer than dist_m; `active` masks drones in."""
    p, idx = _select(pos_m, active)
    if p.shape[0] < 2:
        return np.zeros((0, 2), dtype=np.intp)
    if p.shape[0] <= BRUTE_FORCE_MAX_N:
        d2 = np.sum((p[:, None, :] - p[None, :, :]) ** 2, axis=-1)
        a, b = np.nonzero(np.triu(d2 < dist_m * dist_m, k=1))
        pairs = np.stack([a, b], axis=1)
    else:
        pairs = cKDTree(p).query_pairs(dist_m, output_type="ndarray")
        if pairs.size:
            d = np.linalg.norm(p[pairs[:, 0]] - p[pairs[:, 1]], axis=1)
            pairs = pairs[d < dist_m]
    if pairs.size == 0:
        return np.zeros((0, 2), dtype=np.intp)
    out = np.sort(idx[pairs], axis=1)
    return out[np.lexsort((out[:, 1], out[:, 0]))]


def colliding_pairs(pos_m: np.ndarray, radius_m: float, active: np.ndarray | None = None) -> np.ndarray:
    """Pairs (k, 2), i < j, of drones whose spheres overlap (centre distance < 2 radius_m)."""
    return pairs_within(pos_m, 2.0 * radius_m, active)


def colliding_mask(pos_m: np.ndarray, radius_m: float, active: np.ndarray | None = None) -> np.ndarray:
    """(n,) bool: drones in at least one colliding pair."""
    n = np.asarray(pos_m).reshape(-1, 3).shape[0]
    mask = np.zeros(n, dtype=bool)
    pairs = colliding_pairs(pos_m, radius_m, active)
    mask[pairs.ravel()] = True
    return mask


def nearest_neighbour_distances(pos_m: np.ndarray, active: np.ndarray | None = None) -> np.ndarray:
    """(n,) distance (m) from each drone to its nearest other (active) drone; inf if none.

    With `active`, inactive drones get inf and are not anyone's neighbour.
    """
    pos = np.asarray(pos_m, dtype=float).reshape(-1, 3)
    out = np.full(pos.shape[0], np.inf)
    p, idx = _select(pos, active)
    if p.shape[0] < 2:
        return out
    if p.shape[0] <= BRUTE_FORCE_MAX_N:
        d2 = np.sum((p[:, None, :] - p[None, :, :]) ** 2, axis=-1)
        np.fill_diagonal(d2, np.inf)
        out[idx] = np.sqrt(d2.min(axis=1))
    else:
        d, _ = cKDTree(p).query(p, k=2)
        out[idx] = d[:, 1]
    return out


def min_pairwise_distance(pos_m: np.ndarray, active: np.ndarray | None = None) -> float:
    """Smallest centre distance (m) between any two (active) drones; inf with fewer than two."""
    return float(np.min(nearest_neighbour_distances(pos_m, active), initial=np.inf))


def ground_contact(pos_ned_m: np.ndarray, ground_z_m: float = 0.0, radius_m: float = 0.0) -> np.ndarray:
    """(n,) bool: a sphere of radius_m around the centre touches the plane z_ned = ground_z_m."""
    return np.asarray(pos_ned_m, dtype=float).reshape(-1, 3)[:, 2] + radius_m >= ground_z_m


def spheres_hit_boxes(
    pos_m: np.ndarray, radius_m: float, box_min_m: np.ndarray, box_max_m: np.ndarray
) -> np.ndarray:
    """(n,) index of the first axis-aligned box (m,) each sphere touches, -1 if none.

    Boxes are given by corners box_min_m (m, 3) <= box_max_m (m, 3), same frame as pos_m.
    """
    pos = np.asarray(pos_m, dtype=float).reshape(-1, 3)
    lo = np.asarray(box_min_m, dtype=float).reshape(-1, 3)
    hi = np.asarray(box_max_m, dtype=float).reshape(-1, 3)
    if lo.shape[0] == 0:
        return np.full(pos.shape[0], -1, dtype=np.intp)
    closest = np.clip(pos[:, None, :], lo[None], hi[None])  # (n, m, 3)
    hit = np.sum((closest - pos[:, None, :]) ** 2, axis=-1) <= radius_m * radius_m
    first = np.argmax(hit, axis=1)
    return np.where(hit.any(axis=1), first, -1)
