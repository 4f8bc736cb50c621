"""What ``sacplanner demo`` shows at the end: the outcome table and trajectory pictures (its
live table is `sacplanner top`'s)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from rich.table import Table


def outcome_table(summaries: dict[str, dict]) -> Table:
    t = Table(title="outcome")
    for col in (
        "robot",
        "outcome",
        "final state",
        "collision",
        "accepted",
        "dropped",
        "latency p50 ms",
        "latency p99 ms",
    ):
        t.add_column(col, justify="right")
    for rid, s in sorted(summaries.items()):
        lat = s.get("latency_ms", {}) or {}
        outcome = (
            "goal"
            if s.get("final_state") == "goal_reached"
            else ("collision" if s.get("collision") else "not reached")
        )
        t.add_row(
            rid,
            outcome,
            str(s.get("final_state")),
            str(s.get("collision") or "-"),
            str(s.get("accepted", "-")),
            str(sum((s.get("dropped") or {}).values())),
            _fmt(lat.get("p50")),
            _fmt(lat.get("p99")),
        )
    return t


def _fmt(v) -> str:
    return "-" if v is None else f"{v:.1f}"


def plot_fleet(map_yaml: Path, robots: dict, png: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from common.grid import load_map

    grid = load_map(map_yaml)
    fig, ax = plt.subplots(figsize=(8, 5))
    extent = grid.extent
    ax.imshow(grid.occupied(), origin="lower", extent=extent, cmap="Greys", vmin=0, vmax=1.6)
    for i, (rid, r) in enumerate(sorted(robots.items())):
        tr = np.array([p[1:3] for p in r["trajectory"]]) if r["trajectory"] else np.zeros((0, 2))
        colour = f"C{i}"
        if len(tr):
            ax.plot(tr[:, 0], tr[:, 1], color=colour, lw=2, label=rid)
            ax.plot(*tr[0], "o", color=colour)
        if r.get("goal"):
            ax.plot(*r["goal"], "*", color=colour, ms=12, mec="black")
        col = r["summary"].get("collision")
        if col:
            ax.plot(*col, "X", color="red", ms=12, mec="black")
    ax.set_aspect("equal")
    ax.set_title(title)
    ax.legend(loc="upper right")
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)
