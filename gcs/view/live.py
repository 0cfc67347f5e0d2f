"""`gcs view` live: the simulator's view stream and the fleet's keys over Zenoh, streamed to a Rerun viewer.

Subscribes (one Zenoh session in a GCS slot, like `gcs status`) to
- swarm/<fleet>/sim/view: the simulator's full truth per truth tick (simulator/view_stream.py; the
  simulator sends it only while this subscription exists);
- swarm/<fleet>/drone/*/state: each companion's bus message, for its controller block (the KCF
  leader estimate of a flock, the virtual-leader reference of a formation);
- swarm/<fleet>/drone/*/stats, queried once a second: the per-link delivered counters; a link
  counts as delivered in the last second when its counter grew since the previous query.
Frames are drained every VIEW_PERIOD_S of wall time and logged as one batch per entity type
(gcs.view.rrd): 50 drones at the 50 Hz truth rate are about ten calls per half second (the view lags
the simulation by up to that much); the time series are sampled at 10 Hz of sim time. The viewer is a separate
`rerun` process (native window, or gRPC proxy + web viewer bound to 127.0.0.1), so its rendering never
competes with this process's Python.
"""

from __future__ import annotations

import collections
import contextlib
import os
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import quote

import numpy as np

from gcs.target import FleetTarget
from gcs.view import ViewUnavailable, require_rerun, rrd
from gcs.view.scene import Scene, ring_centres_from_world

VIEW_PERIOD_S = 0.5  # wall seconds between batches: each costs ~10 send_columns calls, whatever its length
METRIC_PERIOD_S = 0.1  # sim seconds between time-series samples (lambda2 and min distance loop over samples)
LINK_PERIOD_S = 1.0  # stats query period: "delivered in the last second"
DEFAULT_GRPC_PORT = 9876
DEFAULT_WEB_PORT = 9090


# ---- the viewer process --------------------------------------------------------------------------
def has_display() -> bool:
    """A native window can open (X11 or Wayland)."""
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def rerun_executable() -> str:
    """The viewer binary shipped in rerun-sdk (rerun_cli/rerun: the `rerun` script on PATH is a Python wrapper
    whose child outlives a signal to it), else the `rerun` on PATH."""
    require_rerun()
    try:
        import rerun_cli

        cand = Path(rerun_cli.__file__).parent / "rerun"
    except ImportError:
        cand = Path(sys.executable).parent / "rerun"
    exe = str(cand) if cand.is_file() else shutil.which("rerun")
    if exe is None:
        raise ViewUnavailable("the rerun-sdk package is installed but its `rerun` viewer executable was not found")
    return exe


def web_url(web_port: int, grpc_port: int) -> str:
    """The address to open in a browser: the local web viewer, connected to the local gRPC proxy."""
    return f"http://127.0.0.1:{web_port}/?url={quote(f'rerun+http://127.0.0.1:{grpc_port}/proxy', safe='')}"


@dataclass
class Viewer:
    """A `rerun` process this command started: a native window or the web viewer with its gRPC proxy."""

    proc: subprocess.Popen
    web: bool
    grpc_port: int
    web_port: int
    log: Path | None = None

    @property
    def grpc_url(self) -> str:
        return f"rerun+http://127.0.0.1:{self.grpc_port}/proxy"

    @property
    def url(self) -> str:
        return web_url(self.web_port, self.grpc_port) if self.web else self.grpc_url

    def stop(self) -> None:
        """Stop the process (SIGTERM, then SIGKILL after 3 s)."""
        import signal

        for sig in (signal.SIGTERM, signal.SIGKILL):
            if self.proc.poll() is not None:
                return
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(self.proc.pid, sig)  # its own session: the whole group
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.proc.wait(timeout=3.0)


def background_priority(pid: int | None = None) -> None:
    """Lowest CPU priority for a viewer process (this one, or pid): nice 19, and, when it leads its
    own session, the same for that session's CFS autogroup, because autogroups share the CPU as
    equals whatever their processes' nice (`gcs demo` and open_viewer start each child in its own
    session; a `gcs view` typed into a terminal shares the terminal's and leaves it alone). The
    viewer only reads, so on a busy machine it takes what the simulation leaves and does not slow
    the lockstep loop. Best effort (Linux; nothing elsewhere)."""
    target = os.getpid() if pid is None else pid
    with contextlib.suppress(OSError, AttributeError):
        os.setpriority(os.PRIO_PROCESS, target, 19)
        if os.getsid(target) == target:
            Path(f"/proc/{target}/autogroup").write_text("19")


