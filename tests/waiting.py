"""The tests' one way to wait: `wait_until(pred, timeout_s, what)`.

A test that waits for something polls a predicate until it holds and fails, when it never does,
with what it was waiting for and what it reached (the `reached` callable, else the predicate's
last value). It never asserts on whatever happened to be there when a deadline ran out.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any, TypeVar

T = TypeVar("T")


class WaitTimeout(AssertionError):
    pass


def wait_until(pred: Callable[[], T], timeout_s: float, what: str, *, poll_s: float = 0.05,
               reached: Callable[[], Any] | None = None) -> T:
    """Poll pred() every poll_s until it returns a truthy value (returned); after timeout_s of wall
    time raise WaitTimeout naming `what` and what was reached."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = pred()
        if value:
            return value
        if time.monotonic() >= deadline:
            got = reached() if reached is not None else value
            raise WaitTimeout(f"timed out after {timeout_s:g} s waiting for {what}; reached: {got!r}")
        time.sleep(poll_s)
