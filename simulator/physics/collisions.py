"""Collision and proximity helpers over drone positions (n, 3) in metres (any common frame).

Drones are spheres of radius `collision_radius_m`. Small swarms use dense broadcasting (O(n^2) but
no tree build); large ones use scipy's cKDTree. `BRUTE_FORCE_MAX_N` is the switch point.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from simulator.physics._numba import jit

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


# ---- compiled fast path for the simulator's per-10-ms check -----------------------------------

@jit
def _sweep_kernel(pos, order, dist2, dist, sqrt_rule, pairs_out):
    """Sort-and-sweep over x: (min squared distance over all pairs, number of close pairs).

    `order` lists the candidate drones by ascending x. A pair is close when d2 < dist2
    (sqrt_rule False, the dense rule of pairs_within) or sqrt(d2) < dist (sqrt_rule True, the
    cKDTree rule). d2 = (dx*dx + dy*dy) + dz*dz, the same operations in the same order as the
    numpy reference, and d2 >= dx*dx in floating point, so stopping the sweep once dx*dx exceeds
    both the best d2 and dist2 misses nothing. Pairs beyond len(pairs_out) are counted, not stored.
    """
    m = order.shape[0]
    best = np.inf
    count = 0
    cap = pairs_out.shape[0]
    for a in range(m):
        i = order[a]
        xi, yi, zi = pos[i, 0], pos[i, 1], pos[i, 2]
        for b in range(a + 1, m):
            j = order[b]
            dx = xi - pos[j, 0]
            dxx = dx * dx
            if dxx > best and dxx > dist2:
                break
            dy = yi - pos[j, 1]
            dz = zi - pos[j, 2]
            d2 = (dxx + dy * dy) + dz * dz
            if d2 < best:
                best = d2
            close = np.sqrt(d2) < dist if sqrt_rule else d2 < dist2
            if close:
                if count < cap:
                    pairs_out[count, 0] = min(i, j)
                    pairs_out[count, 1] = max(i, j)
                count += 1
    return best, count


def min_distance_and_pairs(pos_m: np.ndarray, radius_m: float,
                           active: np.ndarray | None = None) -> tuple[float, np.ndarray]:
    """(min_pairwise_distance(pos, active), colliding_pairs(pos, radius, active)) in one compiled pass.

    Bit-identical to the two reference functions (tests/unit/test_physics_collisions.py), and
    O(n k) instead of O(n^2) numpy temporaries or two cKDTree builds.
    """
    pos = np.ascontiguousarray(np.asarray(pos_m, dtype=np.float64).reshape(-1, 3))
    idx = np.arange(pos.shape[0]) if active is None else np.flatnonzero(np.asarray(active, dtype=bool))
    if idx.size < 2:
        return float(np.inf), np.zeros((0, 2), dtype=np.intp)
    order = idx[np.argsort(pos[idx, 0], kind="stable")].astype(np.intp)
    dist = 2.0 * radius_m
    buf = np.empty((4 * idx.size + 16, 2), dtype=np.intp)
    best, count = _sweep_kernel(pos, order, dist * dist, dist, idx.size > BRUTE_FORCE_MAX_N, buf)
    if count > buf.shape[0]:  # a pile-up: let the reference build the list
        return float(np.sqrt(best)), colliding_pairs(pos, radius_m, active)
    pairs = buf[:count]
    if count > 1:
        pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]
    return float(np.sqrt(best)), pairs
