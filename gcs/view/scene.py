"""What a run's world looks like, for the viewer: rings, obstacles, the formation plan and slots.

Built from the run's resolved scenario (RUN_DIR/scenario.json, or the document gcs demo sends) with
the library's own constructors (the world registry for rings and obstacles, the formation
controller's version-0 plan for the Q-learning path and spline), so the view shows the geometry the
simulator and the controllers used. World NED metres throughout.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

DEFAULT_D_MAX_M = 60.0  # flocking proximity-graph edge length when the scenario gives none (as gcs report)
DEFAULT_RING_RADIUS_M = 1.0


@dataclass
class Scene:
    """Static geometry and the few parameters the time series need."""

    kind: str = "generic"  # "flock" | "race" | "formation" | "generic" (gcs.report's mission kinds)
    ring_centres_ned_m: np.ndarray | None = None  # (R, 3)
    ring_normals_ned: np.ndarray | None = None  # (R, 3) unit
    ring_radii_m: np.ndarray | None = None  # (R,)
    obstacles: Any = None  # simulator.worlds.obstacles.ObstacleSet
    qlearning_path_ned_m: np.ndarray | None = None  # (L, 3) cell centres
    spline_ned_m: np.ndarray | None = None  # (m, 3) sampled leader spline
    offsets_ned_m: np.ndarray | None = None  # (n, 3) formation slots relative to the virtual leader
    d_max_m: float = DEFAULT_D_MAX_M
    range_m: float | None = None
    notes: tuple[str, ...] = ()


def load_scene_scenario(scenario: str | Path | None) -> tuple[Any, tuple[str, ...]]:
    """(fleet.scenario.Scenario or None, notes) for `gcs view --scenario` (a file, a name, or "-": the
    document a parent such as gcs demo wrote on stdin)."""
    if not scenario:
        return None, ()
    from fleet.scenario import find_scenario, load_scenario

    try:
        return load_scenario(find_scenario(scenario)), ()
    except (OSError, ValueError) as exc:
        return None, (f"scenario {scenario!s} not loaded: {exc}",)


def scene_from_scenario(sc: Any, n: int | None = None, seed: int | None = None, kind: str | None = None,
                        notes: tuple[str, ...] = ()) -> Scene:
    """Scene of a resolved fleet.scenario.Scenario; an empty Scene of `kind` (with notes) when there is none."""
    if sc is None:
        return Scene(kind=kind or "generic", notes=notes)
    seed = sc.fleet.seed if seed is None else seed
    n = sc.fleet.n_drones if n is None else n
    wkind = sc.world.params.get("kind")
    if kind is None:
        kind = {"leader": "flock", "rings": "race", "grid": "formation"}.get(str(wkind), "generic")
    params = dict(sc.controller.params)
    s = Scene(kind=kind, d_max_m=float(params.get("d_max_m") or DEFAULT_D_MAX_M), range_m=sc.fleet.range_m)
    notes_out: list[str] = list(notes)
    try:
        from simulator.worlds.registry import make_world

        # its geometry is read by duck typing (rings, obstacles)
        world: Any = make_world(dict(sc.world.params), n, seed, sc.source)
        if hasattr(world, "radii") and hasattr(world, "centres"):
            s.ring_centres_ned_m = np.asarray(world.centres, float)
            s.ring_normals_ned = np.asarray(world.normals, float)
            s.ring_radii_m = np.asarray(world.radii, float)
        if getattr(world, "obstacles", None) is not None:
            s.obstacles = world.obstacles
    except (OSError, ValueError, KeyError, RuntimeError) as exc:
        notes_out.append(f"world geometry not built: {exc}")
    if sc.controller.name == "formation":
        try:
            from fleet.controllers.formation import plan_leader, validate_params

            p = validate_params(params)
            _, res, traj, _, gw = plan_leader(p, n)
            assert res.path is not None  # plan_leader raises when Q-learning found none
            s.obstacles = s.obstacles if s.obstacles is not None else gw.obstacles
            s.qlearning_path_ned_m = gw.grid.centers(res.path)
            s.spline_ned_m = traj.sample(np.arange(0.0, traj.duration_s, 0.5))[0]
            offs = np.asarray(p["offsets_ned_m"], float).reshape(-1, 3)
            s.offsets_ned_m = np.zeros((n, 3))
            s.offsets_ned_m[: min(n, len(offs))] = offs[:n]
        except (KeyError, ValueError, RuntimeError) as exc:
            notes_out.append(f"formation plan not recomputed: {exc}")
    s.notes = tuple(notes_out)
    return s


def ring_centres_from_world(world: dict[str, np.ndarray], scene: Scene) -> Scene:
    """Fill the ring geometry from recorded world truth when the scenario gave none (radius: 1 m)."""
    if scene.ring_centres_ned_m is None and "ring_centres_ned_m" in world:
        c = np.asarray(world["ring_centres_ned_m"], float)
        c = c[-1] if c.ndim == 3 else c
        scene.ring_centres_ned_m = c
        nv = np.asarray(world.get("ring_normals_ned", np.tile([1.0, 0.0, 0.0], (len(c), 1))), float)
        scene.ring_normals_ned = nv[-1] if nv.ndim == 3 else nv
        scene.ring_radii_m = np.full(len(c), DEFAULT_RING_RADIUS_M)
    return scene
