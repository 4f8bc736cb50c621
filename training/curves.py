"""Learning-curve figure from a run's metrics.csv."""

from __future__ import annotations

import csv
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def plot_learning_curve(csv_path: Path, png_path: Path) -> None:
    with open(csv_path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return
    ep = [int(r["episode"]) for r in rows]
    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    ax[0].plot(ep, [float(r["success_100"]) for r in rows], label="success (last 100)")
    ax[0].plot(ep, [float(r["collision_100"]) for r in rows], label="collision (last 100)")
    ax[0].set_xlabel("episode")
    ax[0].set_ylim(0, 1)
    ax[0].legend()
    ax[0].grid(alpha=0.3)
    ax[1].plot(ep, [float(r["return"]) for r in rows], ".", ms=2, alpha=0.4)
    ax[1].set_xlabel("episode")
    ax[1].set_ylabel("return")
    ax[1].grid(alpha=0.3)
    for a in ax:
        phases = [(int(r["episode"]), r["phase"]) for r in rows]
        start = next((e for e, p in phases if p == "sac"), None)
        if start:
            a.axvline(start, color="grey", ls="--", lw=0.8)
    fig.tight_layout()
    fig.savefig(png_path, dpi=110)
    plt.close(fig)
