"""Scenario files: TOML -> validated, typed sections.

Layout (every section optional except [controller]; unknown sections and keys are errors):

    [scenario]   name, description
    [fleet]      n_drones, duration_s, seed, range_m, dropout, latency_ms, jitter_ms, rate_hz
    [world]      kind = "leader" | "empty" | ...; the other keys are checked by that kind's
                 validator (simulator/worlds/registry.py validate_world, what `sitl run` uses too)
    [controller] name = "kcf" | ...; [controller.params] checked against the controller's
                 schema (CONTROLLER_SCHEMAS, filled by the controller modules in SCHEMA_MODULES)
    [autopilot]  parameter name -> number (ATT_CTRL, BEL_KS1, ...): names of at most 16 chars
                 [A-Z0-9_]; known names (ATT_CTRL and the attitude controllers' PARAM_DEFS) are
                 range-checked, others are passed through for the autopilot to check.

Errors are :class:`ScenarioError` with the dotted key, e.g. ``controller.params.k1: expected a
number, got 'x'``. A new controller adds a schema: ``register_controller_schema("lqr", {...})``.
"""

from __future__ import annotations

import contextlib
import copy
import importlib
import json
import re
import sys
import tomllib
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from simulator.worlds.registry import validate_world
from swarm_wire.schema import (
    SCENARIO_SECTIONS,
    Field,
    ScenarioError,
    Schema,
    check_number,
    read_document,
    validate_section,
)


def scenario_dirs() -> list[Path]:
    """Where scenario files are looked up: package data, the repo root (editable install), ./scenarios."""
    dirs: list[Path] = []
    with contextlib.suppress(ImportError, TypeError, ModuleNotFoundError):
        from importlib import resources

        dirs.append(Path(str(resources.files("scenarios"))))
    dirs.append(Path(__file__).resolve().parents[1] / "scenarios")
    dirs.append(Path.cwd() / "scenarios")
    out: list[Path] = []
    for d in dirs:
        if d not in out:
            out.append(d)
    return out


def find_scenario(name_or_path: str | Path) -> Path:
    """A scenario file by path, or by name (`flock50`, `flock50.toml`) in scenario_dirs(); "-" (the
    document on stdin, see load_scenario) is returned as is."""
    p = Path(name_or_path)
    if p.is_file() or str(name_or_path) == "-":
        return p
    names = [p.name] if p.suffix == ".toml" else [p.name + ".toml", p.name]
    for d in scenario_dirs():
        for nm in names:
            if (d / nm).is_file():
                return d / nm
    where = ", ".join(str(d) for d in scenario_dirs())
    raise ValueError(f"scenario {str(name_or_path)!r} not found (looked in {where})")


def controller_params(params: Mapping[str, Any], schema: Schema) -> dict[str, Any]:
    """A controller constructor's params checked like a scenario's [controller.params] (unknown key,
    type, range: ScenarioError, a ValueError) with defaults filled; a None value means "default"
    (what a resolved scenario carries for an optional key). Every shipped controller checks here, so
    a typo in `gcs mission start --set` or a mission command fails as loudly as one in a file."""
    return validate_section({k: v for k, v in params.items() if v is not None}, schema, "controller.params")


# ---- registries ------------------------------------------------------------------------------

CONTROLLER_SCHEMAS: dict[str, Schema] = {}
SCHEMA_MODULES: list[str] = ["fleet.controllers.kcf_flocking"]  # imported to fill the registry


def register_controller_schema(name: str, schema: Schema) -> None:
    CONTROLLER_SCHEMAS[name] = schema


def _load_schema_modules() -> None:
    """Import the modules that register schemas (kcf, plus every shipped controller module)."""
    for mod in SCHEMA_MODULES:
        importlib.import_module(mod)
    try:
        from fleet.controllers import load_all
    except ImportError:  # pragma: no cover - registry module absent
        return
    load_all()


def known_autopilot_params() -> dict[str, tuple[float, float, bool]]:
    """name -> (min, max, is_int) for the autopilot parameters this loader can range-check."""
    known: dict[str, tuple[float, float, bool]] = {"ATT_CTRL": (0.0, 2.0, True)}
    try:
        from simulator.autopilot.attitude.belbic import PARAM_DEFS as BEL_DEFS
    except ImportError:  # pragma: no cover - partial checkout
        BEL_DEFS = []
    for d in BEL_DEFS:
        known[d.name] = (d.min, d.max, d.is_int)
    return known


