"""Geofence: inclusion/exclusion polygons and circles plus PX4's distance limits (pure, no MAVLink).

World NED, metres; fences are horizontal (north, east) shapes with no altitude, as PX4's (the
vertical limit is GF_MAX_VER_DIST). The MAVLink side builds a `Fence` from the FENCE mission type
(lat/lon converted to NED at upload); the autopilot calls `Geofence.check` at the position-loop
rate and applies GF_ACTION to the drones that newly breached.

Rules (PX4 navigator/geofence.cpp): a position is allowed when it is inside at least one inclusion
shape (if there are any) and outside every exclusion shape; GF_MAX_HOR_DIST / GF_MAX_VER_DIST limit
the horizontal distance from home and the height above home (0 = off). Only armed drones in the air
are checked. A breach is counted and acted on once, when the drone goes from allowed to breached;
the next breach needs the drone back inside first.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from simulator.autopilot.params import ParamDef

GF_NONE, GF_WARN, GF_HOLD, GF_RTL, GF_TERMINATE, GF_LAND = 0, 1, 2, 3, 4, 5
ACTION_NAMES = {GF_NONE: "none", GF_WARN: "warning", GF_HOLD: "holding", GF_RTL: "returning",
                GF_TERMINATE: "terminating", GF_LAND: "landing"}

PARAM_DEFS = [
    ParamDef("GF_ACTION", GF_HOLD, 0, 5, is_int=True,
             doc="geofence breach action: 0 none, 1 warning, 2 hold, 3 return, 4 terminate (motors off), 5 land"),
    ParamDef("GF_MAX_HOR_DIST", 0.0, 0.0, 10000.0, doc="max horizontal distance from home (m), 0 = off"),
    ParamDef("GF_MAX_VER_DIST", 0.0, 0.0, 10000.0, doc="max height above home (m), 0 = off"),
]


def points_in_polygon(points_ne_m: np.ndarray, vertices_ne_m: np.ndarray) -> np.ndarray:
    """(k,2) points, (m,2) polygon vertices (either winding, not closed) -> (k,) bool inside
    (even-odd ray casting towards +east, vectorised over points and edges; points exactly on an
    edge may fall either way)."""
    p = np.asarray(points_ne_m, dtype=float).reshape(-1, 2)
    v = np.asarray(vertices_ne_m, dtype=float).reshape(-1, 2)
    a = v
    b = np.roll(v, -1, axis=0)
    px, py = p[:, 0:1], p[:, 1:2]  # north, east
    ax, ay, bx, by = a[:, 0], a[:, 1], b[:, 0], b[:, 1]
    straddle = (ax > px) != (bx > px)  # the edge crosses the point's north coordinate
    with np.errstate(divide="ignore", invalid="ignore"):
        y_cross = ay + (px - ax) * (by - ay) / (bx - ax)
    hits = straddle & (py < y_cross)
    return (np.count_nonzero(hits, axis=1) % 2) == 1


@dataclass(frozen=True)
class Polygon:
    vertices_ne_m: np.ndarray  # (m, 2) north, east; m >= 3
    inclusion: bool = True


@dataclass(frozen=True)
class Circle:
    center_ne_m: tuple[float, float]
    radius_m: float
    inclusion: bool = True


@dataclass(frozen=True)
class Fence:
    """A drone's fence shapes (empty: no shape fence; the distance limits still apply)."""

    polygons: tuple[Polygon, ...] = ()
    circles: tuple[Circle, ...] = ()
    key: tuple = field(default=(), compare=False)

    @staticmethod
    def make(polygons: Sequence[Polygon] = (), circles: Sequence[Circle] = ()) -> Fence:
        for pg in polygons:
            if np.asarray(pg.vertices_ne_m).shape[0] < 3 or not np.all(np.isfinite(pg.vertices_ne_m)):
                raise ValueError("a fence polygon needs >= 3 finite vertices")
        for c in circles:
            if not (np.isfinite(c.radius_m) and c.radius_m > 0 and np.all(np.isfinite(c.center_ne_m))):
                raise ValueError("a fence circle needs a finite centre and a radius > 0")
        key = (tuple((bool(pg.inclusion), tuple(np.round(np.asarray(pg.vertices_ne_m, float), 6).ravel().tolist()))
                     for pg in polygons),
               tuple((bool(c.inclusion), float(c.center_ne_m[0]), float(c.center_ne_m[1]), float(c.radius_m))
                     for c in circles))
        return Fence(tuple(polygons), tuple(circles), key)

    @property
    def empty(self) -> bool:
        return not self.polygons and not self.circles

    def allowed(self, points_ne_m: np.ndarray) -> np.ndarray:
        """(k,2) -> (k,) True where the point is inside the fence (see the module rules)."""
        p = np.asarray(points_ne_m, dtype=float).reshape(-1, 2)
        k = p.shape[0]
        any_incl = False
        in_incl = np.zeros(k, dtype=bool)
        in_excl = np.zeros(k, dtype=bool)
        for pg in self.polygons:
            inside = points_in_polygon(p, pg.vertices_ne_m)
            if pg.inclusion:
                any_incl = True
                in_incl |= inside
            else:
                in_excl |= inside
        for c in self.circles:
            inside = np.hypot(p[:, 0] - c.center_ne_m[0], p[:, 1] - c.center_ne_m[1]) <= c.radius_m
            if c.inclusion:
                any_incl = True
                in_incl |= inside
            else:
                in_excl |= inside
        return (in_incl | (not any_incl)) & ~in_excl


