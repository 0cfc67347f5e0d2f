"""Short-range separation: one repulsive acceleration from neighbours closer than a safety radius.

The layer every controller can add to its virtual acceleration (world NED, m/s^2). It is the last
line of defence against a collision, not a formation law: zero beyond `radius_m`, so a swarm whose
plan keeps drones apart (consensus slots assigned without crossing, hover on the 3 m spawn grid)
flies exactly as without it.

For drone i and each neighbour j at centre distance d < R (R = `radius_m`), with u the unit vector
from j to i and c = -(v_i - v_j) . u the closing speed (positive when approaching):

    a_ij = [ gain * (R - d)  +  damping * max(c, 0) * (R - d) / R ] * u

a spring that grows linearly inside R, plus a damping term on the closing speed that fades to
zero at R (so a_ij is continuous in d and zero outside R). a_ij = -a_ji (antisymmetric: two drones
push each other apart equally). The sum over j is clipped to |a| <= `max_accel_mps2`.
Neighbour positions come from the bus and are extrapolated by their age (p_j + v_j age); data older
than `max_age_s` is ignored. Coincident centres (d < 1e-6 m) give no direction and no term.

Scenario keys (`separation_fields`, merged into each controller's schema): `separation` (on/off),
`separation_radius_m`, `separation_gain`, `separation_damping`, `separation_max_accel_mps2`,
`separation_max_age_s`. On by default for `hover` and `consensus`; off by default for the papers'
controllers (`kcf`, `lqr_race`, `formation`) so that their results stay the papers'.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from fleet.controllers.base import Neighbour
from swarm_wire.schema import Field

_EPS_M = 1e-6

# key -> (default, min, max, doc); "separation" (the switch) is added by separation_fields
_NUMBERS: dict[str, tuple[float, float, float, str]] = {
    "separation_radius_m": (2.0, 0.0, 100.0, "separation acts below this centre distance (m); below the 3 m spawn "
                                               "grid and the 3 m minimum consensus slot spacing"),
    "separation_gain": (6.0, 0.0, 1000.0, "spring gain inside the radius (1/s^2)"),
    "separation_damping": (3.0, 0.0, 1000.0, "gain on the closing speed, fading to 0 at the radius (1/s)"),
    "separation_max_accel_mps2": (6.0, 0.0, 100.0, "cap on |separation acceleration| (m/s^2)"),
    "separation_max_age_s": (1.0, 0.0, 60.0, "neighbour data older than this is ignored (s)"),
}


def separation_fields(default_on: bool) -> dict[str, Field]:
    """The separation keys as fleet.scenario Fields, `separation` defaulting to default_on."""
    out = {"separation": Field("bool", default_on, doc="short-range separation layer (fleet/control/separation.py)")}
    for key, (dflt, lo, hi, doc) in _NUMBERS.items():
        out[key] = Field("float", dflt, lo, hi, doc=doc)
    return out


SEPARATION_KEYS = ("separation", *_NUMBERS)


@dataclass(frozen=True)
class SeparationParams:
    enabled: bool = True
    radius_m: float = 2.0
    gain: float = 6.0
    damping: float = 3.0
    max_accel_mps2: float = 6.0
    max_age_s: float = 1.0

    @classmethod
    def from_params(cls, params: Mapping[str, Any], default_on: bool) -> SeparationParams:
        """From a controller's params (missing or None keys take the defaults). Raises ValueError on a
        bad value (the scenario loader has already checked scenario files; this checks params dicts)."""
        def get(key: str, dflt: Any) -> Any:
            v = params.get(key)
            return dflt if v is None else v

        on = get("separation", default_on)
        if not isinstance(on, bool | np.bool_):
            raise ValueError(f"separation: expected true or false, got {on!r}")
        vals = {}
        for key, (dflt, lo, hi, _doc) in _NUMBERS.items():
            v = get(key, dflt)
            if isinstance(v, bool) or not isinstance(v, int | float | np.floating) or not lo <= float(v) <= hi:
                raise ValueError(f"{key}: expected a number in [{lo}, {hi}], got {v!r}")
            vals[key] = float(v)
        return cls(bool(on), vals["separation_radius_m"], vals["separation_gain"], vals["separation_damping"],
                   vals["separation_max_accel_mps2"], vals["separation_max_age_s"])

    @property
    def active(self) -> bool:
        """On and able to act (a zero radius or a zero cap is off)."""
        return self.enabled and self.radius_m > 0.0 and self.max_accel_mps2 > 0.0


def separation_accel(pos_ned_m: np.ndarray, vel_ned_mps: np.ndarray, owner: np.ndarray, nb_pos_ned_m: np.ndarray,
                     nb_vel_ned_mps: np.ndarray, sp: SeparationParams) -> np.ndarray:
    """(B, 3) separation accelerations of B drones from M neighbour rows (module docstring).

    pos/vel (B, 3): the drones' own states; owner (M,) int: which drone row m is a neighbour of;
    nb_pos/nb_vel (M, 3): the neighbours' (already extrapolated) states. Rows with non-finite
    values are ignored. Each drone's terms are summed in row order, so a drone's result does not
    depend on which other drones share the call (a group equals one call per drone, bit for bit).
    """
    pos = np.asarray(pos_ned_m, dtype=float).reshape(-1, 3)
    out = np.zeros_like(pos)
    owner = np.asarray(owner, dtype=np.int64).reshape(-1)
    if not sp.active or owner.size == 0:
        return out
    vel = np.asarray(vel_ned_mps, dtype=float).reshape(-1, 3)
    d = pos[owner] - np.asarray(nb_pos_ned_m, dtype=float).reshape(-1, 3)
    with np.errstate(invalid="ignore"):
        dist = np.sqrt(np.einsum("ij,ij->i", d, d))
        near = (dist < sp.radius_m) & (dist > _EPS_M)  # NaN rows compare False
    if not near.any():
        return out
    idx = np.flatnonzero(near)
    own, d, dist = owner[idx], d[idx], dist[idx]
    u = d / dist[:, None]
    dv = vel[own] - np.asarray(nb_vel_ned_mps, dtype=float).reshape(-1, 3)[idx]
    closing = -np.einsum("ij,ij->i", dv, u)
    closing = np.where(np.isfinite(closing), np.maximum(closing, 0.0), 0.0)
    depth = sp.radius_m - dist
    mag = sp.gain * depth + sp.damping * closing * (depth / sp.radius_m)
    np.add.at(out, own, mag[:, None] * u)  # unbuffered, in row order
    norm = np.sqrt(np.einsum("ij,ij->i", out, out))
    over = norm > sp.max_accel_mps2
    if over.any():
        out[over] *= (sp.max_accel_mps2 / norm[over])[:, None]
    return out


def neighbour_rows(t_s: Sequence[float], own_ids: Sequence[int], neighbours: Sequence[list[Neighbour]],
                   max_age_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Flat (owner (M,), pos (M, 3), vel (M, 3)) rows from B drones' neighbour lists, for separation_accel.

    A neighbour counts if it is not the drone itself, its message is at most max_age_s old and its
    position and velocity are 3 finite numbers; its position is extrapolated by its age. Rows keep
    the lists' order."""
    counts = [len(nbs) for nbs in neighbours]
    flat = [nb for nbs in neighbours for nb in nbs]
    if not flat:
        return np.zeros(0, dtype=np.int64), np.zeros((0, 3)), np.zeros((0, 3))
    owner = np.repeat(np.arange(len(counts), dtype=np.int64), counts)
    ids = np.array([nb.drone_id for nb in flat])
    age = np.asarray(t_s, dtype=float)[owner] - np.array([nb.t_s for nb in flat], dtype=float)
    try:
        p = np.array([nb.pos_ned_m for nb in flat], dtype=float).reshape(len(flat), 3)
        v = np.array([nb.vel_ned_mps for nb in flat], dtype=float).reshape(len(flat), 3)
    except ValueError:  # a wrong-sized state somewhere: row by row, such rows become NaN (dropped)
        p, v = _rows_slow(flat, "pos_ned_m"), _rows_slow(flat, "vel_ned_mps")
    with np.errstate(invalid="ignore"):
        ok = ((ids != np.asarray(own_ids)[owner]) & (age >= -1e-6) & (age <= max_age_s)
              & np.isfinite(p).all(axis=1) & np.isfinite(v).all(axis=1))
    if not ok.all():
        owner, age, p, v = owner[ok], age[ok], p[ok], v[ok]
    return owner, p + v * np.maximum(age, 0.0)[:, None], v


def _rows_slow(flat: list[Neighbour], attr: str) -> np.ndarray:
    out = np.full((len(flat), 3), np.nan)
    for m, nb in enumerate(flat):
        a = np.asarray(getattr(nb, attr), dtype=float).reshape(-1)
        if a.shape == (3,):
            out[m] = a
    return out


def separation_for(t_s: float, drone_id: int, pos_ned_m: np.ndarray, vel_ned_mps: np.ndarray,
                   neighbours: list[Neighbour], sp: SeparationParams) -> np.ndarray:
    """(3,) separation acceleration of one drone from its neighbour list (zeros when off)."""
    if not sp.active or not neighbours:
        return np.zeros(3)
    owner, nbp, nbv = neighbour_rows([t_s], [drone_id], [neighbours], sp.max_age_s)
    return separation_accel(pos_ned_m, vel_ned_mps, owner, nbp, nbv, sp)[0]
