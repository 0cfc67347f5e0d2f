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

    def gcs(self, *args: str, timeout: float = 60) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "gcs.cli", *args, "--drones", str(self.n), "--base-port",
                               str(self.base), "--fleet", self.fleet], capture_output=True, text=True,
                              timeout=timeout, env=self.env)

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


def start_mission(procs, swarm: Swarm, scenario: Path, run_dir: Path, *sim_args: str, alt_m: float = 5.0,
                  fleet_args: tuple[str, ...] = ()):
    """Lockstep `sitl run` + `fleet up --scenario`, arm, take off to alt_m, mission start, all OFFBOARD.

    Returns the simulator and fleet processes (procs stops them at teardown)."""
    sim = procs.start("sitl", "-m", "simulator.cli", "run", "--drones", str(swarm.n), "--base-port", str(swarm.base),
                      "--lockstep", "--fleet", swarm.fleet, "--out", str(run_dir), *sim_args)
    procs.wait_log(sim, "sitl:", 30)
    up = procs.start("fleet", "-m", "fleet.cli", "up", "--scenario", str(scenario), "--base-port", str(swarm.base),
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