# ---- typed sections --------------------------------------------------------------------------

FLEET_SCHEMA: dict[str, Field] = {
    "n_drones": Field("int", 1, 1, 1000, doc="number of drones"),
    "duration_s": Field("float", 60.0, 0.0, 1e6, doc="mission length"),
    "seed": Field("int", 0, 0, 2**63 - 1, doc="master seed (spawn, noise, radio)"),
    "range_m": Field("float", 60.0, 0.0, 1e6, doc="radio range"),
    "dropout": Field("float", 0.0, 0.0, 1.0, doc="Bernoulli loss probability"),
    "latency_ms": Field("float", 0.0, 0.0, 1e5, doc="one-way radio latency"),
    "jitter_ms": Field("float", 0.0, 0.0, 1e5, doc="latency jitter (std)"),
    "rate_hz": Field("float", 50.0, 0.1, 1000.0, doc="controller / bus publish rate"),
}
SCENARIO_SCHEMA: dict[str, Field] = {"name": Field("str", ""), "description": Field("str", "")}
_PARAM_NAME = re.compile(r"^[A-Z][A-Z0-9_]{0,15}$")


@dataclass(frozen=True)
class FleetConfig:
    n_drones: int
    duration_s: float
    seed: int
    range_m: float
    dropout: float
    latency_ms: float
    jitter_ms: float
    rate_hz: float


@dataclass(frozen=True)
class WorldConfig:
    kind: str
    params: dict[str, Any]  # full world config (kind included), defaults filled


@dataclass(frozen=True)
class ControllerConfig:
    name: str
    params: dict[str, Any]  # validated against CONTROLLER_SCHEMAS[name], defaults filled


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    fleet: FleetConfig
    world: WorldConfig
    controller: ControllerConfig
    autopilot: dict[str, float] = field(default_factory=dict)
    source: str = "<dict>"
    # the document as read (before validation): with_overrides edits it and validates it again
    raw: dict[str, Any] = field(default_factory=dict, compare=False, repr=False)

    def document(self) -> dict[str, Any]:
        """The resolved scenario in the file's layout, every default filled and every override applied;
        JSON-able, and parse_scenario(sc.document()) == sc. What a process that read the file hands its
        children (`sitl run --world -`, `gcs view --scenario -`) and keeps in RUN_DIR/scenario.json."""

        def given(table: Mapping[str, Any]) -> dict[str, Any]:  # an absent optional key is None here
            return {k: v for k, v in table.items() if v is not None}

        return {"scenario": {"name": self.name, "description": self.description}, "fleet": asdict(self.fleet),
                "world": given(self.world.params),
                "controller": {"name": self.controller.name, "params": given(self.controller.params)},
                "autopilot": dict(self.autopilot)}


def _validate_autopilot(data: Mapping[str, Any]) -> dict[str, float]:
    if not isinstance(data, Mapping):
        raise ScenarioError(f"autopilot: expected a table, got {data!r}")
    known = known_autopilot_params()
    out: dict[str, float] = {}
    for name, val in data.items():
        where = f"autopilot.{name}"
        if not _PARAM_NAME.match(name):
            raise ScenarioError(f"{where}: parameter names are 1..16 chars of A-Z, 0-9, _ (upper case)")
        lo, hi, is_int = known.get(name, (None, None, False))
        v = check_number(where, val, Field("float", min=lo, max=hi))
        if is_int and v != round(v):
            raise ScenarioError(f"{where}: integer parameter, got {val!r}")
        out[name] = v
    return out


def parse_scenario(data: Mapping[str, Any], source: str = "<dict>") -> Scenario:
    """Validate an already-parsed TOML document and return the typed :class:`Scenario`."""
    try:
        return _parse(data, source)
    except ScenarioError as e:
        raise ScenarioError(f"{source}: {e}") from None


