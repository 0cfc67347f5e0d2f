"""Fixtures for SITL integration tests: real processes, real UDP, real Zenoh, always cleaned up.

Ports come from SWARM_TEST_PORT_BASE (MAVLink) and SWARM_ZENOH_BASE_PORT (Zenoh) when set, else
from the test process's pid, so two test runs on one machine do not collide.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest


def _free_udp(port: int) -> bool:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind(("127.0.0.1", port))
        return True
    except OSError:
        return False
    finally:
        s.close()


@pytest.fixture(scope="session", autouse=True)
def numba_cache() -> None:
    """Compile the simulator's numba kernels once, before any test starts a simulator process under a
    timeout (a fresh checkout has no cache; the child processes load what this writes)."""
    from simulator.warmup import warm_numba_cache

    warm_numba_cache()


def port_block(offset: int, size: int = 1) -> int:
    """The first free block of `size` UDP ports from SWARM_TEST_PORT_BASE (default: from the pid) +
    offset, for a module-scoped simulator (each module its own offset, clear of mav_base_port's 60)."""
    base = int(os.environ.get("SWARM_TEST_PORT_BASE", 20000 + (os.getpid() % 100) * 100)) + offset
    for _ in range(50):
        if all(_free_udp(base + k) for k in range(size)):
            return base
        base += size
    pytest.fail(f"no free block of {size} UDP port(s) from {base - 50 * size}")


def child_env(zenoh_offset: int = 0) -> dict[str, str]:
    """Environment for children: unbuffered output and a private Zenoh port range (SWARM_ZENOH_BASE_PORT
    when set, else from the pid, + zenoh_offset so a module's simulator stays clear of the others')."""
    env = dict(os.environ)
    env.setdefault("SWARM_ZENOH_BASE_PORT", str(10000 + (os.getpid() % 8) * 1200 + zenoh_offset))
    env["PYTHONUNBUFFERED"] = "1"
    return env


def start_sitl(procs: Procs, base: int, n: int, *extra: str) -> subprocess.Popen:
    """`sitl run --drones n --base-port base *extra`, returned once it has said it runs."""
    p = procs.start("sitl", "-m", "simulator.cli", "run", "--drones", str(n), "--base-port", str(base), *extra)
    procs.wait_log(p, "sitl:", 30)
    return p


@pytest.fixture
def mav_base_port() -> int:
    """A block of 60 free UDP ports for drone endpoints."""
    base = int(os.environ.get("SWARM_TEST_PORT_BASE", 20000 + (os.getpid() % 100) * 100))
    for _ in range(20):
        if all(_free_udp(base + k) for k in range(60)):
            return base
        base += 60
    pytest.fail("no free UDP port block for the test")


@pytest.fixture
def zenoh_env(tmp_path: Path) -> dict[str, str]:
    """Environment for children: a private Zenoh port range."""
    return child_env()


class Procs:
    """Children in their own sessions; killed (whole process groups) at teardown."""

    def __init__(self, log_dir: Path, env: dict[str, str]) -> None:
        self.log_dir = log_dir
        self.env = env
        self.procs: list[tuple[subprocess.Popen, Path]] = []

    def start(self, name: str, *args: str) -> subprocess.Popen:
        log = self.log_dir / f"{name}.log"
        fh = log.open("w")
        p = subprocess.Popen([sys.executable, "-u", *args], stdout=fh, stderr=subprocess.STDOUT,
                             stdin=subprocess.DEVNULL, env=self.env, start_new_session=True)
        fh.close()
        self.procs.append((p, log))
        return p

    def log(self, p: subprocess.Popen) -> str:
        for q, path in self.procs:
            if q is p:
                return path.read_text(errors="replace")
        return ""

    def wait_log(self, p: subprocess.Popen, text: str, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if text in self.log(p):
                return
            if p.poll() is not None:
                raise AssertionError(f"process exited ({p.returncode}) before {text!r}:\n{self.log(p)[-3000:]}")
            time.sleep(0.1)
        raise AssertionError(f"{text!r} not seen within {timeout_s} s:\n{self.log(p)[-3000:]}")

    def stop_all(self) -> None:
        for p, _ in self.procs:
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass
        for p, _ in self.procs:
            try:
                p.wait(timeout=8)
            except subprocess.TimeoutExpired:
                try:
                    os.killpg(p.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                p.wait(timeout=5)


@pytest.fixture
def procs(tmp_path: Path, zenoh_env: dict[str, str]):
    pg = Procs(tmp_path, zenoh_env)
    try:
        yield pg
    finally:
        pg.stop_all()