SCREENSHOT_WINDOW = "1280x800"  # the native window's size (logical points) for --screenshot


def open_viewer(web: bool, grpc_port: int = DEFAULT_GRPC_PORT, web_port: int = DEFAULT_WEB_PORT,
                paths: tuple[str, ...] = (), log_path: Path | None = None,
                say: Callable[[str], None] = print, screenshot: Path | None = None) -> Viewer:
    """Start the viewer on 127.0.0.1 (web when asked or when no display is there); waits for its gRPC port.

    screenshot: the native viewer saves a PNG of its window there once it has drawn its data, then
    quits (rerun's --screenshot-to); ViewUnavailable without a display (Xvfb will do)."""
    if screenshot is not None and (web or not has_display()):
        raise ViewUnavailable("--screenshot needs the native viewer and a display ($DISPLAY; on a headless "
                              "machine run it under xvfb-run)")
    if not web and not has_display():
        say("view: no display ($DISPLAY and $WAYLAND_DISPLAY unset): serving the web viewer instead")
        web = True
    cmd = [rerun_executable(), "--bind", "127.0.0.1", "--port", str(grpc_port)]
    if web:
        cmd += ["--serve-web", "--web-viewer-port", str(web_port)]
    if screenshot is not None:
        cmd += ["--window-size", SCREENSHOT_WINDOW, "--screenshot-to", str(screenshot)]
    cmd += list(paths)
    out = log_path.open("ab") if log_path is not None else subprocess.DEVNULL
    try:
        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT,
                                start_new_session=True)
    finally:
        if not isinstance(out, int):  # the log file opened above (else DEVNULL)
            out.close()
    background_priority(proc.pid)
    v = Viewer(proc, web, grpc_port, web_port, log_path)
    import socket

    deadline = time.monotonic() + 15.0
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise ViewUnavailable(f"the rerun viewer exited with code {proc.returncode} (command: {' '.join(cmd)}"
                                  f"{'; log ' + str(log_path) if log_path else ''})")
        with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", grpc_port), timeout=0.2):
            return v
        time.sleep(0.1)
    v.stop()
    raise ViewUnavailable(f"the rerun viewer did not open port {grpc_port} within 15 s")


# ---- the live stream ----------------------------------------------------------------------------
def kind_of_world(world: dict[str, np.ndarray]) -> str:
    """Mission kind from the world truth's keys (when no scenario was given)."""
    if "leader_state" in world:
        return "flock"
    if "next_ring" in world:
        return "race"
    if "obstacle_clearance_m" in world:
        return "formation"
    return "generic"


def delivered_pairs(prev: np.ndarray | None, cur: np.ndarray) -> np.ndarray:
    """(m, 2) undirected drone pairs (a < b) whose delivered counter M[sender, receiver] grew since prev."""
    if prev is None or prev.shape != cur.shape:
        return np.zeros((0, 2), dtype=int)
    grew = (cur - prev) > 0
    grew = grew | grew.T
    a, b = np.nonzero(np.triu(grew, 1))
    return np.column_stack([a, b])


