"""3 companion processes + 1 truth publisher, each with its own Zenoh session on loopback.

Drones 0 and 1 are 20 m apart, drone 2 is 1 km away with a 100 m radio range: 0 and 1 must hear
each other, nobody may ever hear 2 (nor 2 anybody). The test process acts as a GCS and collects
every drone's counters through collect_stats(). All children are killed in `finally`.
Ports: a random free block from $SWARM_TEST_ZENOH_BASE_PORT (default: random in 20000-40000).
"""

from __future__ import annotations

import json
import os
import random
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from fleet.bus import collect_stats, link_matrix
from swarm_wire.zenoh_session import ZenohConfig, open_session

REPO = Path(__file__).resolve().parents[2]
N = 3
FLEET = "itest"
RUN_S = 6.0
STARTUP_S = 10.0  # generous: a loaded 2-core machine needs seconds to import numpy + zenoh per process
POS = [[0.0, 0.0, -10.0], [20.0, 0.0, -10.0], [1000.0, 0.0, -10.0]]

DRONE = r"""
import json, sys, time
import numpy as np
from fleet.bus import LinkParams, NeighbourBus
from swarm_wire.zenoh_session import ZenohConfig, drone_slot
a = sys.argv
i, n, fleet, base, epoch, run_s = int(a[1]), int(a[2]), a[3], int(a[4]), float(a[5]), float(a[6])
pos = np.array(json.loads(sys.argv[7])[i])
link = LinkParams(range_m=100.0, latency_s=0.05, jitter_s=0.01, seed=1)
seen, bad_block = set(), 0
with NeighbourBus(i, n, fleet=fleet, link=link, zenoh_config=ZenohConfig.loopback(base, drone_slot(i)),
                  stats_period_s=0.5) as bus:
    while time.time() < epoch:  # every process starts the shared clock together, however slow its start-up
        time.sleep(0.01)
    while time.time() < epoch + run_s:
        t = time.time() - epoch          # shared sim clock: wall time since the common epoch
        bus.poll(t)
        for nb in bus.neighbours(t):
            seen.add(nb.drone_id)
            bad_block += int(nb.block.tolist() != [float(nb.drone_id), 42.0])
        bus.publish(t, pos, np.zeros(3), np.array([float(i), 42.0]))
        time.sleep(0.01)
    out = bus.counters.to_dict()
out["seen"] = sorted(seen)
out["bad_block"] = bad_block
print(json.dumps(out), flush=True)
"""

TRUTH = r"""
import json, sys, time
import numpy as np
from swarm_wire.truth import TruthPublisher
from swarm_wire.zenoh_session import ZenohConfig
n, fleet, base, epoch, run_s = int(sys.argv[1]), sys.argv[2], int(sys.argv[3]), float(sys.argv[4]), float(sys.argv[5])
pos = np.array(json.loads(sys.argv[6]))
with TruthPublisher(fleet, n, zenoh_config=ZenohConfig.loopback(base, 0)) as tp:
    while time.time() < epoch - 0.5:
        time.sleep(0.01)
    while time.time() < epoch + run_s + 0.5:
        tp.publish(time.time() - epoch, pos)
        time.sleep(0.02)
    print(json.dumps({"published": tp.published}), flush=True)
"""


def _free_base_port(n_slots: int) -> int:
    env = os.environ.get("SWARM_TEST_ZENOH_BASE_PORT")
    candidates = [int(env)] if env else [random.randint(20000, 31000) for _ in range(50)]
    for base in candidates:
        try:
            for p in range(base, base + n_slots):
                with socket.socket() as s:
                    s.bind(("127.0.0.1", p))
            return base
        except OSError:
            continue
    pytest.skip("no free loopback port block")


@pytest.mark.integration
@pytest.mark.timeout(40)
def test_three_processes_hear_each_other_and_range_drops_the_far_one():
    base = _free_base_port(N + 2)
    epoch = time.time() + STARTUP_S  # the run window starts once every process has imported
    env = dict(os.environ, PYTHONPATH=str(REPO))
    procs: list[subprocess.Popen] = []
    gcs = None
    try:
        procs.append(
            subprocess.Popen(
                [sys.executable, "-c", TRUTH, str(N), FLEET, str(base), str(epoch), str(RUN_S), json.dumps(POS)],
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
                env=env,
                cwd=REPO,
            )
        )
        for i in range(N):
            procs.append(
                subprocess.Popen(
                    [
                        sys.executable,
                        "-c",
                        DRONE,
                        str(i),
                        str(N),
                        FLEET,
                        str(base),
                        str(epoch),
                        str(RUN_S),
                        json.dumps(POS),
                    ],
                    stdout=subprocess.PIPE,
                    stderr=subprocess.PIPE,
                    text=True,
                    env=env,
                    cwd=REPO,
                )
            )
        # the GCS (this process) joins the mesh on its own slot and queries the counters mid-run
        gcs = open_session(ZenohConfig.loopback(base, N + 1))
        time.sleep(max(0.0, epoch + RUN_S - 2.0 - time.time()))
        live = collect_stats(gcs, FLEET, N, timeout_s=1.5)
        results = []
        for p in procs:
            out, err = p.communicate(timeout=STARTUP_S + RUN_S + 15)
            assert p.returncode == 0, err[-2000:]
            results.append(json.loads(out.strip().splitlines()[-1]))
    finally:
        if gcs is not None:
            gcs.close()
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait(timeout=5)

    truth, drones = results[0], results[1:]
    assert truth["published"] > 100
    d = np.array([r["links"]["delivered"] for r in drones]).T  # d[sender, receiver]
    rng_drop = np.array([r["links"]["dropped_range"] for r in drones]).T
    assert drones[0]["seen"] == [1] and drones[1]["seen"] == [0]
    assert drones[2]["seen"] == []
    assert d[1, 0] > 20 and d[0, 1] > 20  # ~20 Hz for several seconds
    assert d[2, :].sum() == 0 and d[:, 2].sum() == 0  # the far one: never delivered, either way
    assert rng_drop[2, 0] > 20 and rng_drop[2, 1] > 20 and rng_drop[0, 2] > 20 and rng_drop[1, 2] > 20
    assert all(r["bad_block"] == 0 for r in drones)
    assert all(sum(r["invalid"].values()) == 0 for r in drones)
    # the GCS saw every drone's counters while they ran
    assert set(live) == {0, 1, 2}
    assert link_matrix(live, "dropped_range", N)[2, 0] > 0
