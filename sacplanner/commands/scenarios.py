"""``sacplanner scenarios``: the paper's test cases C1-C4 in closed loop for each planner."""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.progress import track
from rich.table import Table

from common.robot import CONTROL_PERIOD_S


def register(sub) -> None:
    p = sub.add_parser("scenarios", help="run C1-C4 in closed loop (paper's Table IV)")
    p.add_argument("--planners", default="dwa,sp,sac")
    p.add_argument("--cases", default="c1,c2,c3,c4")
    p.add_argument("--runs", type=int, default=10)
    p.add_argument("--policy", type=Path, default=None, help="SAC checkpoint (default shipped)")
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--figures", type=Path, default=None, help="directory for the figures")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--shield",
        choices=("off", "on", "both"),
        default="off",
        help="the robot agent's safety shield between planner and drive: off (the paper's "
        "experiment: the planner alone), on, or both (rows NAME and NAME+shield)",
    )
    p.add_argument(
        "--recoveries",
        choices=("off", "on", "both"),
        default="off",
        help="the edge's progress checking and recovery behaviours, as deployed "
        "(services.goal_outcome; a goal they abort ends its run as aborted): off, on, or both "
        "(rows NAME and NAME+rec)",
    )
    p.set_defaults(func=run)


def summarise(results) -> dict:
    ms = [r.metrics(CONTROL_PERIOD_S) for r in results]
    done = [m for m in ms if m["aborted"] is None]  # as the paper: means over non-aborted runs
    mean = lambda k, rows: float(np.mean([m[k] for m in rows])) if rows else None  # noqa: E731
    return {
        "runs": len(ms),
        "aborted": sum(m["aborted"] is not None for m in ms),
        "time": mean("time", done),
        "distance": mean("distance", done),
        "speed": mean("speed", done),
        "collision_rate": mean("collided", ms),
        "collisions": sum(m["collisions"] for m in ms),
        "rms_jerk": mean("rms_jerk", done),
        "mean_abs_dw": mean("mean_abs_dw", done),
        "reversing_s": mean("reversing_s", done),
        "spl": mean("spl", ms),
        "shield_s": mean("shield_s", ms),
        "recoveries_per_run": float(np.mean([len(r.recoveries) for r in results])) if ms else 0.0,
        "goal_aborted": [r.goal_reason for r in results if r.aborted == "goal_aborted"],
    }


def run(args) -> int:
    from robot_agent.shield import SafetyShield
    from services.goal_outcome import GoalParams
    from services.inference.registry import make_planner
    from sim.figures import plot_time_series, plot_trajectories
    from sim.runner import ClosedLoop
    from sim.scenarios.unix_maze import make_scenario

    made = {n: make_planner(n, args.policy) for n in args.planners.split(",")}
    switch = {"off": [False], "on": [True], "both": [False, True]}
    # Row name -> (planner, shielded, recovering)
    planners = {
        n + ("+shield" if shielded else "") + ("+rec" if recovering else ""): (
            planner,
            shielded,
            recovering,
        )
        for n, planner in made.items()
        for shielded in switch[args.shield]
        for recovering in switch[args.recoveries]
    }
    cases = args.cases.split(",")
    jobs = [(c, n, i) for c in cases for n in planners for i in range(args.runs)]
    results = defaultdict(list)
    for case, name, i in track(jobs, description="closed-loop runs"):
        swap = case in ("c1", "c2") and i % 2 == 1  # the paper swaps start/goal for half
        planner, shielded, recovering = planners[name]
        loop = ClosedLoop(
            make_scenario(case, swap=swap),
            planner,
            seed=args.seed + i,
            shield=SafetyShield() if shielded else None,
            recoveries=GoalParams() if recovering else None,
        )
        results[(case, name)].append(loop.run())
    table = {c: {n: summarise(results[(c, n)]) for n in planners} for c in cases}
    _print(table)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"runs_per_case": args.runs, "table": table}, indent=2))
    if args.figures:
        args.figures.mkdir(parents=True, exist_ok=True)
        for (case, name), rs in results.items():
            plot_trajectories(
                make_scenario(case).map,
                rs,
                f"{case.upper()} {name.upper()}",
                args.figures / f"{case}_{name.replace('+', '_')}.png",
            )
        if "c3" in cases:
            series = {n: results[("c3", n)][0] for n in planners if n in ("dwa", "sac")}
            if series:
                plot_time_series(series, args.figures / "c3_time_series.png")
        print(f"figures in {args.figures}")
    return 0


def _print(table: dict) -> None:
    t = Table(title="closed loop, UNIX maze (means over non-aborted runs)")
    for col in (
        "case",
        "planner",
        "runs",
        "aborted",
        "time s",
        "dist m",
        "speed m/s",
        "collision",
        "jerk",
        "|dw|",
        "reverse s",
        "SPL",
        "shield s",
        "recov",
    ):
        t.add_column(col, justify="right")
    f = lambda v, d=2: "-" if v is None else f"{v:.{d}f}"  # noqa: E731
    for case, rows in table.items():
        for name, s in rows.items():
            t.add_row(
                case,
                name,
                str(s["runs"]),
                str(s["aborted"]),
                f(s["time"], 1),
                f(s["distance"]),
                f(s["speed"]),
                f(s["collision_rate"]),
                f(s["rms_jerk"]),
                f(s["mean_abs_dw"]),
                f(s["reversing_s"], 1),
                f(s["spl"]),
                f(s["shield_s"], 1),
                f(s["recoveries_per_run"], 1),
            )
    Console().print(t)
