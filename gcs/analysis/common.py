"""The generic mission analysis (any run: trajectories, minimum distance) and the figures every analyser shares.

Analyser contract (gcs/analysis/__init__.py): ``analyse(run, out) -> (metrics, figures)``; each analyser
module names its key metrics in KEY_METRICS (the rows of report.md's key-metrics table after the report's
own). NED metres, sim seconds; plots show east, north, up.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from gcs.analysis import RunData

KEY_METRICS: tuple[str, ...] = ()  # the generic analysis adds no metrics of its own


def pairwise_distances(pos: np.ndarray) -> np.ndarray:
    """(n, n) distances between the rows of pos (n, 3); the diagonal is +inf."""
    d = np.linalg.norm(pos[:, None, :] - pos[None, :, :], axis=-1)
    np.fill_diagonal(d, np.inf)
    return d


def min_distance_series(pos: np.ndarray) -> np.ndarray:
    """(k,) minimum inter-agent distance at each sample (inf for a single drone)."""
    return np.array([pairwise_distances(p).min() if p.shape[0] > 1 else math.inf for p in pos])


def mean_nn_distance_series(pos: np.ndarray) -> np.ndarray:
    """(k,) mean over drones of the distance to the nearest neighbour."""
    return np.array([pairwise_distances(p).min(axis=1).mean() if p.shape[0] > 1 else math.nan for p in pos])


def pyplot():  # matplotlib.pyplot
    """matplotlib.pyplot on the Agg backend (files only, no display)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def trajectories(run: RunData, out: Path, leader: np.ndarray | None = None) -> tuple[str, str]:
    """trajectories_3d.png (east, north, up), with the leader's path when given; (file, caption)."""
    plt = pyplot()
    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection="3d")
    for i in range(run.n_drones):  # plot east, north, up
        ax.plot(run.pos[:, i, 1], run.pos[:, i, 0], -run.pos[:, i, 2], lw=0.7)
    if leader is not None:
        ax.plot(leader[:, 1], leader[:, 0], -leader[:, 2], "k-", lw=2.5, label="leader")
        ax.legend(loc="upper left")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_zlabel("up (m)")
    ax.set_title(f"trajectories ({run.n_drones} drones)")
    fig.tight_layout()
    fig.savefig(out / "trajectories_3d.png", dpi=110)
    plt.close(fig)
    return "trajectories_3d.png", "3-D trajectories" + (" with the leader (black)" if leader is not None else "")


def min_distance_plot(run: RunData, out: Path, t: np.ndarray, md: np.ndarray, nn: np.ndarray | None,
                      r0: float | None) -> tuple[str, str]:
    """min_distance.png: the minimum (and mean nearest-neighbour) distance over mission time; (file, caption)."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(t, md, label="min inter-agent distance")
    if nn is not None:
        ax.plot(t, nn, label="mean nearest-neighbour distance", alpha=0.8)
    if r0 is not None:
        ax.axhline(r0, color="k", ls="--", lw=1, label=f"R0 = {r0:g} m")
    ax.set_xlabel("mission time (s)")
    ax.set_ylabel("distance (m)")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "min_distance.png", dpi=110)
    plt.close(fig)
    return "min_distance.png", "minimum inter-agent distance over time" + (" (R0 dashed)" if r0 else "")


def analyse(run: RunData, out: Path) -> tuple[dict[str, Any], list[tuple[str, str]]]:
    """Trajectories and minimum distance; for missions without their own analyser."""

    figs = [trajectories(run, out)]
    if run.n_drones > 1:
        t = run.times - run.t0
        figs.append(min_distance_plot(run, out, t, min_distance_series(run.pos), mean_nn_distance_series(run.pos),
                                      None))
    return {}, figs
