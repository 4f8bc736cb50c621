"""``sacplanner barn``: the BARN benchmark's worlds in closed loop, for each planner.

Each run drives the robot from BARN's start to its goal through the deployment's stages
(``sim.runner.ClosedLoop``, as ``sacplanner scenarios``), by default behind the robot
agent's safety shield as deployed, under BARN's rules: a collision or the time limit
(100 s) fails the run. A run's score is BARN's, ``success * t_opt / clip(t, 2 t_opt,
8 t_opt)``, with ``t_opt`` the length of the global plan on the world's map divided by
this robot's top speed.

As deployed, the edge follows the goal (``--recoveries on``, the default): a robot stuck
gets the recovery behaviours in order, and a goal the edge aborts ends the run
(``aborted``); ``recoveries_per_run`` counts the recoveries started.
"""

from __future__ import annotations

import json
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.progress import track
from rich.table import Table

from common.robot import CONTROL_PERIOD_S

OUTCOMES = ("success", "collision", "timeout", "aborted")
HARD_WORLDS_PER_PLANNER = 4  # worlds drawn per planner with --figures


def register(sub) -> None:
    from sim.scenarios.barn import DEFAULT_CYLINDERS, TIME_LIMIT_S

    p = sub.add_parser(
        "barn",
        help="the BARN benchmark: its 250 cylinder worlds in closed loop, per planner",
        description="Run each BARN world from its start (-2.25, 3.0) to its goal (-2.25, 13.0) "
        "through the closed loop, under BARN's rules (a collision or the time limit fails), and "
        "report per planner the success, collision, timeout and aborted rates, the mean time of "
        "successful runs and BARN's mean score, and the recoveries started per run.",
    )
    p.add_argument("--planners", default="sac,dwa,sp", help="comma list of sac, dwa, sp")
    p.add_argument(
        "--worlds", default="0-249", help="world indices: ranges and comma lists (0-249, 0,10,20)"
    )
    p.add_argument("--runs", type=int, default=1, help="runs per world and planner")
    p.add_argument("--json", type=Path, default=None, help="write the results here")
    p.add_argument(
        "--figures", type=Path, default=None, help="trajectories of the hardest worlds, per planner"
    )
    p.add_argument(
        "--shield",
        choices=("on", "off"),
        default="on",
        help="the robot agent's safety shield between planner and drive: on (as deployed) or "
        "off (the planner alone)",
    )
    p.add_argument(
        "--recoveries",
        choices=("on", "off"),
        default="on",
        help="the edge's progress checking and recovery behaviours: on (as deployed) or off",
    )
    p.add_argument(
        "--cylinders", type=Path, default=DEFAULT_CYLINDERS, help="the BARN worlds' cylinders file"
    )
    p.add_argument(
        "--maps",
        type=Path,
        default=None,
        help="also write each world as a map_server map here (barn_world_N.yaml, for serve --map)",
    )
    p.add_argument(
        "--time-limit", type=float, default=TIME_LIMIT_S, help="seconds before a run fails"
    )
    p.add_argument("--policy", type=Path, default=None, help="SAC checkpoint (default shipped)")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=run)


def parse_worlds(spec: str) -> list[int]:
    """World indices from ranges and comma lists ("0-249", "0,10,20", "0-4,10"), in order."""
    worlds: list[int] = []
    for part in (p.strip() for p in spec.split(",")):
        lo, sep, hi = part.partition("-")
        try:
            first, last = (int(lo), int(hi)) if sep else (int(part), int(part))
        except ValueError:
            raise ValueError(f"bad world list {spec!r}: {part!r} is not N or N-M") from None
        if first > last or first < 0:
            raise ValueError(f"bad world range {part!r} in {spec!r}")
        worlds += [w for w in range(first, last + 1) if w not in worlds]
    return worlds


def outcome(result) -> str:
    """BARN's outcome of a run: any collision fails it, then the goal reached or not."""
    if result.collisions:
        return "collision"
    if result.reached and result.aborted is None:
        return "success"
    if result.aborted == "timeout":
        return "timeout"
    return "aborted"


def recoveries(result) -> int:
    """Recovery behaviours started in a run."""
    return len(result.recoveries)


