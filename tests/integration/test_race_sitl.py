"""A short single-drone LQR race over 3 rings in lockstep SITL (real sitl + companion processes, next ring
over LANDING_TARGET), compared with the batch runner on the same seed through `gcs trials --sitl --compare`."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.integration.test_gcs_demo import _kill, _procs_with

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[2]

# the first three rings of simulator/worlds/data/race10.toml; heights jittered by the seed as usual
SCENARIO = """
[scenario]
name = "race3rings"
[fleet]
n_drones = 1
duration_s = 40.0
rate_hz = 50.0
[world]
kind = "rings"
file = "race"
takeoff_alt_m = 3.0
time_limit_s = 35.0
rings = [{centre_ned_m = [12.0, 0.0, -2.5], yaw_deg = 0.0}, {centre_ned_m = [26.0, 5.0, -3.5], yaw_deg = 19.7},
         {centre_ned_m = [38.0, 15.0, -4.0], yaw_deg = 39.8}]
[controller]
name = "lqr_race"
[controller.params]
drone_presets = "qwak"
"""


def test_three_ring_race_in_sitl_finishes_and_matches_batch(tmp_path: Path, mav_base_port: int,
                                                            zenoh_env: dict[str, str]) -> None:
    sc = tmp_path / "race3rings.toml"
    sc.write_text(SCENARIO, encoding="utf-8")
    out = tmp_path / "trials"
    cmd = [sys.executable, "-m", "gcs.cli", "trials", str(sc), "--sitl", "--compare", "--trials", "1", "--seed", "2",
           "--duration", "30", "--workers", "1", "--out", str(out), "--base-port", str(mav_base_port),
           "--fleet", f"race{mav_base_port}"]
    try:
        p = subprocess.run(cmd, env=zenoh_env, capture_output=True, text=True, timeout=240, cwd=ROOT)
        assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
        (row,) = [json.loads(x) for x in (out / "trials.jsonl").read_text().splitlines()]
        (d,) = row["drones"]
        assert d["finished"] and d["rings_passed"] == 3, row
        assert row["collisions"]["total"] == 0
        cmp = json.loads((out / "compare.json").read_text())
        assert cmp["completion_agreement"] == 1.0 and len(cmp["pairs"]) == 1
        assert cmp["max_abs_diff_s"] < 1.5, cmp  # same seed: same rings, spawn and noise model, other transport
        m = json.loads((out / "trial_0" / "metrics.json").read_text())  # gcs report's race analyser
        assert m["kind"] == "race" and m["n_finished"] == 1 and m["n_rings"] == 3
        assert (out / "trial_0" / "race_top_view.png").stat().st_size > 1000
        assert len(list((out / "trial_0").glob("drone_*.tlog"))) == 1
    finally:
        _kill(_procs_with(f"--base-port {mav_base_port}"))