EMPTY_FENCE = Fence.make()


class Geofence:
    """Per-drone fences, breach state and counters."""

    def __init__(self, n: int) -> None:
        self.n = n
        self.fences: list[Fence] = [EMPTY_FENCE] * n
        self.fenced = np.zeros(n, dtype=bool)  # drone i has a non-empty fence
        self.breached = np.zeros(n, dtype=bool)
        self.breaches = np.zeros(n, dtype=np.int64)  # breach counter per drone

    def set_fence(self, i: int, fence: Fence) -> None:
        self.fences[i] = fence
        self.fenced[i] = not fence.empty

    def idle(self, max_hor_m: np.ndarray, max_ver_m: np.ndarray) -> bool:
        """Nothing to check: no fence, no distance limit, no breach in progress (the usual case;
        the autopilot then skips the check at no per-drone cost)."""
        return not (self.fenced.any() or self.breached.any() or (max_hor_m > 0).any() or (max_ver_m > 0).any())

    def violations(self, pos_ned_m: np.ndarray, home_ned_m: np.ndarray, max_hor_m: np.ndarray,
                   max_ver_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(n,) bool violated, (n,) int reason code (0 fence, 1 horizontal distance, 2 height)."""
        n = self.n
        rel = pos_ned_m - home_ned_m
        hor = np.hypot(rel[:, 0], rel[:, 1])
        height = -rel[:, 2]
        too_far = (max_hor_m > 0) & (hor > max_hor_m)
        too_high = (max_ver_m > 0) & (height > max_ver_m)
        outside = np.zeros(n, dtype=bool)
        groups: dict[tuple, list[int]] = {}
        for i in np.flatnonzero(self.fenced).tolist():
            groups.setdefault(self.fences[i].key, []).append(i)
        for rows in groups.values():
            idx = np.array(rows)
            outside[idx] = ~self.fences[rows[0]].allowed(pos_ned_m[idx, :2])
        reason = np.where(outside, 0, np.where(too_far, 1, 2))
        return outside | too_far | too_high, reason

    def check(self, pos_ned_m: np.ndarray, home_ned_m: np.ndarray, active: np.ndarray, max_hor_m: np.ndarray,
              max_ver_m: np.ndarray) -> list[tuple[int, str]]:
        """Update the breach state of the `active` drones (armed, in the air); returns the drones
        that newly breached, each with a reason text, and counts them."""
        violated, reason = self.violations(pos_ned_m, home_ned_m, max_hor_m, max_ver_m)
        violated &= active
        new = violated & ~self.breached
        self.breached = violated
        out = []
        rel = pos_ned_m - home_ned_m
        for i in np.flatnonzero(new).tolist():
            self.breaches[i] += 1
            r = int(reason[i])
            if r == 0:
                text = "outside fence"
            elif r == 1:
                text = f"{float(np.hypot(rel[i, 0], rel[i, 1])):.0f} m from home > {float(max_hor_m[i]):g}"
            else:
                text = f"{float(-rel[i, 2]):.0f} m above home > {float(max_ver_m[i]):g}"
            out.append((i, text))
        return out

    def sensor_status(self, rows: np.ndarray, max_hor_m: np.ndarray, max_ver_m: np.ndarray,
                      action: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """SYS_STATUS geofence bits of drones `rows` (the params are already per row): present =
        a fence shape or a distance limit is set, enabled = present and GF_ACTION acts (not 0),
        healthy = not breached (also when absent, so a client never reads a missing fence as a
        breach)."""
        rows = np.asarray(rows, dtype=np.intp)
        shaped = np.array([not self.fences[i].empty for i in rows.tolist()], dtype=bool)
        present = shaped | (np.asarray(max_hor_m) > 0) | (np.asarray(max_ver_m) > 0)
        return present, present & (np.asarray(action) != GF_NONE), ~self.breached[rows]