def summarise(rows: list[dict]) -> dict:
    """One planner's figures over its runs (rates of runs; mean time of successful runs)."""
    n = len(rows)
    times = [r["time_s"] for r in rows if r["outcome"] == "success"]
    return {
        "worlds": len({r["world"] for r in rows}),
        **{o: sum(r["outcome"] == o for r in rows) / n for o in OUTCOMES},
        "mean_time_s": float(np.mean(times)) if times else None,
        "mean_score": float(np.mean([r["score"] for r in rows])),
        "recoveries_per_run": float(np.mean([r["recoveries"] for r in rows])),
    }


def run(args) -> int:
    from common.robot import DEFAULT_ROBOT
    from robot_agent.shield import SafetyShield
    from sacplanner.benchmarks.common import machine
    from services.goal_outcome import GoalParams
    from services.inference.registry import make_planner
    from sim.runner import ClosedLoop
    from sim.scenarios.barn import BarnFileMissing, BarnWorlds, barn_score, optimal_path_length

    started = time.monotonic()
    try:
        worlds = parse_worlds(args.worlds)
        barn = BarnWorlds(args.cylinders)
    except (ValueError, BarnFileMissing) as exc:
        print(f"sacplanner barn: {exc}", file=sys.stderr)
        return 2
    missing = [w for w in worlds if w not in barn.indices]
    if missing:
        print(f"sacplanner barn: worlds {missing} are not in {barn.path}", file=sys.stderr)
        return 2
    planners = {n: make_planner(n, args.policy) for n in args.planners.split(",")}
    v_max = DEFAULT_ROBOT.limits.v_max
    shielded = args.shield == "on"

    rows: list[dict] = []
    results = {}  # (planner, world, run) -> RunResult, for the figures
    current: dict[int, tuple] = {}  # the world being run: its scenario and t_opt
    jobs = [(w, n, i) for w in worlds for n in planners for i in range(args.runs)]
    for world_index, name, i in track(jobs, description="BARN runs"):
        if world_index not in current:
            world = barn[world_index]
            scenario = world.scenario()
            t_opt = optimal_path_length(world, scenario.map) / v_max
            current = {world_index: (scenario, t_opt)}
            if args.maps:
                world.save_map(args.maps)
        scenario, t_opt = current[world_index]
        seed = args.seed + 1000 * i + world_index
        result = ClosedLoop(
            scenario,
            planners[name],
            seed=seed,
            max_time=args.time_limit,
            shield=SafetyShield() if shielded else None,
            recoveries=GoalParams() if args.recoveries == "on" else None,
        ).run()
        what = outcome(result)
        rows.append(
            {
                "world": world_index,
                "planner": name,
                "run": i,
                "seed": seed,
                "outcome": what,
                "time_s": round(result.time, 2),
                "t_opt_s": round(t_opt, 3),
                "score": round(barn_score(what == "success", result.time, t_opt), 4),
                "distance_m": round(result.distance, 3),
                "shield_s": round(result.shield_ticks * CONTROL_PERIOD_S, 2),
                "recoveries": recoveries(result),
                **({"reason": result.goal_reason} if result.goal_reason else {}),
            }
        )
        if args.figures:
            results[(name, world_index, i)] = result

    by_planner = defaultdict(list)
    for r in rows:
        by_planner[r["planner"]].append(r)
    table = {n: summarise(by_planner[n]) for n in planners}
    _print(table, shielded)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        settings = {
            "worlds": worlds,
            "runs_per_world": args.runs,
            "shield": args.shield,
            "recoveries": args.recoveries,
            "time_limit_s": args.time_limit,
            "v_max": v_max,
            "cylinders": str(barn.path),
        }
        report = {
            "planners": table,
            "runs": rows,
            "settings": settings,
            "machine": machine(),  # its load average: the runs share the CPU with what else ran
            "wall_s": round(time.monotonic() - started, 1),
        }
        args.json.write_text(report_json(report))
    if args.figures:
        _figures(args.figures, barn, rows, results)
        print(f"figures in {args.figures}")
    if args.maps:
        print(f"map_server maps in {args.maps} (barn_world_N.yaml)")
    return 0


