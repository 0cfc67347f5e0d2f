"""World lookup: a built-in name or a TOML file -> a World instance, validated on load.

A world file is TOML with a top-level `kind` ("empty", "leader", "rings", "grid"), the kind's
own tables, and an optional [wind] table (simulator/physics/wind.py WindConfig keys). A scenario file also
works: its [world] table is the world and its [autopilot] table the parameters; its other sections
(fleet/scenario.py's) must be ones a scenario has, so a typo such as [wrold] is an error, not an
empty world. Every world is checked by its kind's validator (VALIDATORS) when it is loaded.
"""

from __future__ import annotations

import importlib
import sys
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import IO, Any

from simulator.worlds.base import World
from swarm_wire.schema import SCENARIO_SECTIONS, ScenarioError, read_document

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
# kind -> "module:function" that checks a world table of that kind and fills its defaults
VALIDATORS: dict[str, str] = {
    "empty": "simulator.worlds.base:validate_empty_config",
    "leader": "simulator.worlds.leader:validate_leader_config",
    "rings": "simulator.worlds.rings:resolve_ring_config",
    "grid": "simulator.worlds.grid:validate_grid_config",
}


class WorldError(ValueError):
    """Bad world name or file; the message names the file and key."""


@dataclass(frozen=True)
class WorldSource:
    """What `sitl run --world` was given, read and validated: the world config (kind, the kind's
    keys, an optional wind table) and, from a scenario document, its [autopilot] table."""

    config: dict[str, Any]
    autopilot: dict[str, Any]
    source: str


def validate_world(config: Any, where: str = "world") -> dict[str, Any]:
    """A world table checked by its kind's validator (ScenarioError naming the dotted key); returns
    it with defaults filled. The one check used by `sitl run`, the scenario loader and the batch runner."""
    if not isinstance(config, Mapping):
        raise ScenarioError(f"{where}: expected a table, got {config!r}")
    kind = config.get("kind", "empty")
    if kind not in VALIDATORS:
        raise ScenarioError(f"{where}.kind: unknown world {kind!r}; known: {', '.join(sorted(VALIDATORS))}")
    module, func = VALIDATORS[kind].split(":")
    return getattr(importlib.import_module(module), func)(config, where)


def world_from_document(doc: Mapping[str, Any], source: str) -> WorldSource:
    """A world file (it has `kind`) or a scenario document (its [world] table, an empty world when it has
    none, and its [autopilot] table; any other section must be one a scenario may have), validated."""
    if "kind" in doc:
        world, autopilot = doc, {}
    else:
        unknown = [k for k in doc if k not in SCENARIO_SECTIONS]
        if unknown:
            raise WorldError(f"{source}: {unknown[0]}: unknown section; known: {', '.join(SCENARIO_SECTIONS)} "
                             "(a world file has a top-level `kind`)")
        world, autopilot = doc.get("world", {"kind": "empty"}), doc.get("autopilot", {})
        if not isinstance(autopilot, Mapping):
            raise WorldError(f"{source}: autopilot: expected a table, got {autopilot!r}")
        source = f"{source} [world]"
    try:
        config = validate_world(world)
    except ScenarioError as exc:
        raise WorldError(f"{source}: {exc}") from None
    return WorldSource(config, dict(autopilot), source)


def load_world(name_or_path: str, stdin: IO[str] | None = None) -> WorldSource:
    """A built-in name, a TOML world or scenario file, or "-": a JSON world or scenario document on
    `stdin` (what `gcs demo` sends: the scenario it resolved, so `sitl run` does not read the file)."""
    if name_or_path == "-":
        try:
            doc = read_document(stdin if stdin is not None else sys.stdin, "--world - (stdin)")
        except ScenarioError as exc:
            raise WorldError(str(exc)) from None
        return world_from_document(doc, "the document on stdin")
    if name_or_path in BUILTIN:
        res = resources.files("simulator.worlds.data").joinpath(BUILTIN[name_or_path])
        with res.open("rb") as fh:
            return world_from_document(tomllib.load(fh), f"built-in world {name_or_path!r}")
    p = Path(name_or_path)
    if not p.is_file():
        raise WorldError(f"unknown world {name_or_path!r}: not a built-in ({', '.join(sorted(BUILTIN))}) "
                         "and no such file")
    try:
        with p.open("rb") as fh:
            data = tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise WorldError(f"world file {p}: invalid TOML: {exc}") from exc
    return world_from_document(data, str(p))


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
