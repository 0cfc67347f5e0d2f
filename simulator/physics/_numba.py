"""numba helper shared by the physics kernels."""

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
