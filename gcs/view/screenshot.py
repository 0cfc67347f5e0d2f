"""A PNG of the web viewer from headless Chromium (the Debian `chromium` package), for tests and the README.

Chromium's one-shot `--screenshot` fires before the Rerun web viewer (WebAssembly + WebGL) has drawn,
so this drives Chromium over the DevTools protocol on a pipe (`--remote-debugging-pipe`: NUL-terminated
JSON on fds 3 and 4, no port, no extra package): load the page, wait, Page.captureScreenshot. Without a
GPU, WebGL runs on SwiftShader (`--use-angle=swiftshader`), and the viewer is told to use WebGL
(`renderer=webgl`) because headless Chromium has no WebGPU adapter here.
"""

from __future__ import annotations

import base64
import contextlib
import json
import os
import shutil
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome")


def find_chromium() -> str | None:
    """Path of a Chromium executable on PATH, or None."""
    for name in CHROMIUM_NAMES:
        exe = shutil.which(name)
        if exe:
            return exe
    return None


class _Pipe:
    def __init__(self, proc: subprocess.Popen, wfd: int, rfd: int) -> None:
        self.proc, self.w, self.r = proc, wfd, rfd
        self._buf = b""
        self._id = 0

    def call(self, method: str, params: dict | None = None, session: str | None = None,
             timeout_s: float = 30.0) -> dict:
        self._id += 1
        msg: dict = {"id": self._id, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = session
        os.write(self.w, json.dumps(msg).encode() + b"\0")
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            while b"\0" in self._buf:
                raw, self._buf = self._buf.split(b"\0", 1)
                reply = json.loads(raw)
                if reply.get("id") == self._id:
                    if "error" in reply:
                        raise RuntimeError(f"chromium {method}: {reply['error']}")
                    return reply.get("result", {})
            chunk = os.read(self.r, 1 << 20)
            if not chunk:
                raise RuntimeError(f"chromium closed the DevTools pipe during {method}")
            self._buf += chunk
        raise TimeoutError(f"chromium {method}: no answer in {timeout_s:g} s")


def screenshot(url: str, out_png: str | Path, wait_s: float = 20.0, size: tuple[int, int] = (1600, 900),
               chromium: str | None = None, ready: Callable[[bytes], bool] | None = None,
               poll_s: float = 2.0) -> Path:
    """Load url in headless Chromium and write the page as a PNG after wait_s seconds, or, with ready, at the
    first capture (every poll_s) that ready(png bytes) accepts, the last one after wait_s; returns its path."""
    exe = chromium or find_chromium()
    if exe is None:
        raise FileNotFoundError("no chromium on PATH (Debian: apt-get install -y chromium)")
    import fcntl

    def high(fd: int) -> int:  # above 4, so the child's dup2 onto 3 and 4 cannot clobber one of them
        new = fcntl.fcntl(fd, fcntl.F_DUPFD_CLOEXEC, 10)
        os.close(fd)
        return new

    to_chrome_r, to_chrome_w = (high(fd) for fd in os.pipe())
    from_chrome_r, from_chrome_w = (high(fd) for fd in os.pipe())
    args = [exe, "--headless=new", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
            "--ignore-gpu-blocklist", "--no-first-run", "--disable-extensions", "--user-data-dir=" +
            str(Path(out_png).with_suffix(".chromium-profile")), f"--window-size={size[0]},{size[1]}",
            "--remote-debugging-pipe", url]
    # DevTools reads commands on fd 3 and writes replies on fd 4
    proc = subprocess.Popen(args, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            pass_fds=(3, 4), preexec_fn=lambda: (os.dup2(to_chrome_r, 3), os.dup2(from_chrome_w, 4)),
                            start_new_session=True)
    os.close(to_chrome_r)
    os.close(from_chrome_w)
    pipe = _Pipe(proc, to_chrome_w, from_chrome_r)
    try:
        page = None
        deadline = time.monotonic() + 20.0
        while page is None and time.monotonic() < deadline:
            targets = pipe.call("Target.getTargets")["targetInfos"]
            page = next((t for t in targets if t.get("type") == "page"), None)
            if page is None:
                time.sleep(0.2)
        if page is None:
            raise RuntimeError("chromium opened no page")
        session = pipe.call("Target.attachToTarget", {"targetId": page["targetId"], "flatten": True})["sessionId"]
        t_end = time.monotonic() + wait_s
        while True:
            time.sleep(poll_s if ready is not None else wait_s)
            png = base64.b64decode(pipe.call("Page.captureScreenshot", {"format": "png"}, session=session,
                                             timeout_s=60.0)["data"])
            if ready is None or ready(png) or time.monotonic() >= t_end:
                break
        out = Path(out_png)
        out.write_bytes(png)
        return out
    finally:
        with contextlib.suppress(Exception):
            pipe.call("Browser.close", timeout_s=5.0)
        for fd in (to_chrome_w, from_chrome_r):
            with contextlib.suppress(OSError):
                os.close(fd)
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout=5.0)
        if proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, 9)
            proc.wait(timeout=5.0)
        shutil.rmtree(Path(out_png).with_suffix(".chromium-profile"), ignore_errors=True)
