"""Point-mass closed loop of the formation controllers (paper 002): one tick, shared by tests and bench.

Not a controller (nothing registers here): the double-integrator plant that the unit test
(tests/unit/test_formation.py) and `bench/bench_formation.py` (pointmass, maps, stall) close around the
"formation" controllers, so both run exactly the same loop. World frame NED, SI units.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from fleet.controllers.base import Controller, Neighbour, Observation, step_group
from simulator.worlds.grid import GridWorld

_LEVEL_WXYZ = np.array([1.0, 0.0, 0.0, 0.0])


def point_mass_step(ctrls: Sequence[Controller], world: GridWorld, t_s: float, dt_s: float, pos_ned_m: np.ndarray,
                    vel_ned_mps: np.ndarray, rng: np.random.Generator) -> np.ndarray:  # fmt: skip
    """Advance n point masses by one tick of dt_s (s) at sim time t_s (s); pos/vel are updated in place.

    pos_ned_m, vel_ned_mps: (n, 3) world NED, m and m/s; ctrls[i] flies drone i. The world is
    stepped and its obstacle sensor read with rng; every controller then gets its true state
    (level attitude, zero body rates) and all other drones as neighbours at t_s (true state, no
    delay, each with its current block). The commanded accelerations (n, 3) NED m/s^2
    (`Setpoint.accel_cmd_ned_mps2`) are integrated semi-implicitly: vel += a dt, then pos += vel dt.
    Returns those accelerations.
    """
    n = len(ctrls)
    world.step(t_s, dt_s, pos_ned_m, vel_ned_mps)
    sens = world.sensors(t_s, pos_ned_m, vel_ned_mps, rng).get("obstacles", {})
    blocks = [c.block() for c in ctrls]
    obs = [Observation(t_s, i, pos_ned_m[i].copy(), vel_ned_mps[i].copy(), _LEVEL_WXYZ.copy(), np.zeros(3),
                       sensors={"obstacles": sens[i]} if i in sens else {}) for i in range(n)]  # fmt: skip
    nbs = [[Neighbour(j, t_s, pos_ned_m[j].copy(), vel_ned_mps[j].copy(), blocks[j]) for j in range(n) if j != i]
           for i in range(n)]
    acc = np.array([sp.accel_cmd_ned_mps2 for sp in step_group(type(ctrls[0]), ctrls, obs, nbs)], dtype=float)
    vel_ned_mps += acc * dt_s
    pos_ned_m += vel_ned_mps * dt_s
    return acc
