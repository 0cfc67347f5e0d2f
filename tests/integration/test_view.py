"""gcs view (issue 15) against real processes: the simulator's view stream into a Rerun recording, and the
web viewer rendering a recorded run in headless Chromium."""

from __future__ import annotations

import io
import socket
import time
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.integration
rr = pytest.importorskip("rerun", reason="rerun-sdk not installed (pip install -e .[view])")


def _free_tcp() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_live_view_of_a_running_simulator(procs, mav_base_port: int, zenoh_env: dict[str, str], tmp_path: Path,
                                          monkeypatch: pytest.MonkeyPatch) -> None:
    """`sitl run` sends its view stream once a viewer subscribes; LiveView logs it as sim-time batches."""
    from gcs.status import open_zenoh
    from gcs.view import rrd
    from gcs.view.live import LiveView
    from gcs.view.scene import Scene

    monkeypatch.setenv("SWARM_ZENOH_BASE_PORT", zenoh_env["SWARM_ZENOH_BASE_PORT"])
    sim = procs.start("sitl", "-m", "simulator.cli", "run", "--drones", "3", "--world", "flock", "--base-port",
                      str(mav_base_port), "--fleet", "viewtest", "--speed", "2")
    procs.wait_log(sim, "sitl: 3 drone(s)", 60.0)
    session = open_zenoh(mav_base_port)
    assert session is not None
    out = tmp_path / "live.rrd"
    rec = rrd.new_recording("live-test")
    rec.save(out)
    live = LiveView(rec, session, "viewtest", None, Scene())
    try:
        deadline = time.monotonic() + 20.0
        while live.frames < 60 and time.monotonic() < deadline:
            time.sleep(0.1)
            live.poll()
    finally:
        live.close()
        session.close()
        rec.flush()
        rec.disconnect()
    assert live.frames >= 60, f"only {live.frames} view frames in 20 s (rejected {live.rejected})"
    assert live.n == 3 and live.scene.kind == "flock"  # fleet size and mission kind from the stream itself
    times: list[float] = []
    entities = set()
    for chunk in rr.chunk.RrdReader(out).stream():
        entities.add(chunk.entity_path)
        if chunk.entity_path == "/world/drones/bodies" and "sim_time" in chunk.timeline_names:
            times += [c.total_seconds() for c in chunk.to_record_batch().column("sim_time").to_pylist()]
    assert {"/world/drones/bodies", "/world/leader", "/plots/min_distance_m",
            "/plots/velocity_error_mps/max"} <= entities
    dt = np.diff(sorted(times))
    assert len(times) == live.frames and np.allclose(dt, 0.02, atol=1e-6), "one body row per 20 ms truth tick"


def test_web_viewer_renders_a_recorded_run(tmp_path: Path) -> None:
    """The local web viewer (rerun-sdk's own) on a recorded run, in headless Chromium: not a blank page.

    Skipped without Chromium (Debian: apt-get install -y chromium). WebGL runs on SwiftShader (no GPU)."""
    from gcs.view.screenshot import find_chromium, screenshot

    if find_chromium() is None:
        pytest.skip("no chromium on PATH: the web-viewer screenshot needs the Debian chromium package "
                    "(apt-get install -y chromium)")
    from PIL import Image

    from gcs.view.live import open_viewer
    from gcs.view.replay import write_rrd
    from tests.unit.test_view import _run_dir

    def coloured(png: bytes) -> int:
        """Pixels of saturated colour: the loading page is grey on white, the viewer draws coloured plot
        lines and drones."""
        img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
        return int(((img.max(axis=2) - img.min(axis=2)) > 60).sum())

    path = write_rrd(_run_dir(tmp_path))
    grpc, web = _free_tcp(), _free_tcp()
    v = open_viewer(True, grpc, web, paths=(str(path),), log_path=tmp_path / "rerun.log")
    try:
        png = screenshot(v.url + "&renderer=webgl", tmp_path / "view.png", wait_s=40.0, size=(1280, 800),
                         ready=lambda b: coloured(b) > 500)
    finally:
        v.stop()
    img = np.asarray(Image.open(png).convert("RGB"))
    assert img.shape[1] == 1280
    n = coloured(png.read_bytes())
    assert n > 500, f"the web viewer drew nothing coloured in 40 s ({n} pixels); see {png}"
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 200
