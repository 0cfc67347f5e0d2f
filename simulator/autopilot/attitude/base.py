"""Attitude-controller interface and registry.

Every controller is vectorised over N drones and maps an attitude (or body-rate) setpoint to a
body torque (FRD, N m). The autopilot picks one by the ATT_CTRL parameter; a new controller is a
new module that calls `register` plus one import line in `simulator/autopilot/attitude/__init__.py`.
Quaternions are wxyz, body FRD -> world NED.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import ClassVar

import numpy as np

from simulator.autopilot.params import ParamDef
from simulator.physics.airframe import Airframe


class AttitudeController:
    """Base class: subclasses set `name`, `param_id` and implement `update`."""

    name: ClassVar[str] = ""
    param_id: ClassVar[int] = -1  # value of ATT_CTRL that selects it
    PARAM_DEFS: ClassVar[list[ParamDef]] = []
    # telemetry() keys streamed as MAVLink DEBUG_VECT (key -> name, <= 10 chars) at 10 Hz of sim time by the
    # drones that fly this controller (simulator/runner.py)
    DEBUG_VECT: ClassVar[dict[str, str]] = {}
    # telemetry() keys the truth recorder writes to truth.npz (simulator/recorder.py), e.g. for paper figures
    TRUTH_KEYS: ClassVar[tuple[str, ...]] = ()

    def __init__(self, n: int, airframe: Airframe, params: Mapping[str, float | np.ndarray]) -> None:
        self.n = n
        self.airframe = airframe
        self.params = params

    def reset(self, mask: np.ndarray) -> None:
        """Clear internal state (integrators, learned weights, observers) where mask is True."""

    def update(
        self,
        dt_s: float,
        q_sp_wxyz: np.ndarray,
        rate_sp_body_radps: np.ndarray,
        rate_only: np.ndarray,
        q_wxyz: np.ndarray,
        omega_body_radps: np.ndarray,
    ) -> np.ndarray:
        """Return body torque (n, 3) in N m. rate_only[:, k] means track rate_sp on axis k."""
        raise NotImplementedError

    def telemetry(self) -> dict[str, np.ndarray]:
        """Extra per-drone arrays (n, k) for telemetry, e.g. an observer's disturbance estimate, keyed with
        their unit (eso_disturbance_Nm). `Autopilot.snapshot` carries the own drone's row; DEBUG_VECT and
        TRUTH_KEYS say which keys go out over MAVLink and into truth.npz."""
        return {}


REGISTRY: dict[int, type[AttitudeController]] = {}


def register(cls: type[AttitudeController]) -> type[AttitudeController]:
    if cls.param_id in REGISTRY:
        raise ValueError(f"ATT_CTRL id {cls.param_id} already used by {REGISTRY[cls.param_id].name}")
    REGISTRY[cls.param_id] = cls
    return cls


def make(param_id: int, n: int, airframe: Airframe, params: Mapping[str, float | np.ndarray]) -> AttitudeController:
    try:
        cls = REGISTRY[param_id]
    except KeyError:
        known = ", ".join(f"{k}={c.name}" for k, c in sorted(REGISTRY.items()))
        raise ValueError(f"unknown ATT_CTRL {param_id}; known: {known}") from None
    return cls(n, airframe, params)



def per_axis(roll: float | np.ndarray, pitch: float | np.ndarray, yaw: float | np.ndarray) -> np.ndarray:
    """Stack per-axis gains into shape (3,) (uniform) or (n, 3) (per-drone values).

    Parameter views give a float when all drones agree, else an (n,) array; this keeps both
    broadcastable against (n, 3) state arrays.
    """
    return np.stack(np.broadcast_arrays(*(np.asarray(g, dtype=float) for g in (roll, pitch, yaw))), axis=-1)


def column(x: float | np.ndarray) -> np.ndarray:
    """A scalar-or-(n,) parameter as something that broadcasts against (n, k) arrays."""
    a = np.asarray(x, dtype=float)
    return a[:, None] if a.ndim == 1 else a
