"""What the simulator pays for `gcs view`: ViewPublisher.publish (frame_of + encode_view + Zenoh put,
the simulator's own work per truth tick while a viewer subscribes), with a real subscriber in a
second Zenoh session over loopback TCP, N drones, the flocking world. Reports microseconds per
publish and the share of one core that is at the 50 Hz truth rate and real time.

    python bench/bench_view.py [--drones 50] [--frames 3000] [--base-port 26000]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from simulator.sim import Simulation
from simulator.view_stream import ViewPublisher, view_key
from simulator.worlds.registry import load_world, make_world
from swarm_wire.ports import zenoh_config
from swarm_wire.zenoh_session import open_session

TRUTH_RATE_HZ = 50.0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--drones", type=int, default=50)
    ap.add_argument("--frames", type=int, default=3000)
    ap.add_argument("--base-port", type=int, default=26000)
    a = ap.parse_args()
    flock = load_world("flock")
    sim = Simulation(a.drones, world=make_world(flock.config, a.drones, 0, flock.source))
    for _ in range(50):
        sim.step()
    sim_session = open_session(zenoh_config(a.base_port, 0))
    viewer_session = open_session(zenoh_config(a.base_port, 1))
    got = [0]
    sub = viewer_session.declare_subscriber(view_key("bench"), lambda _s: got.__setitem__(0, got[0] + 1))
    pub = ViewPublisher("bench", sim_session)
    deadline = time.monotonic() + 10.0
    while not pub.matching and time.monotonic() < deadline:  # the viewer's subscription reached us
        time.sleep(0.05)
    per_us = []
    for _ in range(a.frames):
        sim.step()
        t = time.perf_counter()
        pub.publish(sim)
        per_us.append(1e6 * (time.perf_counter() - t))
    time.sleep(1.0)
    med = float(np.median(per_us))
    print(json.dumps({"bench": "view_publish", "drones": a.drones, "frames": a.frames, "matching": pub.matching,
                      "delivered": got[0], "publish_us_p50": round(med, 1),
                      "publish_us_p90": round(float(np.percentile(per_us, 90)), 1),
                      "core_share_at_truth_rate_pct": round(100 * med * 1e-6 * TRUTH_RATE_HZ, 3),
                      "date": time.strftime("%Y-%m-%d")}))
    pub.close()
    sub.undeclare()
    viewer_session.close()
    sim_session.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
