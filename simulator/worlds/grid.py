"""Grid world with static obstacles for the formation paper (002): kind "grid".

Config keys (world TOML table or dict; all optional):
    shape_cells      [n_north, n_east, n_up] ints, default [40, 30, 15] (the paper's (nx, ny, nz) =
                     (30, 40, 15) in its z-up frame, mapped with (north, east) = (y, x))
    cell_m           cell edge (m), default 2.0 (the paper gives no cell size; 2 m makes an 80 x 60
                     x 30 m volume, flyable for a 5-drone formation)
    origin_ned_m     NED position of the grid corner (cell (0,0,0) lower corner), default [0, 0, 0]
    start_cell       [i, j, k], default [2, 3, 2];   goal_cell [i, j, k], default [37, 26, 3]
    map              obstacle TOML path (relative to the world file / repo root / cwd, else a map packaged
                     in simulator/worlds/data by file name), default "formation_default.toml" (packaged,
                     loaded with importlib.resources); or an inline table {sphere=[..], box=[..], column=[..]}
    sphere/box/column  inline obstacle arrays at the top level (the packaged map file is itself a world:
                     built-in world "formation"); used instead of `map`
    wind             [wind] table (simulator/physics/wind.py WindConfig); read by the world registry
    generate         {seed, n_columns, n_boxes, n_spheres}: random obstacles instead of `map`; start and
                     goal are kept free and a 26-connected free path between them is guaranteed (the
                     seed is advanced until one exists)
    inflate_m        clearance used for the "a path exists" check and `planner_occupancy`, default 5.0
                     (formation radius 4.24 m + margin: the leader path leaves room for the slots)
    sensing_range_m  obstacle sensor range (m, surface distance), default 10.0
    obstacle_noise_m std of the Gaussian noise on sensed closest points (m), default 0.0
    formation_offsets_ned_m  spawn slots relative to the start (list of [n, e, d]); drone i takes
                     slot i (slot 0 = the leader slot at the start); extra drones go on a ring.

Sensors: {"obstacles": {i: (k, 3)}} closest surface points (NED) of the obstacles within range.
hits(): a drone whose sphere (radius_m) touches an obstacle at the new or mid-step position.
Ground contact is the physics' business. truth(): per-drone clearance; metrics(): minimum clearance.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from scipy.ndimage import label

from simulator.worlds.base import Spawn, World, WorldHits, check_wind
from simulator.worlds.obstacles import GridSpec, ObstacleError, ObstacleSet, load_obstacles
from swarm_wire.schema import ScenarioError

DEFAULT_MAP = "formation_default.toml"  # packaged: simulator/worlds/data/
DEFAULT_OFFSETS = [[0.0, 0.0, 0.0], [-3.0, -3.0, 0.0], [-3.0, 3.0, 0.0], [3.0, -3.0, 0.0], [3.0, 3.0, 0.0]]
CONFIG_KEYS = {
    "kind", "shape_cells", "cell_m", "origin_ned_m", "start_cell", "goal_cell", "map", "generate",
    "inflate_m", "sensing_range_m", "obstacle_noise_m", "formation_offsets_ned_m", "base_dir", "sphere", "box",
    "column", "wind", "takeoff_alt_m",
}  # fmt: skip


def _ints(v: Any, key: str, n: int = 3) -> np.ndarray:
    a = np.asarray(v)
    if a.shape != (n,) or not np.all(np.equal(np.mod(a.astype(float), 1), 0)):
        raise ObstacleError(f"grid world: '{key}' must be {n} integers, got {v!r}")
    return a.astype(int)


def _pos(v: Any, key: str, positive: bool = False) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise ObstacleError(f"grid world: '{key}' must be a number, got {v!r}") from None
    if not np.isfinite(f) or (positive and f <= 0) or f < 0:
        raise ObstacleError(f"grid world: '{key}' must be a finite number {'> 0' if positive else '>= 0'}, got {v!r}")
    return f


def connected(blocked: np.ndarray, a: np.ndarray, b: np.ndarray) -> bool:
    """True when cells a and b are free and joined by a 26-connected path of free cells."""
    if blocked[tuple(a)] or blocked[tuple(b)]:
        return False
    lab, _ = label(~blocked, structure=np.ones((3, 3, 3), dtype=bool))
    return bool(lab[tuple(a)] == lab[tuple(b)])


class GridWorld(World):
    """3-D grid world with static obstacles, a start and a goal (NED metres)."""

    kind: ClassVar[str] = "grid"

    def __init__(self, config: Mapping[str, Any], n: int, seed: int) -> None:
        super().__init__(config, n, seed)
        cfg = self.config
        bad = sorted(set(cfg) - CONFIG_KEYS)
        if bad:
            raise ObstacleError(f"grid world: unknown key(s) {bad}; allowed: {sorted(CONFIG_KEYS)}")
        shape = _ints(cfg.get("shape_cells", [40, 30, 15]), "shape_cells")
        if np.any(shape < 2) or np.prod(shape) > 2_000_000:
            raise ObstacleError(f"grid world: 'shape_cells' must be >= 2 each and <= 2e6 cells, got {shape.tolist()}")
        origin = np.asarray(cfg.get("origin_ned_m", [0.0, 0.0, 0.0]), dtype=float)
        if origin.shape != (3,) or not np.all(np.isfinite(origin)):
            raise ObstacleError("grid world: 'origin_ned_m' must be 3 finite numbers")
        self.grid = GridSpec((int(shape[0]), int(shape[1]), int(shape[2])),  # both checked to have 3 entries
                             _pos(cfg.get("cell_m", 2.0), "cell_m", True),
                             (float(origin[0]), float(origin[1]), float(origin[2])))  # fmt: skip
        self.start_cell = _ints(cfg.get("start_cell", [2, 3, 2]), "start_cell")
        self.goal_cell = _ints(cfg.get("goal_cell", [37, 26, 3]), "goal_cell")
        for key, c in (("start_cell", self.start_cell), ("goal_cell", self.goal_cell)):
            if not self.grid.inside(c):
                raise ObstacleError(f"grid world: '{key}' {c.tolist()} outside the grid {shape.tolist()}")
        self.start_ned_m = self.grid.centers(self.start_cell)
        self.goal_ned_m = self.grid.centers(self.goal_cell)
        self.inflate_m = _pos(cfg.get("inflate_m", 5.0), "inflate_m")
        self.sensing_range_m = _pos(cfg.get("sensing_range_m", 10.0), "sensing_range_m", True)
        self.noise_m = _pos(cfg.get("obstacle_noise_m", 0.0), "obstacle_noise_m")
        offs = np.asarray(cfg.get("formation_offsets_ned_m", DEFAULT_OFFSETS), dtype=float)
        if offs.ndim != 2 or offs.shape[1] != 3 or not np.all(np.isfinite(offs)):
            raise ObstacleError("grid world: 'formation_offsets_ned_m' must be a list of [n, e, d]")
        self.offsets = offs
        inline: dict[str, Any] = {k: cfg[k] for k in ("sphere", "box", "column") if k in cfg}
        if "generate" in cfg:
            self.obstacles = self._generate(dict(cfg["generate"]))
        elif inline:
            self.obstacles = ObstacleSet.from_dict(inline, source="grid world (inline obstacles)")
        else:
            self.obstacles = load_obstacles(cfg.get("map", DEFAULT_MAP), cfg.get("base_dir"))
        occ = self.planner_occupancy(only_known=False)
        if not connected(occ, self.start_cell, self.goal_cell):
            raise ObstacleError("grid world: no obstacle-free path (with inflate_m) from start_cell to goal_cell")
        self.clearance_m = np.full(n, np.inf)
        self.min_clearance_m = np.full(n, np.inf)

    @classmethod
    def from_toml(cls, path: str | Path, n: int, seed: int) -> GridWorld:
        """World from a TOML file; a relative `map` is resolved against the file's directory."""
        import tomllib

        p = Path(path)
        with p.open("rb") as fh:
            data = tomllib.load(fh)
        data.setdefault("base_dir", str(p.parent))
        return cls(data, n, seed)

    def _generate(self, g: Mapping[str, Any]) -> ObstacleSet:
        allowed = {"seed", "n_columns", "n_boxes", "n_spheres"}
        bad = sorted(set(g) - allowed)
        if bad:
            raise ObstacleError(f"grid world: generate: unknown key(s) {bad}; allowed {sorted(allowed)}")
        seed = int(g.get("seed", self.seed))
        for attempt in range(100):
            obs = ObstacleSet.generate(
                seed + 7919 * attempt, self.grid,
                n_columns=int(g.get("n_columns", 8)), n_boxes=int(g.get("n_boxes", 3)),
                n_spheres=int(g.get("n_spheres", 3)), keep_free=[self.start_ned_m, self.goal_ned_m],
                keep_free_radius_m=self.inflate_m + 2.0 * self.grid.cell_m,
            )  # fmt: skip
            if connected(obs.occupancy(self.grid, self.inflate_m), self.start_cell, self.goal_cell):
                return obs
        raise ObstacleError(f"grid world: generate: no connected map found from seed {seed}")

    def planner_occupancy(self, only_known: bool = True, inflate_m: float | None = None) -> np.ndarray:
        """Bool (X, Y, Z) cells within inflate_m (default the world's) of an obstacle."""
        return self.obstacles.occupancy(self.grid, self.inflate_m if inflate_m is None else inflate_m, only_known)

    # ---- World interface ----------------------------------------------------------------
    def spawn(self, rng: np.random.Generator) -> Spawn:
        """Drones on the ground below the start cell at their formation slots (slot 0 = leader)."""
        off = np.zeros((self.n, 3))
        k = min(self.n, len(self.offsets))
        off[:k] = self.offsets[:k]
        if self.n > k:
            ang = 2 * np.pi * np.arange(self.n - k) / (self.n - k)
            off[k:, 0] = -9.0 + 3.0 * np.cos(ang)
            off[k:, 1] = 3.0 * np.sin(ang)
        pos = np.zeros((self.n, 3))
        pos[:, :2] = self.start_ned_m[:2] + off[:, :2]
        pos[:, 2] = self.grid.origin_ned_m[2]
        return Spawn(pos, np.zeros(self.n), np.zeros((self.n, 3)))

    def step(self, t_s: float, dt_s: float, pos_ned_m: np.ndarray, vel_ned_mps: np.ndarray) -> None:
        self.clearance_m = self.obstacles.min_distance(pos_ned_m)
        self.min_clearance_m = np.minimum(self.min_clearance_m, self.clearance_m)

    def sensors(
        self, t_s: float, pos_ned_m: np.ndarray, vel_ned_mps: np.ndarray, rng: np.random.Generator
    ) -> dict[str, dict[int, np.ndarray]]:
        d, cp = self.obstacles.query(pos_ned_m)
        out: dict[int, np.ndarray] = {}
        for i in range(len(pos_ned_m)):
            sel = d[i] < self.sensing_range_m
            if np.any(sel):
                pts = cp[i, sel]
                if self.noise_m > 0:
                    pts = pts + rng.normal(0.0, self.noise_m, pts.shape)
                out[i] = pts
        return {"obstacles": out} if out else {}

    def hits(self, pos_ned_m: np.ndarray, prev_pos_ned_m: np.ndarray, radius_m: float) -> WorldHits:
        hit = np.zeros(len(pos_ned_m), dtype=bool)
        reasons: dict[int, str] = {}
        if self.obstacles.count == 0:
            return WorldHits(hit)
        for pts in (pos_ned_m, 0.5 * (pos_ned_m + prev_pos_ned_m)):
            d = self.obstacles.signed_distance(pts)
            j = d.argmin(axis=1)
            h = d[np.arange(len(pts)), j] < radius_m
            for i in np.flatnonzero(h & ~hit):
                reasons[int(i)] = f"obstacle {self.obstacles.names[j[i]]}"
            hit |= h
        return WorldHits(hit, reasons)

    def truth(self) -> dict[str, np.ndarray]:
        return {"obstacle_clearance_m": self.clearance_m.copy()}

    def metrics(self) -> dict[str, Any]:
        m = self.min_clearance_m
        return {
            "min_obstacle_clearance_m": float(m.min()) if np.isfinite(m).any() else None,
            "min_obstacle_clearance_per_drone_m": [float(x) for x in m],
            "n_obstacles": self.obstacles.count,
        }


def validate_grid_config(config: Mapping[str, Any], where: str = "world") -> dict[str, Any]:
    """A grid (formation) world table: built once to check every key (GridWorld raises naming the key)
    and its wind table; returned unchanged (the runners pass the wind table to Simulation)."""
    try:
        GridWorld({k: v for k, v in config.items() if k != "wind"}, 1, 0)
    except (ObstacleError, KeyError, TypeError, ValueError) as e:
        raise ScenarioError(f"{where}: {e}") from None
    check_wind(config, where)
    return dict(config)
