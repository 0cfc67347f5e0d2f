"""Static obstacle geometry for the formation world: spheres, axis-aligned boxes, vertical columns.

All coordinates are world NED metres (z down; a column standing on the ground at z = 0 and 20 m
tall spans z in [-20, 0]). Distances are vectorised: `signed_distance(points (n,3)) -> (n,m)` for m
obstacles (negative inside), `closest_points(points) -> (n,m,3)` (the nearest surface point).

Files (TOML) list obstacles as arrays of tables; papers' z-up coordinates are not used here, the
file is NED already (see simulator/worlds/data/formation_default.toml):

    [[sphere]]  name, center_ned_m = [n, e, d], radius_m
    [[box]]     name, min_ned_m = [n, e, d], max_ned_m = [n, e, d]
    [[column]]  name, center_ne_m = [n, e], radius_m, top_alt_m (height above ground), base_alt_m = 0

Every obstacle may carry `known = false` (absent from the companions' prior map; found only by
sensing). `GridSpec` is the shared cell geometry of the grid world and the planner.
"""

from __future__ import annotations

import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

KINDS = ("sphere", "box", "column")


class ObstacleError(ValueError):
    """Bad obstacle file or value; the message names the offending key."""


@dataclass(frozen=True)
class GridSpec:
    """A regular grid of cubic cells. Index (i, j, k) = (north, east, altitude level).

    Cell (i, j, k) has centre NED = origin + ((i+0.5) c, (j+0.5) c, -(k+0.5) c), i.e. level k = 0 is
    the layer just above the ground plane z = origin[2]. The paper's grid (nx, ny, nz) =
    (30, 40, 15) in its z-up (x, y, z) frame maps to shape (n_north, n_east, n_up) = (40, 30, 15).
    """

    shape: tuple[int, int, int] = (40, 30, 15)
    cell_m: float = 2.0
    origin_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def centers(self, idx: np.ndarray) -> np.ndarray:
        """Cell indices (..., 3) int -> cell centres (..., 3) NED m."""
        idx = np.asarray(idx, dtype=float)
        o = np.asarray(self.origin_ned_m)
        c = self.cell_m
        return np.stack(
            [o[0] + (idx[..., 0] + 0.5) * c, o[1] + (idx[..., 1] + 0.5) * c, o[2] - (idx[..., 2] + 0.5) * c], axis=-1
        )

    def cell_of(self, p_ned_m: np.ndarray) -> np.ndarray:
        """NED points (..., 3) -> cell indices (..., 3) int (may lie outside the grid)."""
        p = np.asarray(p_ned_m, dtype=float)
        o = np.asarray(self.origin_ned_m)
        c = self.cell_m
        f = np.stack([(p[..., 0] - o[0]) / c, (p[..., 1] - o[1]) / c, (o[2] - p[..., 2]) / c], axis=-1)
        return np.floor(f).astype(int)

    def inside(self, idx: np.ndarray) -> np.ndarray:
        """Bool (...) whether cell indices (..., 3) lie in the grid."""
        idx = np.asarray(idx)
        return np.all((idx >= 0) & (idx < np.asarray(self.shape)), axis=-1)

    def all_centers(self) -> np.ndarray:
        """Centres of every cell, shape (X, Y, Z, 3)."""
        ii = np.stack(np.meshgrid(*(np.arange(s) for s in self.shape), indexing="ij"), axis=-1)
        return self.centers(ii)


