"""`gcs view`: a live 3-D view and a replay of every run in Rerun (docs/gcs.md "Viewing a run").

scene.py   what a run's world looks like (rings, obstacles, plan, slots) from its scenario
rrd.py     what is logged to Rerun and how (entity paths, colours, columns on the sim_time timeline)
replay.py  a run directory -> run.rrd (written by `gcs report`), `gcs view RUN_DIR`
live.py    the Zenoh subscriber that streams a running simulation to a viewer

Rerun (the `rerun-sdk` package) is an optional dependency: `pip install -e .[view]`. Nothing else in
gcs imports this package at module level, so gcs runs without it.
"""

from __future__ import annotations

from types import ModuleType

RERUN_MISSING = "gcs view needs the Rerun SDK: pip install -e .[view] (or pip install rerun-sdk)"


class ViewUnavailable(RuntimeError):
    """Rerun is not installed (or cannot start a viewer here)."""


def require_rerun() -> ModuleType:
    """The rerun module, or ViewUnavailable with the install line."""
    try:
        import rerun
    except ImportError as exc:
        raise ViewUnavailable(RERUN_MISSING) from exc
    return rerun
