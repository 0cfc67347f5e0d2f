"""numba helpers shared by the compiled kernels (physics, autopilot, attitude loops)."""

from __future__ import annotations

import warnings
from typing import Any

from numba import njit


def jit(fn: Any) -> Any:
    """njit (fastmath off, numpy error model) with an on-disk cache.

    Without any writable cache location (read-only install, no writable home or NUMBA_CACHE_DIR)
    numba refuses cache=True at decoration time; then compile in memory instead (slower first
    call, same code) and say so once.
    """
    try:
        return njit(cache=True, fastmath=False, error_model="numpy")(fn)
    except RuntimeError as exc:  # "cannot cache function ...: no locator available for file ..."
        warnings.warn(f"numba cache unavailable ({exc}); compiling in memory", RuntimeWarning, stacklevel=2)
        return njit(cache=False, fastmath=False, error_model="numpy")(fn)


@jit
def np_min(a, b):
    """np.minimum for two floats inside a kernel (NaN propagates, the first NaN wins)."""
    if a != a:
        return a
    if b != b:
        return b
    return a if a <= b else b


@jit
def np_max(a, b):
    """np.maximum for two floats inside a kernel (NaN propagates, the first NaN wins)."""
    if a != a:
        return a
    if b != b:
        return b
    return a if a >= b else b
