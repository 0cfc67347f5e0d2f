"""Battery model: a LiPo pack drained by the motors' electrical power.

Current from momentum-theory power, P = thrust^1.5 / sqrt(2 rho A) / efficiency, plus avionics
draw; open-circuit voltage linear in state of charge; sag = I * internal resistance. Vectorised.
"""

from __future__ import annotations

import numpy as np

from simulator.autopilot.params import ParamDef

PARAM_DEFS = [
    ParamDef("BAT_CAP_MAH", 8000.0, 100.0, 100000.0, doc="battery capacity (mAh)"),
    ParamDef("BAT_N_CELLS", 4, 1, 12, is_int=True, doc="series cells"),
    ParamDef("BAT_LOW_THR", 0.15, 0.0, 0.5, doc="low-battery failsafe (RTL) below this fraction"),
    ParamDef("BAT_CRIT_THR", 0.07, 0.0, 0.5, doc="critical-battery failsafe (LAND) below this fraction"),
    ParamDef("BAT_R_INT", 0.02, 0.0, 1.0, doc="pack internal resistance (ohm)"),
]

_RHO_AIR = 1.225
_ROTOR_DISC_M2 = 4 * np.pi * 0.12**2  # four 9.5 inch rotors
_EFFICIENCY = 0.6
_AVIONICS_W = 5.0
_SQRT_2_RHO_A = np.sqrt(2 * _RHO_AIR * _ROTOR_DISC_M2)  # the momentum-theory denominator, computed once


class Battery:
    """Per-drone pack state; `params` is the autopilot's FleetParams view (cached per-drone arrays)."""

    def __init__(self, n: int, params) -> None:  # FleetParams
        self.params = params
        self.consumed_mah = np.zeros(n)
        self.current_a = np.zeros(n)
        self.voltage_v = params.per_drone("BAT_N_CELLS") * 4.2

    def capacity_mah(self) -> np.ndarray:
        return self.params.per_drone("BAT_CAP_MAH")

    def remaining(self) -> np.ndarray:
        """State of charge, 0..1."""
        return (1.0 - self.consumed_mah / self.capacity_mah()).clip(0.0, 1.0)  # np.clip's ufunc, no wrapper

    def update(self, dt_s: float, thrust_N: np.ndarray, powered: np.ndarray) -> None:
        """Drain for dt_s seconds at the given total thrust (N) where powered (armed)."""
        soc = self.remaining()
        v_oc = self.params.per_drone("BAT_N_CELLS") * (3.5 + 0.7 * soc)
        p_w = np.where(powered, np.maximum(thrust_N, 0.0) ** 1.5 / _SQRT_2_RHO_A
                       / _EFFICIENCY + _AVIONICS_W, 0.5)
        self.current_a = p_w / v_oc
        self.voltage_v = v_oc - self.current_a * self.params.per_drone("BAT_R_INT")
        self.consumed_mah += self.current_a * dt_s / 3.6
