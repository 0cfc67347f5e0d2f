"""Compile (and cache on disk) every numba kernel the simulator uses, in one short run.

numba compiles a kernel on its first call and, with cache=True, writes it next to the module. A
fresh checkout compiled the simulator's 22 kernels inside its first run, 10.7 s on this machine,
while the companions waited for telemetry: the first `gcs demo flock` stalled at t = 0.02 s and
its companions gave up ("lost the simulator", 10 s). So `sitl run` flies this warm-up before it
opens any endpoint (0.3 s once cached; the telemetry framer `frame_many` too), and `python -m simulator.warmup` (and the
integration tests' session fixture) can pay it up front: three drones, one per attitude loop
(PID, BELBIC, ESO), armed, taken off and flown in OFFBOARD for 0.2 s of sim time.
"""

from __future__ import annotations

import time


def warm_numba_cache() -> float:
    """Run the short flight and frame one telemetry message; returns the wall time (s)."""
    import numpy as np

    from simulator.mavlink.framing import frame_many
    from simulator.sim import Simulation

    w0 = time.perf_counter()
    frame_many(np.zeros(9, dtype=np.uint8), [0], [9], [0], [50], [0], np.zeros(1, dtype=np.uint8), [1], [1])
    sim = Simulation(3, seed=0)
    ap = sim.autopilot
    for i, att in enumerate((0.0, 1.0, 2.0)):
        ap.set_param(i, "ATT_CTRL", att)
        ap.arm(i)
        ap.takeoff(i, 2.0)
    thr = float(sim.airframe.hover_thrust_01)
    while sim.t_s < 0.2:
        for i in range(3):
            ap.set_attitude_target(i, sim.t_s, 7, (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), thr)
        if sim.t_s > 0.1:
            for i in range(3):
                ap.set_mode(i, 6, 0)
        for _ in range(10):
            sim.step()
    return time.perf_counter() - w0


if __name__ == "__main__":
    print(f"simulator.warmup: numba kernels compiled and cached in {warm_numba_cache():.1f} s")
