"""Vectorised N-drone 6-DOF quadrotor physics (no MAVLink, no autopilot). See docs/physics.md.

Import the pieces from their modules (`simulator.physics.rigid_body.QuadPhysics`, ...); the names
below are also available lazily here, so importing `simulator.physics.airframe` does not pull in numba.
"""

from __future__ import annotations

from typing import Any

_LAZY = {
    "Airframe": "airframe",
    "AirframeError": "airframe",
    "default_airframe": "airframe",
    "load_airframe": "airframe",
    "Mixer": "mixer",
    "QuadPhysics": "rigid_body",
    "Wind": "wind",
    "WindConfig": "wind",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f"simulator.physics.{_LAZY[name]}"), name)
    raise AttributeError(f"module 'simulator.physics' has no attribute {name!r}")
