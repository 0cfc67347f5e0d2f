"""`gcs demo` end to end (real sitl + fleet processes) and Ctrl-C cleanup."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.integration


def _procs_with(text: str) -> list[int]:
    """pids whose command line contains text (a /proc scan; no psutil)."""
    me = os.getpid()
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit() or int(d.name) == me:
            continue
        try:
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if text in cmd:
            out.append(int(d.name))
    return out


def _kill(pids: list[int]) -> None:
    for pid in pids:
        try:
            os.kill(pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass


def _demo(out: Path, port: int, fleet: str, *extra: str) -> list[str]:
    return [sys.executable, "-m", "gcs.cli", "demo", "flock", "--out", str(out), "--base-port", str(port),
            "--fleet", fleet, *extra]


def test_demo_flock_end_to_end(tmp_path: Path, mav_base_port: int, zenoh_env: dict[str, str]) -> None:
    out = tmp_path / "run"
    fleet = f"demo{mav_base_port}"
    try:
        # the short lockstep version of the paper's experiment: 8 drones, 40 m spawn cube, 15 s of sim
        p = subprocess.run(_demo(out, mav_base_port, fleet, "--scenario", "flock8", "--duration", "15"),
                           env=zenoh_env, capture_output=True, text=True, timeout=240)
        assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
        m = json.loads((out / "metrics.json").read_text())
        for k in ("n_drones", "duration_s", "collisions", "min_distance_m", "mean_nn_distance_m", "consensus_time_s",
                  "velocity_error_final_mps", "kcf_error_final_m", "order", "algebraic_connectivity_min", "dropout",
                  "range_m"):
            assert k in m, k
        assert m["n_drones"] == 8 and m["kind"] == "flock"
        assert m["duration_s"] >= 14.0
        assert m["collisions"] == 0 and m["min_distance_m"] > 1.0
        assert m["velocity_error_final_mps"] < 1.0 and m["kcf_error_final_m"] < 1.0 and m["order"] > 0.9
        for f in ("trajectories_3d.png", "velocity.png", "min_distance.png", "kcf_error.png", "lambda2.png"):
            assert (out / f).stat().st_size > 1000, f
        assert (out / "report.md").is_file() and (out / "bus_stats.json").is_file()
        assert len(list(out.glob("drone_*.tlog"))) == 8
        assert "report.md" in p.stdout
        # the scenario was read once, by the demo: sitl got its document on stdin, the report the run's record
        rec = json.loads((out / "scenario.json").read_text())
        assert rec["document"]["fleet"]["duration_s"] == 15.0 and rec["document"]["fleet"]["n_drones"] == 8
        assert rec["source"].endswith("flock8.toml")
        assert "the document on stdin [world]" in (out / "logs" / "sitl.log").read_text()
        assert not any("scenario.json" in note for note in m.get("notes", [])), m.get("notes")
        time.sleep(0.5)
        assert _procs_with(f"--base-port {mav_base_port}") == []
    finally:
        _kill(_procs_with(f"--base-port {mav_base_port}"))


def test_demo_ctrl_c_leaves_no_process(tmp_path: Path, mav_base_port: int, zenoh_env: dict[str, str]) -> None:
    port = mav_base_port + 10
    out = tmp_path / "run"
    p = subprocess.Popen(_demo(out, port, f"ctrlc{port}", "--drones", "3", "--duration", "60"), env=zenoh_env,
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not (out / "logs" / "host_0.log").exists():
            assert p.poll() is None, p.stdout.read()
            time.sleep(0.2)
        assert (out / "logs" / "host_0.log").exists(), "fleet never started"
        time.sleep(2.0)  # sitl and fleet (and some companions) are up now
        assert len(_procs_with(f"--base-port {port}")) >= 2
        os.kill(p.pid, signal.SIGINT)
        code = p.wait(timeout=45)
        assert code == 130, p.stdout.read()[-3000:]
        deadline = time.monotonic() + 5
        while _procs_with(f"--base-port {port}") and time.monotonic() < deadline:
            time.sleep(0.2)
        assert _procs_with(f"--base-port {port}") == []
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
        _kill(_procs_with(f"--base-port {port}"))
