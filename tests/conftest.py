"""Test-session layout.

- Everything under tests/integration is marked `integration` (real processes and sockets), so
  `pytest -m "not integration"` is the fast path of pure tests.
- With pytest-xdist (`-n 2 --dist loadgroup`, pyproject addopts) every integration test runs on
  one worker, one after another, as without xdist (their processes, ports and CPU share stay as
  they were designed), while the unit tests run beside them on the other worker.
"""

from __future__ import annotations

import pytest


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if "integration" in item.path.parts:
            item.add_marker(pytest.mark.integration)
        if item.get_closest_marker("integration") is not None:
            item.add_marker(pytest.mark.xdist_group("sitl"))
