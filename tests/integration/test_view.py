"""gcs view (issue 15) against real processes: the simulator's view stream into a Rerun recording, and the
web viewer rendering a recorded run in headless Chromium."""

from __future__ import annotations

import io
import os
import select
import shutil
import socket
import subprocess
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
    from gcs.target import FleetTarget
    from gcs.view import rrd
    from gcs.view.live import LiveView
    from gcs.view.scene import Scene

    monkeypatch.setenv("SWARM_ZENOH_BASE_PORT", zenoh_env["SWARM_ZENOH_BASE_PORT"])
    sim = procs.start("sitl", "-m", "simulator.cli", "run", "--drones", "3", "--world", "flock", "--base-port",
                      str(mav_base_port), "--fleet", "viewtest", "--speed", "2")
    procs.wait_log(sim, "sitl: 3 drone(s)", 60.0)
    session = FleetTarget(mav_base_port, "viewtest").open_zenoh_or_raise()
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


# ---- the native viewer, on a virtual X display (Xvfb; Vulkan on Mesa's lavapipe, no GPU) --------------
# The X screen itself cannot be read back (xwd of the viewer's Vulkan window is black under Xvfb), so the
# viewer checks itself: `gcs view --screenshot` has rerun save a PNG of its window once its data is drawn.
def _xvfb() -> tuple[subprocess.Popen, str]:
    """An Xvfb server on a free display number (it picks one: -displayfd); skips without one."""
    if shutil.which("Xvfb") is None:
        pytest.skip("no Xvfb on PATH: the native-viewer tests need the Debian packages xvfb and mesa-vulkan-drivers "
                    "(a software Vulkan for the viewer's wgpu)")
    r, w = os.pipe()
    x = subprocess.Popen(["Xvfb", "-displayfd", str(w), "-screen", "0", "1280x800x24", "-nolisten", "tcp"],
                         pass_fds=(w,), stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL, start_new_session=True)
    os.close(w)
    got, deadline = b"", time.monotonic() + 15.0
    try:  # the number, then a newline in a second write: close the pipe before it and Xvfb dies (EPIPE)
        while not got.endswith(b"\n") and select.select([r], [], [], max(0.0, deadline - time.monotonic()))[0]:
            chunk = os.read(r, 32)
            if not chunk:
                break
            got += chunk
    finally:
        os.close(r)
    number = got.decode().strip()
    if not number.isdigit():
        _stop_xvfb(x)
        pytest.fail("Xvfb did not report a display number within 15 s")
    return x, f":{number}"


def _stop_xvfb(x: subprocess.Popen) -> None:
    """SIGTERM, so the server removes its lock file and socket (a SIGKILL leaves both behind)."""
    x.terminate()
    try:
        x.wait(5)
    except subprocess.TimeoutExpired:
        x.kill()
        x.wait()


def _coloured_png(path: Path) -> tuple[int, int]:
    """(pixels of saturated colour, distinct colours): the viewer's chrome is grey; drones, mode labels
    and plot lines are not."""
    from PIL import Image

    img = np.asarray(Image.open(path).convert("RGB")).astype(int)
    return int(((img.max(axis=2) - img.min(axis=2)) > 60).sum()), len(np.unique(img.reshape(-1, 3), axis=0))


def test_native_viewer_replays_a_recorded_run(procs, tmp_path: Path) -> None:
    """`gcs view RUN_DIR --screenshot` (rerun on run.rrd, as `rerun run.rrd`) in a native window."""
    from tests.unit.test_view import _run_dir

    x, display = _xvfb()
    try:
        run = _run_dir(tmp_path)
        png = tmp_path / "replay.png"
        procs.env["DISPLAY"] = display
        view = procs.start("view", "-m", "gcs.cli", "view", str(run), "--grpc-port", str(_free_tcp()),
                           "--screenshot", str(png))
        assert view.wait(120) == 0, procs.log(view)[-2000:]
    finally:
        _stop_xvfb(x)
    coloured, colours = _coloured_png(png)
    print(f"native replay: {coloured} coloured pixels, {colours} colours")
    assert (run / "run.rrd").is_file() and f"screenshot of {run / 'run.rrd'}" in procs.log(view)
    assert coloured > 2000 and colours > 200, (coloured, colours)


def test_native_viewer_shows_a_running_simulator(procs, mav_base_port: int, tmp_path: Path) -> None:
    """`gcs view --screenshot` live beside `sitl run`, in a native window: the viewer draws the swarm and
    its plots from the live stream, saves its window and quits, and gcs view then exits 0 by itself."""
    x, display = _xvfb()
    png = tmp_path / "live.png"
    try:
        procs.env["DISPLAY"] = display
        sim = procs.start("sitl", "-m", "simulator.cli", "run", "--drones", "3", "--world", "flock", "--base-port",
                          str(mav_base_port), "--fleet", "viewnative", "--speed", "2")
        procs.wait_log(sim, "sitl: 3 drone(s)", 60.0)
        view = procs.start("view", "-m", "gcs.cli", "view", "--fleet", "viewnative", "--base-port",
                           str(mav_base_port), "--grpc-port", str(_free_tcp()), "--duration", "200",
                           "--screenshot", str(png))
        assert view.wait(230) == 0, procs.log(view)[-2000:]  # the screenshot ends it (rerun saves once drawn)
    finally:
        _stop_xvfb(x)
    out = procs.log(view)
    frames = int(out.split("view: ")[-1].split()[0])
    coloured, colours = _coloured_png(png)
    print(f"native live view: {frames} frames streamed, screenshot {coloured} coloured pixels, {colours} colours")
    assert "native viewer" in out and f"screenshot in {png}" in out and frames > 50, out[-2000:]
    assert coloured > 2000 and colours > 200, (coloured, colours)
