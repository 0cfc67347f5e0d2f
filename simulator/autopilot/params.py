"""Autopilot parameters: typed, bounded, one store per drone.

The set of names is fixed at start-up (stock GCS tools require the parameter list not to change
after it has been read); values change through `set`, which validates type and range.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import cast

import numpy as np


@dataclass(frozen=True)
class ParamDef:
    name: str  # at most 16 chars (MAVLink param_id)
    default: float
    min: float
    max: float
    is_int: bool = False
    doc: str = ""


class ParamError(ValueError):
    pass


class ParamStore(Mapping[str, float]):
    """Parameter values for one drone, keyed by name, in definition order (the MAVLink index)."""

    def __init__(self, defs: list[ParamDef]) -> None:
        for d in defs:
            if len(d.name) > 16:
                raise ValueError(f"parameter name longer than 16 chars: {d.name}")
        self._defs: dict[str, ParamDef] = {d.name: d for d in defs}
        if len(self._defs) != len(defs):
            raise ValueError("duplicate parameter names")
        self._values: dict[str, float] = {d.name: float(d.default) for d in defs}
        self._names = [d.name for d in defs]
        self.rejected_sets = 0

    def __getitem__(self, name: str) -> float:
        return self._values[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._names)

    def __len__(self) -> int:
        return len(self._names)

    def definition(self, name: str) -> ParamDef:
        return self._defs[name]

    def index_of(self, name: str) -> int:
        return self._names.index(name)

    def name_at(self, index: int) -> str | None:
        return self._names[index] if 0 <= index < len(self._names) else None

    def set(self, name: str, value: float) -> float:
        """Set and return the stored value; raises ParamError (and counts it) when invalid."""
        d = self._defs.get(name)
        try:
            if d is None:
                raise ParamError(f"unknown parameter {name!r}")
            v = float(value)
            if not math.isfinite(v):
                raise ParamError(f"{name}: value must be finite, got {value!r}")
            if d.is_int:
                if v != round(v):
                    raise ParamError(f"{name}: integer parameter, got {v}")
                v = float(round(v))
            if not d.min <= v <= d.max:
                raise ParamError(f"{name}: {v} outside [{d.min}, {d.max}]")
        except ParamError:
            self.rejected_sets += 1
            raise
        self._values[name] = v
        return v

    def get_int(self, name: str) -> int:
        return int(round(self._values[name]))


class FleetParams(Mapping[str, "float | np.ndarray"]):
    """Read view over all drones' stores for vectorised code.

    `view[name]` is a float when every drone has the same value (the usual case), else a numpy
    array of shape (n,) with one value per drone. Cached; `invalidate(name)` after a set.
    """

    def __init__(self, stores: list[ParamStore]) -> None:
        self.stores = stores
        self._cache: dict[str, float | np.ndarray] = {}
        self.version = 0  # bumped on every invalidate, so vectorised code can cache derived gains

    def __getitem__(self, name: str) -> float | np.ndarray:
        v = self._cache.get(name)
        if v is None:
            vals = np.array([s[name] for s in self.stores])
            v = float(vals[0]) if np.all(vals == vals[0]) else vals
            self._cache[name] = v
        return v

    def per_drone(self, name: str) -> np.ndarray:
        """Always an (n,) array (read-only, cached)."""
        key = "\0" + name
        v = self._cache.get(key)
        if v is None:
            v = self._cache[key] = np.broadcast_to(np.asarray(self[name], dtype=float), (len(self.stores),))
        return cast(np.ndarray, v)  # the "\0" keys hold arrays

    def __iter__(self) -> Iterator[str]:
        return iter(self.stores[0])

    def __len__(self) -> int:
        return len(self.stores[0])

    def invalidate(self, name: str | None = None) -> None:
        self.version += 1
        if name is None:
            self._cache.clear()
        else:
            self._cache.pop(name, None)
            self._cache.pop("\0" + name, None)