@dataclass
class ObstacleSet:
    """Arrays of spheres, boxes and vertical columns (NED metres), with names and `known` flags."""

    sphere_center: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    sphere_radius: np.ndarray = field(default_factory=lambda: np.zeros(0))
    box_min: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    box_max: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    col_center_ne: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    col_radius: np.ndarray = field(default_factory=lambda: np.zeros(0))
    col_z_top: np.ndarray = field(default_factory=lambda: np.zeros(0))  # NED z of the top (negative)
    col_z_bottom: np.ndarray = field(default_factory=lambda: np.zeros(0))  # NED z of the base
    names: list[str] = field(default_factory=list)  # order: spheres, boxes, columns
    known: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))

    @property
    def count(self) -> int:
        return len(self.sphere_radius) + len(self.box_min) + len(self.col_radius)

    # ---- geometry -----------------------------------------------------------------------
    def signed_distance(self, points_ned_m: np.ndarray) -> np.ndarray:
        """Signed distance (n, m) in m from points (n, 3) to each obstacle surface (< 0 inside)."""
        return self._query(points_ned_m)[0]

    def closest_points(self, points_ned_m: np.ndarray) -> np.ndarray:
        """Nearest surface point (n, m, 3) NED of each obstacle to each point (n, 3)."""
        return self._query(points_ned_m)[1]

    def query(self, points_ned_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(signed distance (n, m), closest surface points (n, m, 3)) in one pass."""
        return self._query(points_ned_m)

    def _query(self, points_ned_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p = np.asarray(points_ned_m, dtype=float).reshape(-1, 3)
        ds, cs = [], []
        if len(self.sphere_radius):
            d_vec = p[:, None, :] - self.sphere_center[None]
            r = np.linalg.norm(d_vec, axis=-1)
            safe = np.where(r > 1e-12, r, 1.0)
            u = np.where(r[..., None] > 1e-12, d_vec / safe[..., None], np.array([0.0, 0.0, -1.0]))
            ds.append(r - self.sphere_radius[None])
            cs.append(self.sphere_center[None] + u * self.sphere_radius[None, :, None])
        if len(self.box_min):
            lo, hi = self.box_min[None], self.box_max[None]
            c = 0.5 * (lo + hi)
            h = 0.5 * (hi - lo)
            rel = p[:, None, :] - c
            q = np.abs(rel) - h  # (n, m, 3)
            outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
            inside = np.minimum(q.max(axis=-1), 0.0)
            ds.append(outside + inside)
            cp = np.clip(p[:, None, :], lo, hi)
            # inside: push to the nearest face
            ins = np.all(q <= 0.0, axis=-1)
            if np.any(ins):
                ax = np.argmax(q, axis=-1)  # axis with the smallest depth
                face = c + np.sign(rel) * h
                face = np.where(rel == 0.0, hi, face)
                onehot = np.arange(3)[None, None, :] == ax[..., None]
                cp_in = np.where(onehot, face, p[:, None, :])
                cp = np.where(ins[..., None], cp_in, cp)
            cs.append(cp)
        if len(self.col_radius):
            dxy = p[:, None, :2] - self.col_center_ne[None]
            rxy = np.linalg.norm(dxy, axis=-1)
            dr = rxy - self.col_radius[None]
            zc = 0.5 * (self.col_z_top + self.col_z_bottom)[None]
            hz = 0.5 * (self.col_z_bottom - self.col_z_top)[None]
            relz = p[:, None, 2] - zc
            qz = np.abs(relz) - hz
            qq = np.stack([dr, qz], axis=-1)
            ds.append(np.linalg.norm(np.maximum(qq, 0.0), axis=-1) + np.minimum(qq.max(axis=-1), 0.0))
            safe = np.where(rxy > 1e-12, rxy, 1.0)
            uxy = np.where(rxy[..., None] > 1e-12, dxy / safe[..., None], np.array([1.0, 0.0]))
            r_cl = np.minimum(rxy, self.col_radius[None])
            z_cl = np.clip(p[:, None, 2], self.col_z_top[None], self.col_z_bottom[None])
            ins = (dr <= 0) & (qz <= 0)
            side = dr >= qz  # inside: the side wall is nearer than the caps
            r_cl = np.where(ins & side, self.col_radius[None], r_cl)
            z_cl = np.where(ins & ~side, zc + np.sign(relz + 1e-300) * hz, z_cl)
            cxy = self.col_center_ne[None] + uxy * r_cl[..., None]
            cs.append(np.concatenate([cxy, z_cl[..., None]], axis=-1))
        if not ds:
            return np.zeros((len(p), 0)), np.zeros((len(p), 0, 3))
        return np.concatenate(ds, axis=1), np.concatenate(cs, axis=1)

    def min_distance(self, points_ned_m: np.ndarray) -> np.ndarray:
        """Distance (n,) from each point to the nearest obstacle (+inf with no obstacles)."""
        d = self.signed_distance(points_ned_m)
        return d.min(axis=1) if d.shape[1] else np.full(d.shape[0], np.inf)

    def occupancy(self, grid: GridSpec, inflate_m: float = 0.0, only_known: bool = False) -> np.ndarray:
        """Bool (X, Y, Z): cells whose centre lies within inflate_m of an obstacle (or inside one).

        A cell is also blocked when the obstacle cuts it although its centre is outside: the centre
        test uses inflate_m + half the cell diagonal is NOT applied; use inflate_m >= cell_m/2 to be
        conservative.
        """
        src = self.subset(self.known) if only_known else self
        ctr = grid.all_centers().reshape(-1, 3)
        if src.count == 0:
            return np.zeros(grid.shape, dtype=bool)
        out = np.zeros(len(ctr), dtype=bool)
        for s in range(0, len(ctr), 8192):  # chunked: (8192, m) at a time
            out[s : s + 8192] = src.min_distance(ctr[s : s + 8192]) < inflate_m
        return out.reshape(grid.shape)

    def subset(self, mask: np.ndarray) -> ObstacleSet:
        """Obstacles where mask (m,) is True, same order."""
        mask = np.asarray(mask, dtype=bool)
        ns, nb = len(self.sphere_radius), len(self.box_min)
        ms, mb, mc = mask[:ns], mask[ns : ns + nb], mask[ns + nb :]
        return ObstacleSet(
            self.sphere_center[ms], self.sphere_radius[ms], self.box_min[mb], self.box_max[mb],
            self.col_center_ne[mc], self.col_radius[mc], self.col_z_top[mc], self.col_z_bottom[mc],
            [n for n, k in zip(self.names, mask, strict=True) if k], self.known[mask],
        )  # fmt: skip

    # ---- loading / generation -----------------------------------------------------------
    @classmethod
    def from_dict(cls, data: Mapping[str, Any], source: str = "<dict>") -> ObstacleSet:
        """Build from {"sphere": [...], "box": [...], "column": [...]} (other top-level keys ignored)."""
        sph, box, col = data.get("sphere", []), data.get("box", []), data.get("column", [])
        names: list[str] = []
        known: list[bool] = []

        def num(item: Mapping[str, Any], key: str, where: str, n: int | None = None, positive: bool = False) -> Any:
            if key not in item:
                raise ObstacleError(f"{source}: {where}: missing '{key}'")
            v = item[key]
            try:
                a = np.asarray(v, dtype=float)
            except (TypeError, ValueError):
                raise ObstacleError(f"{source}: {where}: '{key}' must be numeric, got {v!r}") from None
            if (n is None and a.ndim != 0) or (n is not None and a.shape != (n,)) or not np.all(np.isfinite(a)):
                raise ObstacleError(f"{source}: {where}: '{key}' must be {n or 1} finite number(s), got {v!r}")
            if positive and np.any(a <= 0):
                raise ObstacleError(f"{source}: {where}: '{key}' must be > 0, got {v!r}")
            return a

        allowed = {
            "sphere": {"name", "known", "center_ned_m", "radius_m"},
            "box": {"name", "known", "min_ned_m", "max_ned_m"},
            "column": {"name", "known", "center_ne_m", "radius_m", "top_alt_m", "base_alt_m"},
        }
        for kind, items in (("sphere", sph), ("box", box), ("column", col)):
            if not isinstance(items, list):
                raise ObstacleError(f"{source}: '{kind}' must be an array of tables")
            for k, it in enumerate(items):
                where = f"{kind}[{k}]"
                if not isinstance(it, Mapping):
                    raise ObstacleError(f"{source}: {where} must be a table")
                bad = sorted(set(it) - allowed[kind])
                if bad:
                    raise ObstacleError(f"{source}: {where}: unknown key(s) {bad}; allowed {sorted(allowed[kind])}")
                names.append(str(it.get("name", f"{kind}{k}")))
                kn = it.get("known", True)
                if not isinstance(kn, bool):
                    raise ObstacleError(f"{source}: {where}: 'known' must be true/false")
                known.append(kn)
        s_c = np.array([num(it, "center_ned_m", f"sphere[{k}]", 3) for k, it in enumerate(sph)]).reshape(-1, 3)
        s_r = np.array([num(it, "radius_m", f"sphere[{k}]", positive=True) for k, it in enumerate(sph)])
        b_lo = np.array([num(it, "min_ned_m", f"box[{k}]", 3) for k, it in enumerate(box)]).reshape(-1, 3)
        b_hi = np.array([num(it, "max_ned_m", f"box[{k}]", 3) for k, it in enumerate(box)]).reshape(-1, 3)
        if np.any(b_hi <= b_lo):
            raise ObstacleError(f"{source}: box: 'max_ned_m' must exceed 'min_ned_m' on every axis")
        c_c = np.array([num(it, "center_ne_m", f"column[{k}]", 2) for k, it in enumerate(col)]).reshape(-1, 2)
        c_r = np.array([num(it, "radius_m", f"column[{k}]", positive=True) for k, it in enumerate(col)])
        c_top = np.array([num(it, "top_alt_m", f"column[{k}]", positive=True) for k, it in enumerate(col)])
        c_base = np.array([float(it.get("base_alt_m", 0.0)) for it in col])
        if np.any(c_base >= c_top):
            raise ObstacleError(f"{source}: column: 'base_alt_m' must be below 'top_alt_m'")
        return cls(
            s_c, s_r.reshape(-1), b_lo, b_hi, c_c, c_r.reshape(-1), -c_top.reshape(-1), -c_base.reshape(-1),
            names, np.array(known, dtype=bool),
        )  # fmt: skip

    @classmethod
    def from_toml(cls, path: str | Path) -> ObstacleSet:
        p = Path(path)
        try:
            with p.open("rb") as fh:
                data = tomllib.load(fh)
        except tomllib.TOMLDecodeError as exc:
            raise ObstacleError(f"{p}: invalid TOML: {exc}") from exc
        return cls.from_dict(data, source=str(p))

    def to_dict(self) -> dict[str, list[dict[str, Any]]]:
        """Inverse of from_dict (for writing a generated map to TOML)."""
        out: dict[str, list[dict[str, Any]]] = {"sphere": [], "box": [], "column": []}
        k = 0
        for c, r in zip(self.sphere_center, self.sphere_radius, strict=True):
            out["sphere"].append({"name": self.names[k], "known": bool(self.known[k]),
                                  "center_ned_m": c.tolist(), "radius_m": float(r)})  # fmt: skip
            k += 1
        for lo, hi in zip(self.box_min, self.box_max, strict=True):
            out["box"].append({"name": self.names[k], "known": bool(self.known[k]),
                               "min_ned_m": lo.tolist(), "max_ned_m": hi.tolist()})  # fmt: skip
            k += 1
        for c, r, zt, zb in zip(self.col_center_ne, self.col_radius, self.col_z_top, self.col_z_bottom, strict=True):
            out["column"].append({"name": self.names[k], "known": bool(self.known[k]), "center_ne_m": c.tolist(),
                                  "radius_m": float(r), "top_alt_m": float(-zt), "base_alt_m": float(-zb)})  # fmt: skip
            k += 1
        return out

    @classmethod
    def generate(
        cls,
        seed: int,
        grid: GridSpec,
        n_columns: int = 8,
        n_boxes: int = 3,
        n_spheres: int = 3,
        keep_free: Sequence[np.ndarray] = (),
        keep_free_radius_m: float = 6.0,
    ) -> ObstacleSet:
        """Random obstacles inside the grid volume (seeded). Points in keep_free stay >= the radius away."""
        rng = np.random.default_rng(seed)
        ext = np.array(grid.shape) * grid.cell_m
        o = np.asarray(grid.origin_ned_m)
        free = np.asarray(keep_free, dtype=float).reshape(-1, 3)

        def ok(cand: ObstacleSet) -> bool:
            return len(free) == 0 or bool(np.all(cand.min_distance(free) > keep_free_radius_m))

        items: dict[str, list[dict[str, Any]]] = {"sphere": [], "box": [], "column": []}
        tries = 0
        while (len(items["column"]) < n_columns or len(items["box"]) < n_boxes
               or len(items["sphere"]) < n_spheres) and tries < 2000:  # fmt: skip
            tries += 1
            if len(items["column"]) < n_columns:
                kind = "column"
                it: dict[str, Any] = {
                    "center_ne_m": [o[0] + rng.uniform(0.1, 0.9) * ext[0], o[1] + rng.uniform(0.1, 0.9) * ext[1]],
                    "radius_m": float(rng.uniform(1.5, 4.0)),
                    "top_alt_m": float(rng.uniform(0.4, 1.0) * ext[2]),
                }
            elif len(items["box"]) < n_boxes:
                kind = "box"
                lo = [o[0] + rng.uniform(0.1, 0.8) * ext[0], o[1] + rng.uniform(0.1, 0.8) * ext[1], o[2]]
                size = rng.uniform([3.0, 3.0, 0.3 * ext[2]], [10.0, 10.0, 0.7 * ext[2]])
                it = {"min_ned_m": [lo[0], lo[1], o[2] - size[2]],
                      "max_ned_m": [lo[0] + size[0], lo[1] + size[1], o[2]]}  # fmt: skip
            else:
                kind = "sphere"
                it = {
                    "center_ned_m": [o[0] + rng.uniform(0.1, 0.9) * ext[0], o[1] + rng.uniform(0.1, 0.9) * ext[1],
                                     o[2] - rng.uniform(0.2, 0.8) * ext[2]],
                    "radius_m": float(rng.uniform(2.0, 5.0)),
                }  # fmt: skip
            it["name"] = f"{kind}{len(items[kind])}"
            if ok(cls.from_dict({kind: [it]})):
                items[kind].append(it)
        return cls.from_dict(items, source=f"<generated seed={seed}>")


def load_obstacles(spec: str | Path | Mapping[str, Any], base_dir: str | Path | None = None) -> ObstacleSet:
    """A path or packaged map name, or an inline table -> ObstacleSet.

    A relative path is tried against base_dir, the repo root and the cwd; then as a map packaged in
    `simulator.worlds.data` (by its file name, so the old "worlds/formation_default.toml" still works).
    """
    if isinstance(spec, Mapping):
        return ObstacleSet.from_dict(spec)
    p = Path(spec)
    cands = [p] if p.is_absolute() else [Path(base_dir or ".") / p, repo_root() / p, Path.cwd() / p]
    for c in cands:
        if c.is_file():
            return ObstacleSet.from_toml(c)
    if not p.is_absolute():
        res = resources.files("simulator.worlds.data").joinpath(p.name)
        if res.is_file():
            with res.open("rb") as fh:
                try:
                    data = tomllib.load(fh)
                except tomllib.TOMLDecodeError as exc:
                    raise ObstacleError(f"packaged map {p.name}: invalid TOML: {exc}") from exc
            return ObstacleSet.from_dict(data, source=f"packaged map {p.name}")
    raise ObstacleError(f"obstacle map {str(spec)!r}: file not found (tried {', '.join(map(str, cands))} and "
                        f"the packaged maps in simulator/worlds/data)")


def repo_root() -> Path:
    """The repository root (two levels above simulator/worlds)."""
    return Path(__file__).resolve().parents[2]