def report_json(report: dict) -> str:
    """The report as JSON, a line per run and the settings (a list of up to 250 worlds) on
    one line: readable, and not ten thousand lines for a full benchmark."""
    parts = []
    for key, value in report.items():
        if key == "runs":
            rows = ",\n".join(f"    {json.dumps(run)}" for run in value)
            text = f"[\n{rows}\n  ]" if value else "[]"
        elif key == "settings":
            text = json.dumps(value)
        else:
            text = json.dumps(value, indent=2).replace("\n", "\n  ")
        parts.append(f"  {json.dumps(key)}: {text}")
    return "{\n" + ",\n".join(parts) + "\n}\n"


def hardest(rows: list[dict], k: int) -> list[dict]:
    """A planner's ``k`` hardest runs: failures first, then the lowest score, then the
    longest time for the shortest path (the score saturates for a slow robot)."""
    return sorted(
        rows, key=lambda r: (r["outcome"] == "success", r["score"], -r["time_s"] / r["t_opt_s"])
    )[:k]


def _figures(directory: Path, barn, rows: list[dict], results: dict) -> None:
    directory.mkdir(parents=True, exist_ok=True)
    by_planner = defaultdict(list)
    for r in rows:
        by_planner[r["planner"]].append(r)
    for name, planner_rows in by_planner.items():
        picked = hardest(planner_rows, HARD_WORLDS_PER_PLANNER)
        panels = [(barn[r["world"]], results[(name, r["world"], r["run"])], r) for r in picked]
        _plot_panels(panels, f"BARN, {name}: its hardest worlds", directory / f"barn_{name}.png")


def _plot_panels(panels, title: str, path: Path) -> None:
    """One panel per (world, run, row): the world's cylinders, the trajectory coloured by
    speed, collisions marked, the run's outcome in the title."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    fig, axes = plt.subplots(1, len(panels), figsize=(2.6 * len(panels) + 1.2, 6.0), squeeze=False)
    norm = plt.Normalize(0.0, 0.5)
    lc = None
    for ax, (world, result, row) in zip(axes[0], panels, strict=True):
        grid = world.grid()
        extent = grid.extent
        ax.imshow(grid.occupied(), origin="lower", extent=extent, cmap="Greys", vmin=0, vmax=1.4)
        xy = np.array([(k.x, k.y) for k in result.ticks])
        v = np.array([k.v for k in result.ticks])
        if len(xy) > 1:
            segs = np.stack([xy[:-1], xy[1:]], axis=1)
            lc = LineCollection(segs, cmap="autumn_r", norm=norm, lw=2)
            lc.set_array(v[:-1])
            ax.add_collection(lc)
        ax.plot(*xy[0], "o", color="green", ms=5)
        ax.plot(*xy[-1], "*", color="black", ms=8)
        for x, y, _ in result.collisions:
            ax.plot(x, y, "X", color="red", ms=10, mec="black")
        ax.set_title(
            f"world {row['world']}: {row['outcome']}\n"
            f"{row['time_s']:.1f} s, score {row['score']:.2f}, shield {row['shield_s']:.1f} s",
            fontsize=8,
        )
        # The field and the way to the goal; the free floor around them is left out.
        xs = [*world.cylinders[:, 0], world.start[0], world.goal[0]]
        ax.set_xlim(min(xs) - 0.5, max(xs) + 0.5)
        ax.set_ylim(world.start[1] - 1.0, world.goal[1] + 1.0)
        ax.set_aspect("equal")
        ax.tick_params(labelsize=7)
    if lc is not None:
        fig.colorbar(lc, ax=axes[0].tolist(), label="linear velocity (m/s)", shrink=0.8)
    fig.suptitle(title)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def _print(table: dict, shielded: bool) -> None:
    t = Table(
        title=f"BARN worlds, closed loop ({'behind the shield' if shielded else 'no shield'})"
    )
    for col in ("planner", "worlds", *OUTCOMES, "time s", "score", "recoveries"):
        t.add_column(col, justify="right")
    for name, s in table.items():
        t.add_row(
            name,
            str(s["worlds"]),
            *(f"{s[o]:.3f}" for o in OUTCOMES),
            "-" if s["mean_time_s"] is None else f"{s['mean_time_s']:.1f}",
            f"{s['mean_score']:.3f}",
            f"{s['recoveries_per_run']:.1f}",
        )
    Console().print(t)
