"""Reproducible full-SITL runs: in lockstep the same seed gives the same truth.npz, run after run and
for any number of companion host processes (`--procs K`).

Real `gcs demo` runs (simulator with its clock held at start, `fleet up`, MAVLink over UDP, Zenoh).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.integration

N_DRONES = 8


def _demo(out: Path, port: int, procs: int, env: dict[str, str]) -> dict[str, np.ndarray]:
    cmd = [sys.executable, "-m", "gcs.cli", "demo", "flock", "--scenario", "flock8", "--drones", str(N_DRONES),
           "--duration", "6", "--procs", str(procs), "--no-report", "--out", str(out), "--base-port", str(port),
           "--fleet", f"rep{port}"]
    p = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    run = json.loads((out / "run.json").read_text())
    assert run["mission_end_t_s"] == pytest.approx(run["mission_start_t_s"] + 6.0, abs=1e-6)
    with np.load(out / "truth.npz") as z:
        return {k: z[k] for k in z.files}


def test_same_seed_same_truth_for_any_procs(tmp_path: Path, mav_base_port: int, zenoh_env: dict[str, str]) -> None:
    runs = {}
    # three separate runs: equal results for K = 4, 1 and N also show the same truth run after run
    for k, procs in enumerate((4, 1, N_DRONES)):
        runs[k] = (procs, _demo(tmp_path / f"run{k}", mav_base_port + 12 * (k % 2), procs, zenoh_env))
    _, ref = runs[0]
    assert ref["pos_ned_m"].shape[1] == N_DRONES and len(ref["t_s"]) >= 60  # 10 Hz over 6 s
    moved = np.linalg.norm(ref["pos_ned_m"][-1] - ref["pos_ned_m"][0], axis=1)
    assert np.all(moved > 1.0), moved  # the drones flew the mission: the comparison is not of idle drones
    for k in (1, 2):
        procs, other = runs[k]
        assert sorted(other) == sorted(ref), (procs, sorted(other))
        for key, a in ref.items():
            assert a.shape == other[key].shape, (procs, key, a.shape, other[key].shape)
            assert np.array_equal(a, other[key], equal_nan=True), (
                f"--procs {procs} differs from --procs 4 in {key}: max |diff| "
                f"{np.nanmax(np.abs(a.astype(float) - other[key].astype(float)))}")