def _parse(data: Mapping[str, Any], source: str) -> Scenario:
    for key in data:
        if key not in SCENARIO_SECTIONS:
            raise ScenarioError(f"{key}: unknown section; known: {', '.join(SCENARIO_SECTIONS)}")
    meta = validate_section(data.get("scenario", {}), SCENARIO_SCHEMA, "scenario")
    fleet = FleetConfig(**validate_section(data.get("fleet", {}), FLEET_SCHEMA, "fleet"))

    world_params = validate_world(data.get("world", {"kind": "empty"}))
    world = WorldConfig(str(world_params.get("kind", "empty")), world_params)

    if "controller" not in data:
        raise ScenarioError("controller: required section missing")
    ctl_raw = data["controller"]
    if not isinstance(ctl_raw, Mapping):
        raise ScenarioError(f"controller: expected a table, got {ctl_raw!r}")
    for key in ctl_raw:
        if key not in ("name", "params"):
            raise ScenarioError(f"controller.{key}: unknown key; known: name, params")
    name = ctl_raw.get("name")
    if not isinstance(name, str):
        raise ScenarioError(f"controller.name: expected a string, got {name!r}")
    _load_schema_modules()
    if name not in CONTROLLER_SCHEMAS:
        raise ScenarioError(
            f"controller.name: no schema for {name!r}; known: {', '.join(sorted(CONTROLLER_SCHEMAS))}"
        )
    params = validate_section(ctl_raw.get("params", {}), CONTROLLER_SCHEMAS[name], "controller.params")
    autopilot = _validate_autopilot(data.get("autopilot", {}))
    return Scenario(
        name=meta["name"] or Path(source).stem,
        description=meta["description"],
        fleet=fleet,
        world=world,
        controller=ControllerConfig(name, params),
        autopilot=autopilot,
        source=source,
        raw=copy.deepcopy(dict(data)),
    )


OVERRIDE_SECTIONS = ("fleet.", "world.", "controller.params.", "autopilot.")


def with_overrides(sc: Scenario, overrides: Mapping[str, Any] | None) -> Scenario:
    """The scenario with dotted overrides (fleet.X, world.X, controller.params.X, autopilot.NAME)
    written into the document it was read from and validated again like the file: a typo or a
    bad value gives the same error, naming the dotted key, as it would in the TOML."""
    if not overrides:
        return sc
    data = copy.deepcopy(sc.raw)
    for key, val in overrides.items():
        prefix = next((s for s in OVERRIDE_SECTIONS if key.startswith(s) and len(key) > len(s)), None)
        if prefix is None:
            raise ScenarioError(f"override {key!r}: use {', '.join(p + '*' for p in OVERRIDE_SECTIONS)}")
        if hasattr(val, "item") and not isinstance(val, str | list | dict):  # a numpy scalar from a sweep
            val = val.item()
        section = data.setdefault(prefix.split(".")[0], {})
        if prefix == "controller.params.":
            section = section.setdefault("params", {})
        if not isinstance(section, dict):
            raise ScenarioError(f"override {key!r}: [{prefix[:-1]}] is not a table")
        section[key[len(prefix):]] = val
    return parse_scenario(data, sc.source)


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario TOML file, or with "-" the JSON scenario document on stdin (a
    parent's Scenario.document()); raises ScenarioError naming the bad key."""
    if str(path) == "-":
        data = read_document(sys.stdin, "scenario on stdin")
        meta = data.get("scenario")
        name = meta.get("name") if isinstance(meta, dict) else None
        return parse_scenario(data, f"{name} (on stdin)" if name else "scenario on stdin")
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as e:
        raise ScenarioError(f"{p}: cannot read scenario: {e.strerror}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(f"{p}: not valid TOML: {e}") from None
    return parse_scenario(data, str(p))


SCENARIO_RECORD = "scenario.json"  # in a run directory: the resolved scenario the run flew


def write_scenario_record(run_dir: str | Path, sc: Scenario) -> Path:
    """RUN_DIR/scenario.json: the scenario as the run resolved it (defaults, flags and overrides
    applied), so `gcs report` and `gcs view RUN_DIR` need neither the file nor its state today."""
    path = Path(run_dir) / SCENARIO_RECORD
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps({"source": sc.source, "document": sc.document()}, indent=2) + "\n", encoding="utf-8")
    tmp.replace(path)
    return path


def read_scenario_record(run_dir: str | Path) -> Scenario | None:
    """The run's resolved scenario (None when the run has no record); ScenarioError if it is unreadable."""
    path = Path(run_dir) / SCENARIO_RECORD
    if not path.is_file():
        return None
    try:
        rec = json.loads(path.read_text(encoding="utf-8"))
        doc, source = rec["document"], str(rec["source"])
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ScenarioError(f"{path}: not a scenario record: {e}") from None
    if not isinstance(doc, dict):
        raise ScenarioError(f"{path}: not a scenario record: document is not a table")
    return parse_scenario(doc, source)