class LiveView:
    """Zenoh in, Rerun out. `poll()` once per VIEW_PERIOD_S; `close()` undeclares everything."""

    def __init__(self, rec: Any, session: Any, fleet: str, n: int | None, scene: Scene) -> None:
        import zenoh

        from simulator.view_stream import view_key
        from swarm_wire.codec import check_fleet_name

        self.rec, self.session, self.fleet, self.n, self.scene = rec, session, check_fleet_name(fleet), n, scene
        self._view = session.declare_subscriber(view_key(fleet), zenoh.handlers.RingChannel(1024))
        self._state = session.declare_subscriber(f"swarm/{fleet}/drone/*/state", zenoh.handlers.RingChannel(8192))
        self.blocks: dict[int, np.ndarray] = {}
        self.frames = 0
        self.rejected = 0
        self.t_s: float | None = None
        self._hist: collections.deque[tuple[float, np.ndarray]] = collections.deque()
        self._next_trail_t = -np.inf
        self._crashed: np.ndarray | None = None
        self._crash_pos: list[np.ndarray] = []
        self._static_done = False
        self._links: np.ndarray | None = None
        self._links_lock = threading.Lock()
        self._stop = threading.Event()
        self._stats_thread = threading.Thread(target=self._poll_links, daemon=True, name="view-links")
        self._stats_thread.start()

    # -- inputs --
    def _poll_links(self) -> None:
        from fleet.bus.bus import collect_stats, link_matrix

        prev = None
        while not self._stop.wait(LINK_PERIOD_S):
            if self.n is None:
                continue
            try:
                stats = collect_stats(self.session, self.fleet, self.n, timeout_s=0.8)
            except Exception:  # a closing session, or no fleet yet: try again
                continue
            if not stats:
                continue
            try:
                cur = link_matrix(stats, "delivered", self.n)
            except (KeyError, TypeError, ValueError):
                self.rejected += 1
                continue
            pairs = delivered_pairs(prev, cur)
            prev = cur
            with self._links_lock:
                self._links = pairs

    def _drain_states(self) -> None:
        from swarm_wire.codec import decode_state

        assert self.n is not None  # poll() drains states only after a frame set the fleet size
        while True:
            s = self._state.try_recv()
            if s is None:
                return
            msg, _ = decode_state(s.payload.to_bytes(), self.n)
            if msg is None:
                self.rejected += 1
                continue
            self.blocks[msg.drone_id] = np.array(msg.block)

    def _drain_frames(self) -> list[Any]:
        from simulator.view_stream import decode_view

        out: list[Any] = []
        while True:
            s = self._view.try_recv()
            if s is None:
                return out
            f, _ = decode_view(s.payload.to_bytes())
            if f is not None and self.n is None:
                self.n = f.pos_ned_m.shape[0]  # no --drones: the simulator's fleet size
            if f is None or f.pos_ned_m.shape[0] != self.n or (self.t_s is not None and f.t_s <= self.t_s):
                self.rejected += 1  # bad payload, another fleet size, or a held clock's repeat
                continue
            self.t_s = f.t_s
            out.append(f)

    # -- output --
    def poll(self) -> int:
        """Log every frame that arrived since the last call (one batch); returns how many."""
        frames = self._drain_frames()
        if not frames:
            return 0
        self._drain_states()
        rec, scene = self.rec, self.scene
        if not self._static_done:
            if scene.kind == "generic":
                scene.kind = kind_of_world(frames[0].world)
            ring_centres_from_world(frames[0].world, scene)
            rec.send_blueprint(rrd.blueprint(scene, rrd.eye_for(frames[-1].pos_ned_m)))
            rrd.log_static(rec, scene)
            self._static_done = True
        t = np.array([f.t_s for f in frames])
        pos = np.stack([f.pos_ned_m for f in frames])
        vel = np.stack([f.vel_ned_mps for f in frames])
        crashed = np.stack([f.crashed for f in frames])
        rrd.log_drones(rec, t, pos, np.stack([f.quat_wxyz for f in frames]), np.stack([f.mode for f in frames]),
                       np.stack([f.armed for f in frames]), crashed)
        world = {k: np.stack([f.world[k] for f in frames]) for k in frames[0].world
                 if all(k in f.world and f.world[k].shape == frames[0].world[k].shape for f in frames)}
        if "leader_state" in world:
            rrd.log_leader(rec, t, world["leader_state"])
        if "next_ring" in world:
            rrd.log_next_rings(rec, t, world["next_ring"], scene)
        self._log_blocks(t[-1:])
        m = np.flatnonzero(np.diff(np.floor(t / METRIC_PERIOD_S), prepend=-1.0) > 0)  # <= 10 samples per sim s
        for name, v in rrd.metric_series(t[m], pos[m], vel[m], {k: a[m] for k, a in world.items()}, scene).items():
            rrd.log_series(rec, name, t[m], v)
        self._log_trails(t, pos)
        self._log_crashes(t, pos, crashed)
        with self._links_lock:
            links, self._links = self._links, None
        if links is not None:
            rrd.log_links(rec, t[-1:], [pos[-1]], [links])
        self.frames += len(frames)
        return len(frames)

    def _log_blocks(self, t: np.ndarray) -> None:
        if not self.blocks:
            return
        assert self.n is not None  # set by the first frame, before poll() logs anything
        if self.scene.kind == "flock":
            q = np.full((1, self.n, 3), np.nan)
            for i, b in self.blocks.items():
                if b.size >= 9 and np.any(b[:3] != 0.0):  # the KCF state [q_hat, p_hat, u_hat]; zeros: not started
                    q[0, i] = b[:3]
            rrd.log_leader_estimates(self.rec, t, q)
        elif self.scene.kind == "formation" and self.scene.offsets_ned_m is not None:
            b0 = self.blocks.get(0)
            if b0 is not None and b0.size >= 12:  # drone 0's block[9:12]: the virtual-leader reference
                rrd.log_slots(self.rec, t, b0[None, 9:12], self.scene.offsets_ned_m)

    def _log_trails(self, t: np.ndarray, pos: np.ndarray) -> None:
        for tt, p in zip(t, pos, strict=True):
            self._hist.append((float(tt), p))
        while self._hist and self._hist[0][0] < t[-1] - rrd.TRAIL_S - 1.0:
            self._hist.popleft()
        if t[-1] >= self._next_trail_t:
            self._next_trail_t = t[-1] + rrd.TRAIL_EVERY_S
            ht = np.array([h[0] for h in self._hist])
            hp = np.stack([h[1] for h in self._hist])
            rrd.log_trails(self.rec, [t[-1]], [rrd.trail_strips(ht, hp, t[-1])])

    def _log_crashes(self, t: np.ndarray, pos: np.ndarray, crashed: np.ndarray) -> None:
        assert self.n is not None  # set by the first frame, before poll() logs anything
        prev = np.zeros(self.n, bool) if self._crashed is None else self._crashed
        for j in range(len(t)):
            new = np.flatnonzero(crashed[j] & ~prev)
            if new.size:
                self._crash_pos.extend(pos[j, new])
                rrd.log_collision_markers(self.rec, t[j:j + 1], [np.array(self._crash_pos)])
                for i in new:
                    rrd.log_text(self.rec, float(t[j]), f"t = {t[j]:.2f} s: drone {i} crashed", "WARN")
            prev = crashed[j]
        self._crashed = prev.copy()

    def close(self) -> None:
        self._stop.set()
        self._stats_thread.join(timeout=3.0)
        for sub in (self._view, self._state):
            with contextlib.suppress(Exception):
                sub.undeclare()


