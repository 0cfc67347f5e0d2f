"""Controller registry: `make_controller(name, ...)` imports every shipped controller module once."""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from typing import Any

from fleet.controllers.base import REGISTRY, Controller, VehicleInfo, make

MODULES = ("hover", "consensus", "kcf_flocking", "lqr_race", "formation", "waypoints")
_loaded = False


def load_all() -> dict[str, type[Controller]]:
    """Import the shipped controller modules (each registers itself) and return the registry."""
    global _loaded
    if not _loaded:
        for m in MODULES:
            try:
                importlib.import_module(f"fleet.controllers.{m}")
            except ModuleNotFoundError as exc:
                if exc.name != f"fleet.controllers.{m}":
                    raise
        _loaded = True
    return REGISTRY


def make_controller(name: str, drone_id: int, n_drones: int, params: Mapping[str, Any],
                    vehicle: VehicleInfo, shared: dict[str, Any] | None = None) -> Controller:
    load_all()
    return make(name, drone_id, n_drones, params, vehicle, shared)
