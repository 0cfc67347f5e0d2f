"""Quiet cyclic GC for long control loops (the batch runner, the companion host).

Their per-tick objects die by reference counting; a gen-2 collection that re-walks every long-lived
object (controllers, receivers, recordings) is only a pause in the middle of a tick.
"""

from __future__ import annotations

import contextlib
import gc
from collections.abc import Iterator


@contextlib.contextmanager
def quiet_gc(gen0_threshold: int = 50_000) -> Iterator[None]:
    """Less cyclic-GC work during a run: freeze what exists after setup, collect gen 0 less often.

    The runner's per-tick objects are freed by reference counting; the cyclic collector only
    re-walked the long-lived ones (controllers, receivers, the recording). Changes no result.
    The previous thresholds are restored and the frozen objects unfrozen on exit.
    """
    old = gc.get_threshold()
    gc.collect()
    gc.freeze()
    gc.set_threshold(max(gen0_threshold, old[0]), *old[1:])
    try:
        yield
    finally:
        gc.set_threshold(*old)
        gc.unfreeze()
