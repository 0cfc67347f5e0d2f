"""World lookup: a built-in name or a TOML file -> a World instance, validated on load.

A world file is TOML with a top-level `kind` ("empty", "leader", "rings", "grid"), the kind's
own tables, and an optional [wind] table (simulator/physics/wind.py WindConfig keys). A scenario file also
works: its [world] table is used.
"""

from __future__ import annotations

import importlib
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any

from simulator.worlds.base import World

# kind -> "module:Class"
KINDS: dict[str, str] = {
    "empty": "simulator.worlds.base:World",
    "leader": "simulator.worlds.leader:LeaderWorld",
    "rings": "simulator.worlds.rings:RingWorld",
    "grid": "simulator.worlds.grid:GridWorld",
}
# built-in world names -> packaged TOML file in simulator/worlds/data/
BUILTIN: dict[str, str] = {"empty": "empty.toml", "flock": "flock.toml", "race": "race10.toml",
                           "formation": "formation_default.toml"}


class WorldError(ValueError):
    """Bad world name or file; the message names the file and key."""


def load_world_config(name_or_path: str) -> tuple[dict[str, Any], str]:
    """(config dict, source) for a built-in name or a path to a TOML file."""
    if name_or_path in BUILTIN:
        res = resources.files("simulator.worlds.data").joinpath(BUILTIN[name_or_path])
        with res.open("rb") as fh:
            return tomllib.load(fh), f"built-in world {name_or_path!r}"
    p = Path(name_or_path)
    if not p.is_file():
        raise WorldError(f"unknown world {name_or_path!r}: not a built-in ({', '.join(sorted(BUILTIN))}) "
                         "and no such file")
    try:
        with p.open("rb") as fh:
            data = tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise WorldError(f"world file {p}: invalid TOML: {exc}") from exc
    if "kind" not in data and isinstance(data.get("world"), dict):  # a scenario file: use its [world]
        return dict(data["world"]), f"{p} [world]"
    return data, str(p)


def scenario_autopilot_params(name_or_path: str) -> dict[str, float]:
    """The [autopilot] table of a scenario file used as a world (empty for world files and names)."""
    p = Path(name_or_path)
    if name_or_path in BUILTIN or not p.is_file():
        return {}
    try:
        with p.open("rb") as fh:
            data = tomllib.load(fh)
    except (OSError, tomllib.TOMLDecodeError):
        return {}
    ap = data.get("autopilot") if "kind" not in data else None
    return {str(k): v for k, v in ap.items()} if isinstance(ap, dict) else {}


def make_world(config: dict[str, Any], n: int, seed: int, source: str = "<config>") -> World:
    cfg = dict(config)
    kind = cfg.pop("kind", "empty")
    cfg.pop("wind", None)
    if kind not in KINDS:
        raise WorldError(f"{source}: 'kind' must be one of {', '.join(sorted(KINDS))}, got {kind!r}")
    mod_name, cls_name = KINDS[kind].split(":")
    cls = getattr(importlib.import_module(mod_name), cls_name)
    try:
        return cls(cfg, n, seed)
    except (KeyError, TypeError, ValueError) as exc:
        raise WorldError(f"{source}: {exc}") from exc


def wind_config(config: dict[str, Any]) -> dict[str, Any] | None:
    w = config.get("wind")
    return dict(w) if w else None
