"""Test-session layout.

- Everything under tests/integration is marked `integration` (real processes and sockets), so
  `pytest -m "not integration"` is the fast path of pure tests.
- pytest-xdist runs two workers (`-n 2 --dist loadgroup`, pyproject addopts). The integration tests
  form two groups, each run one test after another on one worker: "sitl" (timing-sensitive: RTF
  checks, floods, kills, real-time fleets) and "sitl_tolerant" (tests whose checks are on sim time
  and that stand a busy CPU: one small simulator with a client waiting on sim events, or a lockstep
  run); the unit tests fill the workers around them.
- Each worker gets its own port blocks: SWARM_TEST_PORT_BASE (MAVLink UDP) and
  SWARM_ZENOH_BASE_PORT (Zenoh TCP), from the values you set (default: from the session's pid,
  so two test runs on one machine differ) plus a per-worker offset, so the two workers never share
  a port. Every fixture and test reads these two variables first.
"""

from __future__ import annotations

import os

import pytest

# integration modules that run beside the "sitl" group (checks on sim time, they stand a busy CPU)
TOLERANT_MODULES = frozenset({
    "test_offboard_position.py", "test_mission_sitl.py", "test_gcs_plan.py", "test_stock_mavsdk.py",
    "test_stock_mavproxy.py", "test_view.py", "test_sitl_flight.py",
    "test_race_sitl.py", "test_formation_sitl.py", "test_gcs_demo.py",  # lockstep runs
})
_MAV_BLOCK, _ZENOH_BLOCK = 1200, 2400  # per worker; a test uses < 200 UDP and < 2100 TCP ports of its block


def pytest_configure(config: pytest.Config) -> None:
    worker = os.environ.get("PYTEST_XDIST_WORKER")  # "gw0", "gw1" in an xdist worker
    if not worker:
        return
    k = int(worker.removeprefix("gw"))
    session = os.getppid() % 4  # the controller's pid: another run on this machine likely differs
    mav = int(os.environ.get("SWARM_TEST_PORT_BASE", 20000 + session * 2 * _MAV_BLOCK))
    zen = int(os.environ.get("SWARM_ZENOH_BASE_PORT", 10000 + session * 2 * _ZENOH_BLOCK))
    os.environ["SWARM_TEST_PORT_BASE"] = str(mav + k * _MAV_BLOCK)
    os.environ["SWARM_ZENOH_BASE_PORT"] = str(zen + k * _ZENOH_BLOCK)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if "integration" in item.path.parts:
            item.add_marker(pytest.mark.integration)
        if item.get_closest_marker("integration") is not None:
            group = "sitl_tolerant" if item.path.name in TOLERANT_MODULES else "sitl"
            item.add_marker(pytest.mark.xdist_group(group))
