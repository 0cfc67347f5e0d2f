"""BELBIC (ATT_CTRL 1) vs PID (ATT_CTRL 0) on attitude steps, one drone in the Simulation.

    python bench/bench_belbic.py [--out bench/results/flocking/belbic_steps.json]

Per controller and step (roll 0.2 rad, pitch 0.2 rad, yaw 0.5 rad): the drone takes off to 20 m,
enters OFFBOARD with a level attitude at hover thrust (setpoints at 100 Hz via
autopilot.set_attitude_target), holds 2 s, then the attitude setpoint steps on one axis for
``--hold`` s. Measured on the stepped axis (ZYX Euler angle): overshoot (% of the step), 2 %
settling time (last time |angle - step| > 0.02 step), rise time 10-90 %, RMS tracking error over
the step window (all three axes, rad). Hover thrust is kept while tilted, so the drone drifts
sideways and sinks a little during a roll/pitch step; that does not enter the metrics.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fleet.control.accel_to_attitude import euler_zyx_to_quat_wxyz, quat_wxyz_to_euler_zyx
from simulator.autopilot.modes import FlightMode
from simulator.sim import Simulation

STEPS = {"roll": (0, 0.2), "pitch": (1, 0.2), "yaw": (2, 0.5)}


def _sim(att_ctrl: int) -> Simulation:
    from simulator.mavlink import PARAM_DEFS

    sim = Simulation(1, dt_s=0.002, seed=0, extra_param_defs=PARAM_DEFS)
    ap = sim.autopilot
    ap.set_param(0, "ATT_CTRL", float(att_ctrl))  # on the ground: allowed
    for name in ("SENS_POS_STD", "SENS_VEL_STD"):
        if name in ap.params[0]:
            ap.set_param(0, name, 0.0)
    return sim


def step_response(att_ctrl: int, axis: str, hold_s: float = 4.0, rate_hz: float = 100.0) -> dict[str, Any]:
    """One attitude step on one drone; returns the metrics and the time series."""
    sim = _sim(att_ctrl)
    ap = sim.autopilot
    if ap.arm(0).result != 0 or ap.takeoff(0, 20.0).result != 0:
        raise RuntimeError("arm/takeoff refused")
    t_end = sim.t_s + 60.0
    while int(ap.mode[0]) != int(FlightMode.HOLD) and sim.t_s < t_end:
        sim.step()
    hover = float(ap.params[0]["HOVER_THR"])
    k_ax, amp = STEPS[axis]
    sp0 = np.zeros(3)
    period = 1.0 / rate_hz
    next_sp = sim.t_s
    t_mode = sim.t_s + 1.0
    t_step = None
    ts: list[float] = []
    ang: list[np.ndarray] = []
    while True:
        t = sim.t_s
        if t_step is None and int(ap.mode[0]) == int(FlightMode.OFFBOARD) and t >= t_mode + 2.0:
            t_step = t
        if t_step is not None and t >= t_step + hold_s:
            break
        if t > t_mode + 20.0:
            raise RuntimeError("OFFBOARD not entered")
        sp = sp0.copy()
        if t_step is not None:
            sp[k_ax] = amp
        if t + 1e-9 >= next_sp:
            next_sp += period
            q = euler_zyx_to_quat_wxyz(sp[0], sp[1], sp[2])
            ap.set_attitude_target(0, t, 7, q, np.zeros(3), hover)
        if t >= t_mode and int(ap.mode[0]) != int(FlightMode.OFFBOARD):
            ap.set_mode(0, 6, 0)
        sim.step()
        if t_step is not None:
            ts.append(sim.t_s - t_step)
            ang.append(quat_wxyz_to_euler_zyx(sim.physics.quat_wxyz[0]))
    t_arr = np.array(ts)
    a = np.array(ang)
    ref = np.zeros(3)
    ref[k_ax] = amp
    y = a[:, k_ax]
    err = a - ref
    over = max(0.0, (y.max() - amp) / amp * 100.0)
    out_band = np.flatnonzero(np.abs(y - amp) > 0.02 * amp)
    settle = 0.0 if out_band.size == 0 else (float(t_arr[out_band[-1]]) if out_band[-1] + 1 < len(t_arr) else None)
    t10 = t_arr[np.argmax(y >= 0.1 * amp)] if np.any(y >= 0.1 * amp) else None
    t90 = t_arr[np.argmax(y >= 0.9 * amp)] if np.any(y >= 0.9 * amp) else None
    return {
        "controller": "belbic" if att_ctrl == 1 else "pid",
        "axis": axis,
        "step_rad": amp,
        "overshoot_pct": round(float(over), 2),
        "settling_2pct_s": None if settle is None else round(settle, 3),
        "rise_10_90_s": None if t10 is None or t90 is None else round(float(t90 - t10), 3),
        "rms_error_rad": round(float(np.sqrt(np.mean(np.sum(err**2, axis=1)))), 4),
        "steady_error_rad": round(float(np.mean(np.abs(y[t_arr > hold_s - 0.5] - amp))), 5),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--hold", type=float, default=4.0, help="step duration (s)")
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    rows = [step_response(att, ax, a.hold) for att in (1, 0) for ax in STEPS]
    print(f"{'ctrl':7s} {'axis':6s} {'overshoot %':>11s} {'settle 2% s':>11s} {'rise s':>7s} {'RMS rad':>8s}")
    for r in rows:
        print(f"{r['controller']:7s} {r['axis']:6s} {r['overshoot_pct']:11.2f} {str(r['settling_2pct_s']):>11s} "
              f"{str(r['rise_10_90_s']):>7s} {r['rms_error_rad']:8.4f}")
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps(rows, indent=2) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
