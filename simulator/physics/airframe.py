"""Airframe: the physical constants of one quadrotor model, loaded from TOML.

The default (`airframes/default.toml`) is the formation paper's table (m = 1.3 kg,
J = diag(6.23e-3, 6.23e-3, 1.12e-3) kg m^2, g = 9.81 m/s^2) completed with a 450 mm-class
rotor set sized for about 2x thrust-to-weight. Body frame is FRD; see docs/physics.md.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

LAYOUTS = ("x", "+")


class AirframeError(ValueError):
    """A bad airframe file or value; the message names the offending key."""


@dataclass(frozen=True)
class Airframe:
    """Constants of one quadrotor model (SI units, in the field names)."""

    name: str = "default"
    mass_kg: float = 1.3
    inertia_diag_kgm2: tuple[float, float, float] = (6.23e-3, 6.23e-3, 1.12e-3)
    gravity_mps2: float = 9.81
    layout: str = "x"
    arm_length_m: float = 0.225
    k_thrust_N_per_radps2: float = 5.3e-6
    k_torque_Nm_per_radps2: float = 8.0e-8
    motor_tau_s: float = 0.025
    omega_min_radps: float = 80.0
    omega_max_radps: float = 1100.0
    drag_body_Ns_per_m: tuple[float, float, float] = (0.30, 0.30, 0.45)
    collision_radius_m: float = 0.25
    crash_speed_mps: float = 3.0
    crash_tilt_deg: float = 60.0
    source: str = field(default="<defaults>", compare=False)

    def __post_init__(self) -> None:
        def fail(key: str, msg: str) -> None:
            raise AirframeError(f"airframe {self.source}: '{key}' {msg}")

        for key in (
            "mass_kg",
            "gravity_mps2",
            "arm_length_m",
            "k_thrust_N_per_radps2",
            "k_torque_Nm_per_radps2",
            "motor_tau_s",
            "omega_max_radps",
            "collision_radius_m",
            "crash_speed_mps",
            "crash_tilt_deg",
        ):
            v = getattr(self, key)
            if (
                not (isinstance(v, (int, float)) and not isinstance(v, bool))
                or not math.isfinite(v)
                or v <= 0
            ):
                fail(key, f"must be a finite number > 0, got {v!r}")
            object.__setattr__(self, key, float(v))
        v = self.omega_min_radps
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not (0 <= v < self.omega_max_radps):
            fail("omega_min_radps", f"must be a number in [0, omega_max_radps), got {v!r}")
        object.__setattr__(self, "omega_min_radps", float(v))
        for key, positive in (("inertia_diag_kgm2", True), ("drag_body_Ns_per_m", False)):
            v = getattr(self, key)
            try:
                t = tuple(float(x) for x in v)
            except (TypeError, ValueError):
                fail(key, f"must be a list of 3 numbers, got {v!r}")
            if len(t) != 3 or not all(math.isfinite(x) for x in t):
                fail(key, f"must be a list of 3 finite numbers, got {v!r}")
            if positive and min(t) <= 0:
                fail(key, f"must be > 0, got {v!r}")
            if not positive and min(t) < 0:
                fail(key, f"must be >= 0, got {v!r}")
            object.__setattr__(self, key, t)
        if self.layout not in LAYOUTS:
            fail("layout", f"must be one of {LAYOUTS}, got {self.layout!r}")
        if self.max_thrust_N <= self.weight_N:
            fail(
                "omega_max_radps",
                f"max thrust {self.max_thrust_N:.2f} N cannot lift weight {self.weight_N:.2f} N",
            )

    # ---- derived quantities -------------------------------------------------------------
    @property
    def weight_N(self) -> float:
        return self.mass_kg * self.gravity_mps2

    @property
    def max_thrust_N(self) -> float:
        """Total thrust with all four rotors at omega_max (N)."""
        return 4.0 * self.k_thrust_N_per_radps2 * self.omega_max_radps**2

    @property
    def hover_thrust_01(self) -> float:
        """Hover thrust as a fraction of max_thrust_N (the MAVLink normalised thrust at hover).

        Normalised thrust is linear in force: thrust_N = thrust_01 * max_thrust_N.
        """
        return self.weight_N / self.max_thrust_N

    @property
    def hover_omega_radps(self) -> float:
        """Rotor speed at which four rotors carry the weight (rad/s)."""
        return math.sqrt(self.weight_N / (4.0 * self.k_thrust_N_per_radps2))

    @property
    def inertia_kgm2(self) -> np.ndarray:
        """Inertia tensor (3, 3), diagonal, body FRD principal axes."""
        return np.diag(np.asarray(self.inertia_diag_kgm2, dtype=float))

    def replace(self, **changes: Any) -> Airframe:
        """Copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    # ---- loading ------------------------------------------------------------------------
    @classmethod
    def from_dict(cls, data: Mapping[str, Any], source: str = "<dict>") -> Airframe:
        """Build from a mapping of field name -> value; unknown keys are an error naming them."""
        known = {f.name for f in dataclasses.fields(cls) if f.name != "source"}
        unknown = sorted(set(data) - known)
        if unknown:
            raise AirframeError(
                f"airframe {source}: unknown key(s) {', '.join(map(repr, unknown))}; "
                f"known keys: {', '.join(sorted(known))}"
            )
        kwargs = dict(data)
        if "name" in kwargs and not isinstance(kwargs["name"], str):
            raise AirframeError(f"airframe {source}: 'name' must be a string, got {kwargs['name']!r}")
        if "layout" in kwargs and not isinstance(kwargs["layout"], str):
            raise AirframeError(f"airframe {source}: 'layout' must be a string, got {kwargs['layout']!r}")
        return cls(**kwargs, source=source)

    @classmethod
    def from_toml(cls, path: str | Path) -> Airframe:
        """Load an airframe TOML file. Missing keys take the default airframe's values."""
        p = Path(path)
        try:
            with p.open("rb") as fh:
                data = tomllib.load(fh)
        except tomllib.TOMLDecodeError as exc:
            raise AirframeError(f"airframe {p}: invalid TOML: {exc}") from exc
        return cls.from_dict(data, source=str(p))


def default_airframe() -> Airframe:
    """The shipped default airframe (package data `simulator/physics/airframes/default.toml`)."""
    res = resources.files("simulator.physics.airframes").joinpath("default.toml")
    with res.open("rb") as fh:
        data = tomllib.load(fh)
    return Airframe.from_dict(data, source="default.toml")


def load_airframe(name_or_path: str | Path | None = None) -> Airframe:
    """Load by shipped name ("default") or by file path; None means the default."""
    if name_or_path is None or name_or_path == "default":
        return default_airframe()
    p = Path(name_or_path)
    if p.suffix != ".toml":
        shipped = resources.files("simulator.physics.airframes").joinpath(f"{name_or_path}.toml")
        if shipped.is_file():
            with shipped.open("rb") as fh:
                return Airframe.from_dict(tomllib.load(fh), source=f"{name_or_path}.toml")
    if not p.is_file():
        raise AirframeError(f"airframe {name_or_path!r}: no such shipped airframe or file")
    return Airframe.from_toml(p)