def run_live(target: FleetTarget, n: int | None, scene: Scene, web: bool = False,
             grpc_port: int = DEFAULT_GRPC_PORT, web_port: int = DEFAULT_WEB_PORT, save: Path | None = None,
             duration_s: float | None = None, say: Callable[[str], None] = print, log_path: Path | None = None,
             screenshot: Path | None = None) -> int:
    """`gcs view` without a run directory: until Ctrl-C, duration_s wall seconds or the native viewer's
    window closing (by hand, or once it saved `screenshot`); returns frames logged."""
    rr = require_rerun()
    background_priority()
    fleet, base_port = target.fleet, target.base_port
    try:
        session = target.open_zenoh_or_raise()
    except (RuntimeError, ValueError) as exc:
        raise ViewUnavailable(str(exc)) from None
    viewer = None
    live = None
    rec = None
    try:
        viewer = open_viewer(web, grpc_port, web_port, log_path=log_path, say=say, screenshot=screenshot)
        rec = rrd.new_recording(recording_id=f"live-{fleet}-{int(time.time())}")
        sinks = [rr.GrpcSink(viewer.grpc_url)]
        if save is not None:
            sinks.append(rr.FileSink(str(save)))
        rec.set_sinks(*sinks)
        say(f"view: {'web viewer at ' + viewer.url if viewer.web else 'native viewer'} (fleet {fleet!r}, "
            f"{n or 'all'} drones{', saving to ' + str(save) if save else ''}); Ctrl-C to stop")
        live = LiveView(rec, session, fleet, n, scene)
        t_end = None if duration_s is None else time.monotonic() + duration_s
        warned = False
        t0 = time.monotonic()
        next_t = t0
        try:
            while (t_end is None or time.monotonic() < t_end) and viewer.proc.poll() is None:
                next_t += VIEW_PERIOD_S
                time.sleep(max(0.0, next_t - time.monotonic()))
                live.poll()
                if not warned and live.frames == 0 and time.monotonic() - t0 > 10.0:
                    say(f"view: no frames from the simulator on swarm/{fleet}/sim/view after 10 s - is `sitl run` "
                        f"running with --fleet {fleet} --base-port {base_port}, without --no-truth, its clock "
                        "not held?")
                    warned = True
        except KeyboardInterrupt:
            pass
        if screenshot is not None:
            if viewer.proc.poll() is None or not Path(screenshot).is_file():
                raise ViewUnavailable(f"the viewer did not save {screenshot} (still running: "
                                      f"{viewer.proc.poll() is None}); its window needs the swarm's data first")
            say(f"view: screenshot in {screenshot}")
        return live.frames
    finally:
        if live is not None:
            live.close()
        if rec is not None:  # flushed to the viewer and the file before the viewer goes
            with contextlib.suppress(Exception):
                rec.flush()
                rec.disconnect()
        with contextlib.suppress(Exception):
            session.close()
        if viewer is not None and viewer.web:
            viewer.stop()  # the web server; a native window stays open for the user
