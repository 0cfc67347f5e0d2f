"""The one schema mechanism for everything a scenario file holds: the scenario's own sections
(fleet/scenario.py), the worlds' tables (simulator/worlds: rings, leader) and the controllers'
parameters (fleet/controllers). A schema maps each key to a Field; validate_section checks a table
against it (unknown keys, types, ranges, choices, finite numbers) and fills the defaults. Errors
are ScenarioError (a ValueError) whose message starts with the dotted key that is wrong, e.g.
``world.rings[2].radius_m: 300.0 outside [0.05, 100.0]``. Here, below simulator/ and fleet/, so
both floors validate the same way."""

from __future__ import annotations

import copy
import json
import math
import numbers
from collections.abc import Mapping
from dataclasses import dataclass
from typing import IO, Any

import numpy as np

REQUIRED = object()  # a Field default: the key must be given
# the sections a scenario document may have (fleet/scenario.py reads them all; `sitl run` reads
# [world] and [autopilot] and rejects any other name, so a typo never passes as an empty world)
SCENARIO_SECTIONS = ("scenario", "fleet", "world", "controller", "autopilot")


class ScenarioError(ValueError):
    """Invalid scenario; the message starts with the dotted key that is wrong."""


def read_document(stream: IO[str], what: str) -> dict[str, Any]:
    """A JSON object from stream (a resolved scenario or world a parent process wrote on stdin);
    ScenarioError naming `what` when it is not JSON or not an object."""
    try:
        doc = json.load(stream)
    except ValueError as e:
        raise ScenarioError(f"{what}: not a JSON document: {e}") from None
    if not isinstance(doc, dict):
        raise ScenarioError(f"{what}: expected a JSON object")
    return doc


@dataclass(frozen=True)
class Field:
    """One key of a schema. kind: "float" | "int" | "bool" | "str" | "vec3" | "floats" | "vec3_list"
    (a list of 3-vectors, e.g. waypoints) | "vec3_lists" (a list of those, e.g. one path per drone)
    | "float_or_floats" (one number, or one per drone) | "table" (a nested table its owner checks).
    min/max bound a number and every element of a vector; choices restrict a string. A default of
    None makes the key optional (absent -> None)."""

    kind: str
    default: Any = REQUIRED
    min: float | None = None
    max: float | None = None
    choices: tuple[str, ...] | None = None
    doc: str = ""


Schema = Mapping[str, Field]
_SEQUENCE = (list, tuple, np.ndarray)


def check_number(name: str, val: Any, f: Field, error: type[ScenarioError] = ScenarioError) -> float:
    """One finite number within f's range (bool is not a number)."""
    if isinstance(val, bool) or not isinstance(val, numbers.Real):
        raise error(f"{name}: expected a number, got {val!r}")
    x = float(val)
    if not math.isfinite(x):
        raise error(f"{name}: must be finite, got {val!r}")
    if (f.min is not None and x < f.min) or (f.max is not None and x > f.max):
        raise error(f"{name}: {val} outside [{f.min}, {f.max}]")
    return x


def _check_vec3_list(name: str, val: Any, f: Field, error: type[ScenarioError]) -> list[list[float]]:
    """A non-empty list of [x, y, z] numbers (ranges as f's)."""
    if not isinstance(val, _SEQUENCE) or not len(val):
        raise error(f"{name}: expected a non-empty list of [x, y, z], got {val!r}")
    out = []
    for i, v in enumerate(val):
        if not isinstance(v, _SEQUENCE) or len(v) != 3:
            raise error(f"{name}[{i}]: expected 3 numbers [x, y, z], got {v!r}")
        out.append([check_number(f"{name}[{i}][{j}]", c, f, error) for j, c in enumerate(v)])
    return out


def _check_value(name: str, val: Any, f: Field, error: type[ScenarioError]) -> Any:
    if f.kind == "float":
        return check_number(name, val, f, error)
    if f.kind == "int":
        if isinstance(val, bool) or not isinstance(val, numbers.Integral):
            raise error(f"{name}: expected an integer, got {val!r}")
        return int(check_number(name, val, f, error))
    if f.kind == "bool":
        if not isinstance(val, bool | np.bool_):
            raise error(f"{name}: expected true or false, got {val!r}")
        return bool(val)
    if f.kind == "str":
        if not isinstance(val, str):
            raise error(f"{name}: expected a string, got {val!r}")
        if f.choices is not None and val not in f.choices:
            raise error(f"{name}: {val!r} not one of {', '.join(f.choices)}")
        return val
    if f.kind in ("vec3", "floats"):
        if not isinstance(val, _SEQUENCE) or (f.kind == "vec3" and len(val) != 3):
            raise error(f"{name}: expected {'3 numbers' if f.kind == 'vec3' else 'a list of numbers'}, got {val!r}")
        return [check_number(f"{name}[{i}]", v, f, error) for i, v in enumerate(val)]
    if f.kind == "float_or_floats":
        if isinstance(val, _SEQUENCE):
            if not len(val):
                raise error(f"{name}: expected a number or a non-empty list of numbers, got {val!r}")
            return [check_number(f"{name}[{i}]", v, f, error) for i, v in enumerate(val)]
        return check_number(name, val, f, error)
    if f.kind == "table":
        if not isinstance(val, Mapping):
            raise error(f"{name}: expected a table, got {val!r}")
        return dict(val)
    if f.kind == "vec3_list":
        return _check_vec3_list(name, val, f, error)
    if f.kind == "vec3_lists":
        if not isinstance(val, _SEQUENCE) or not len(val):
            raise error(f"{name}: expected a non-empty list of lists of [x, y, z], got {val!r}")
        return [_check_vec3_list(f"{name}[{i}]", v, f, error) for i, v in enumerate(val)]
    raise error(f"{name}: schema kind {f.kind!r} unknown")  # a schema bug


def validate_section(data: Mapping[str, Any], schema: Schema, where: str,
                     error: type[ScenarioError] = ScenarioError) -> dict[str, Any]:
    """Check data against schema (unknown keys, types, ranges, choices); fill defaults. A None value
    counts as absent for a key with a default. Raises `error` (a ScenarioError subclass a module may
    name for itself) naming the dotted key."""
    if not isinstance(data, Mapping):
        raise error(f"{where}: expected a table, got {data!r}")
    for key in data:
        if key not in schema:
            raise error(f"{where}.{key}: unknown key; known: {', '.join(sorted(schema))}")
    out: dict[str, Any] = {}
    for key, f in schema.items():
        name = f"{where}.{key}"
        val = data.get(key)
        if val is None:
            if f.default is REQUIRED:
                raise error(f"{name}: required key missing")
            out[key] = copy.deepcopy(f.default)  # a schema's list or table default is never shared
            continue
        out[key] = _check_value(name, val, f, error)
    return out
