"""Seeded wind and torque disturbances, per drone.

Wind (world NED, m/s) = mean vector + a gust per drone and axis, each an Ornstein-Uhlenbeck
(first-order Gauss-Markov, i.e. first-order Dryden-like) process with standard deviation
`gust_std_mps` and correlation time `gust_tau_s`. Wind acts on the drone only through linear drag
(F = -R C R^T (v - wind)).

Torque disturbance D_i(t) (body FRD, N m) = mean + OU process (`torque_std_Nm`, `torque_tau_s`),
added to the rotor torque in Euler's equation. The formation paper writes D_i as an angular
acceleration; the matching quantity is J^-1 torque (`disturbance_accel_radps2`).

The OU processes use the exact discretisation x <- phi x + std sqrt(1 - phi^2) N(0, 1),
phi = exp(-dt / tau), so the statistics do not depend on the step. Everything is off (zero)
unless configured; the same seed gives the same disturbances.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from simulator.physics._numba import jit

NOISE_BLOCK_SAMPLES = 65536  # normal draws fetched at once (per-call RNG overhead dominates small n)


def _vec3(value: Any, key: str) -> tuple[float, float, float]:
    arr = np.broadcast_to(np.asarray(value, dtype=float), (3,))
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"wind: '{key}' must be finite, got {value!r}")
    return (float(arr[0]), float(arr[1]), float(arr[2]))


@dataclass(frozen=True)
class WindConfig:
    """Disturbance parameters. Scalars given for 3-vectors apply to all three axes."""

    mean_ned_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gust_std_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gust_tau_s: float = 2.0
    torque_mean_Nm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    torque_std_Nm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    torque_tau_s: float = 0.5

    def __post_init__(self) -> None:
        for key in ("mean_ned_mps", "gust_std_mps", "torque_mean_Nm", "torque_std_Nm"):
            v = _vec3(getattr(self, key), key)
            if key.endswith("std_mps") or key.endswith("std_Nm"):
                if min(v) < 0:
                    raise ValueError(f"wind: '{key}' must be >= 0, got {v!r}")
            object.__setattr__(self, key, v)
        for key in ("gust_tau_s", "torque_tau_s"):
            v = getattr(self, key)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"wind: '{key}' must be a number > 0, got {v!r}")
            object.__setattr__(self, key, float(v))

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> WindConfig:
        """Build from a TOML table; unknown keys are an error naming them."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(
                f"wind: unknown key(s) {', '.join(map(repr, unknown))}; known: {', '.join(sorted(known))}"
            )
        return cls(**dict(data))


@jit
def _ou_update(gust, tgust, wind, torque, noise, mean_w, mean_t, phi_w, sig_w, phi_t, sig_t):
    """One exact OU step for every drone and axis, in place."""
    for i in range(gust.shape[0]):
        for k in range(3):
            gust[i, k] = phi_w * gust[i, k] + sig_w[k] * noise[i, k]
            tgust[i, k] = phi_t * tgust[i, k] + sig_t[k] * noise[i, 3 + k]
            wind[i, k] = mean_w[k] + gust[i, k]
            torque[i, k] = mean_t[k] + tgust[i, k]


class Wind:
    """Per-drone wind and torque disturbance state, advanced by `step(dt_s)`.

    Arrays (updated in place, stable views): `wind_ned_mps (n, 3)`, `torque_body_Nm (n, 3)`.
    """

    def __init__(self, config: WindConfig | Mapping[str, Any], n: int, seed: int = 0) -> None:
        self.config = config if isinstance(config, WindConfig) else WindConfig.from_dict(config)
        self.n = int(n)
        self.rng = np.random.default_rng(seed)
        c = self.config
        self._mean_wind = np.asarray(c.mean_ned_mps)
        self._gust_std = np.asarray(c.gust_std_mps)
        self._mean_torque = np.asarray(c.torque_mean_Nm)
        self._torque_std = np.asarray(c.torque_std_Nm)
        self._active = bool(np.any(self._gust_std > 0) or np.any(self._torque_std > 0))
        # start in the stationary distribution so there is no warm-up transient
        self.gust_ned_mps = self.rng.standard_normal((self.n, 3)) * self._gust_std
        self.torque_gust_Nm = self.rng.standard_normal((self.n, 3)) * self._torque_std
        self.wind_ned_mps = self._mean_wind + self.gust_ned_mps
        self.torque_body_Nm = self._mean_torque + self.torque_gust_Nm
        self._dt_cached = -1.0
        self._noise = np.zeros((0, self.n, 6))
        self._noise_i = 0

    def _coeffs(self, dt_s: float) -> None:
        if dt_s != self._dt_cached:
            c = self.config
            self._phi_w = math.exp(-dt_s / c.gust_tau_s)
            self._phi_t = math.exp(-dt_s / c.torque_tau_s)
            self._sig_w = self._gust_std * math.sqrt(1.0 - self._phi_w**2)
            self._sig_t = self._torque_std * math.sqrt(1.0 - self._phi_t**2)
            self._dt_cached = dt_s

    def step(self, dt_s: float) -> None:
        """Advance the gust processes by dt_s seconds."""
        if not self._active:
            return
        self._coeffs(dt_s)
        if self._noise_i >= self._noise.shape[0]:
            # a block of future draws; the stream (hence the run) depends only on the seed
            self._noise = self.rng.standard_normal((max(1, NOISE_BLOCK_SAMPLES // (6 * self.n)), self.n, 6))
            self._noise_i = 0
        _ou_update(
            self.gust_ned_mps,
            self.torque_gust_Nm,
            self.wind_ned_mps,
            self.torque_body_Nm,
            self._noise[self._noise_i],
            self._mean_wind,
            self._mean_torque,
            self._phi_w,
            self._sig_w,
            self._phi_t,
            self._sig_t,
        )
        self._noise_i += 1

    def reset(self, mask: np.ndarray) -> None:
        """Redraw the gust state of the masked drones from the stationary distribution."""
        idx = np.flatnonzero(mask)
        self.gust_ned_mps[idx] = self.rng.standard_normal((idx.size, 3)) * self._gust_std
        self.torque_gust_Nm[idx] = self.rng.standard_normal((idx.size, 3)) * self._torque_std
        self.wind_ned_mps[idx] = self._mean_wind + self.gust_ned_mps[idx]
        self.torque_body_Nm[idx] = self._mean_torque + self.torque_gust_Nm[idx]
