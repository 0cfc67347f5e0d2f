"""The SITL mission flow the fleet integration tests share: lockstep simulator, `fleet up`, then the
GCS CLI (as subprocesses) arms, takes off, and starts the scenario's mission."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path


@dataclass
class Swarm:
    """One running swarm as the GCS sees it (MAVLink base port, fleet name, size, child env)."""

    base: int
    fleet: str
    n: int
    env: dict
    gcs_knows_size: bool = False  # True: gcs commands without --drones (they read the running fleet's size)

    def gcs(self, *args: str, timeout: float = 60) -> subprocess.CompletedProcess:
        size = () if self.gcs_knows_size else ("--drones", str(self.n))
        return subprocess.run([sys.executable, "-m", "gcs.cli", *args, *size, "--base-port", str(self.base),
                               "--fleet", self.fleet], capture_output=True, text=True, timeout=timeout, env=self.env)

    def status(self) -> list[dict]:
        r = self.gcs("status", "--json")
        try:
            return json.loads(r.stdout)
        except json.JSONDecodeError:
            msg = f"gcs status --json gave no JSON (exit {r.returncode}): {r.stdout!r} {r.stderr!r}"
            raise AssertionError(msg) from None

    def wait_status(self, pred, timeout_s: float, what: str) -> list[dict]:
        deadline = time.monotonic() + timeout_s
        rows: list[dict] = []
        while time.monotonic() < deadline:
            rows = self.status()
            if len(rows) == self.n and all(r.get("online") for r in rows) and pred(rows):
                return rows
            time.sleep(0.5)
        raise AssertionError(f"timed out waiting for {what}: {rows}")


def start_mission(procs, swarm: Swarm, scenario: Path | str, run_dir: Path, *sim_args: str, alt_m: float = 5.0,
                  fleet_args: tuple[str, ...] = (), lockstep: bool = True):
    """`sitl run` (lockstep unless told otherwise) + `fleet up`, arm, take off to alt_m, mission start,
    all OFFBOARD.

    scenario: a scenario TOML (`fleet up --scenario FILE`, `gcs mission start FILE`) or a controller
    name (`fleet up --controller NAME`, `gcs mission start NAME`: the README's by-hand flow).
    Returns the simulator and fleet processes (procs stops them at teardown)."""
    clock = ("--lockstep",) if lockstep else ()
    sim = procs.start("sitl", "-m", "simulator.cli", "run", "--drones", str(swarm.n), "--base-port", str(swarm.base),
                      *clock, "--fleet", swarm.fleet, "--out", str(run_dir), *sim_args)
    procs.wait_log(sim, "sitl:", 30)
    source = ("--scenario", str(scenario)) if isinstance(scenario, Path) else ("--controller", scenario,
                                                                              "--drones", str(swarm.n))
    up = procs.start("fleet", "-m", "fleet.cli", "up", *source, "--base-port", str(swarm.base),
                     "--fleet", swarm.fleet, "--run-dir", str(run_dir), *fleet_args)
    procs.wait_log(up, "companions up", 90)
    assert swarm.gcs("arm").returncode == 0
    assert swarm.gcs("takeoff", f"{alt_m:g}").returncode == 0
    swarm.wait_status(lambda rows: all(r["mode"] == "HOLD" and r["alt_m"] > alt_m - 0.5 for r in rows), 90,
                      f"all holding at {alt_m:g} m")
    r = swarm.gcs("mission", "start", str(scenario))
    assert r.returncode == 0, r.stdout + r.stderr
    swarm.wait_status(lambda rows: all(r["mode"] == "OFFBOARD" for r in rows), 30, "OFFBOARD")
    return sim, up
