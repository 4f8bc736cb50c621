"""The paper's figures: trajectories coloured by linear velocity (reversing in its own
colour, collisions marked, occupancy in grey with every position of moving obstacles),
and one run's v / front-obstacle distance / w over time."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402

from common.grid import OccupancyGrid  # noqa: E402
from sim.runner import RunResult  # noqa: E402

REVERSE_COLOUR = "tab:blue"


def _occupancy(ax, grid: OccupancyGrid, results: list[RunResult]) -> None:
    extent = grid.extent
    ax.imshow(
        grid.occupied(),
        origin="lower",
        extent=extent,
        cmap="Greys",
        vmin=0,
        vmax=1.6,
        interpolation="nearest",
    )
    for r in results:
        for x, y, rad in r.obstacle_trace[::3]:
            ax.add_patch(plt.Circle((x, y), rad, color="0.6", alpha=0.08, lw=0))
        for x, y, _ in r.unexpected:
            ax.add_patch(plt.Rectangle((x - 0.2, y - 0.2), 0.4, 0.4, color="0.35", alpha=0.5))


def plot_trajectories(
    grid: OccupancyGrid, results: list[RunResult], title: str, path: Path, v_max: float = 0.5
) -> None:
    fig, ax = plt.subplots(figsize=(7, 4.6))
    _occupancy(ax, grid, results)
    norm = plt.Normalize(0.0, v_max)
    lc = None
    for r in results:
        xy = np.array([(k.x, k.y) for k in r.ticks])
        v = np.array([k.v for k in r.ticks])
        if len(xy) < 2:
            continue
        segs = np.stack([xy[:-1], xy[1:]], axis=1)
        fwd = v[:-1] >= -0.01
        lc = LineCollection(segs[fwd], cmap="autumn_r", norm=norm, lw=2)
        lc.set_array(v[:-1][fwd])
        ax.add_collection(lc)
        ax.add_collection(LineCollection(segs[~fwd], colors=REVERSE_COLOUR, lw=2.5))
        ax.plot(*xy[0], "o", color="green", ms=5)
        ax.plot(*xy[-1], "*", color="black", ms=8)
        for x, y, _ in r.collisions:
            ax.plot(x, y, "X", color="red", ms=10, mec="black")
    if lc is not None:
        fig.colorbar(lc, ax=ax, label="linear velocity (m/s); blue: reversing", shrink=0.8)
    xs = [k.x for r in results for k in r.ticks]
    ys = [k.y for r in results for k in r.ticks]
    if xs:
        ax.set_xlim(min(xs) - 1.5, max(xs) + 1.5)
        ax.set_ylim(min(ys) - 1.5, max(ys) + 1.5)
    ax.set_aspect("equal")
    ax.set_title(title)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_time_series(runs: dict[str, RunResult], path: Path) -> None:
    """Linear velocity, front-obstacle distance and angular velocity over time (paper Fig. 5)."""
    fig, axes = plt.subplots(3, 1, figsize=(7, 6.5), sharex=True)
    for name, r in runs.items():
        t = np.array([k.t for k in r.ticks])
        axes[0].plot(t, [k.v for k in r.ticks], label=name)
        axes[1].plot(t, np.minimum([k.front for k in r.ticks], 8.0), label=name)
        axes[2].plot(t, [k.w for k in r.ticks], label=name)
    for ax, label in zip(axes, ("v (m/s)", "front obstacle (m)", "w (rad/s)"), strict=True):
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].axhline(0, color="k", lw=0.6)
    axes[0].legend()
    axes[-1].set_xlabel("time (s)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
