"""``sacplanner eval``: held-out success/collision/timeout/lost-sight rates of a policy."""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

from rich.console import Console
from rich.progress import Progress
from rich.table import Table


def register(sub) -> None:
    p = sub.add_parser("eval", help="evaluate a policy on held-out episodes")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--policy", type=Path, help="policy checkpoint (.pt)")
    src.add_argument(
        "--planner",
        choices=["sp", "dwa", "teacher"],
        help="evaluate a baseline planner, or the training teacher (the shortest-path "
        "planner with the edge-cpu preset's teacher options, or those given below)",
    )
    p.add_argument("--keep-left", type=float, default=None, help="teacher: keep_left")
    p.add_argument("--predict-s", type=float, default=None, help="teacher: predict_s")
    p.add_argument(
        "--escape",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="teacher: escape (where a pedestrian's walk comes over the robot)",
    )
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0, help="seed of the eval split")
    p.add_argument("--family", default=None, help="one scenario family only")
    p.add_argument("--envs", type=int, default=8, help="environments in lock-step")
    p.add_argument("--json", type=Path, default=None, help="write the report here")
    p.add_argument(
        "--shield",
        action="store_true",
        help="behind the robot agent's safety shield, as deployed (not the policy's own score)",
    )
    p.add_argument(
        "--recoveries",
        action="store_true",
        help="with --shield: also the edge's progress checking and recovery behaviours, as "
        "deployed (training.recovering)",
    )
    p.add_argument("--device", default="auto")
    p.set_defaults(func=run)


def _actor(args):
    from training.evaluate import env_params_for, planner_actor, policy_actor, teacher_actor

    if args.policy is not None:
        from services.inference.policy import SACPolicy

        policy = SACPolicy.load(args.policy, args.device)
        return policy_actor(policy), env_params_for(policy.meta), str(args.policy)
    if args.planner == "teacher":
        return (
            teacher_actor(args.keep_left, args.predict_s, args.escape),
            env_params_for(None),
            "teacher",
        )
    from services.inference.registry import make_planner

    return planner_actor(make_planner(args.planner)), env_params_for(None), args.planner


def print_report(rep: dict, title: str) -> None:
    table = Table(title=title)
    for col in ("family", "episodes", "success", "collision", "timeout", "lost sight"):
        table.add_column(col, justify="right")
    rows = [("all", rep["overall"])] + list(rep["per_family"].items())
    for name, r in rows:
        cells = [
            f"{100 * r[k]['rate']:.1f}% [{100 * r[k]['ci95'][0]:.1f}, {100 * r[k]['ci95'][1]:.1f}]"
            for k in ("goal", "collision", "timeout", "lost_sight")
        ]
        table.add_row(name, str(r["episodes"]), *cells)
    Console().print(table)
    print(f"mean return {rep['mean_return']:.2f}, mean steps {rep['mean_steps']:.1f}")
    standoffs, timeouts = rep["standoffs"]["count"], rep["overall"]["timeout"]["count"]
    print(
        f"stand-offs (timeouts where the robot stood its last 10 s): {standoffs} of "
        f"{timeouts} timeouts, {100 * rep['standoffs']['rate']:.2f}% of episodes"
    )


def run(args) -> int:
    from services.inference.checkpoint import PolicyFileError
    from training.evaluate import report, run_episodes, shielded_actor

    try:
        act, params, name = _actor(args)
    except (PolicyFileError, FileNotFoundError) as err:
        print(f"sacplanner eval: {err}", file=sys.stderr)
        return 2
    if args.recoveries and not args.shield:
        print("sacplanner eval: --recoveries needs --shield (as deployed)", file=sys.stderr)
        return 2
    if args.recoveries:
        from training.recovering import recovering_actor

        act, name = recovering_actor(act), f"{name} + shield + recoveries"
    elif args.shield:
        act, name = shielded_actor(act), f"{name} + shield"
    with Progress(transient=True) as bar:
        task = bar.add_task("eval", total=args.episodes)
        results = run_episodes(
            act,
            args.episodes,
            args.seed,
            params,
            args.envs,
            args.family,
            lambda n: bar.update(task, completed=n),
        )
    rep = report(results, args.seed) | {
        "policy": name,
        "shield": args.shield,
        "recoveries": args.recoveries,
    }
    if args.policy is not None:
        # Names the weights evaluated, so a report left beside a replaced model is caught.
        rep["policy_sha256"] = hashlib.sha256(args.policy.read_bytes()).hexdigest()
    print_report(rep, f"{name}: {args.episodes} held-out episodes (eval split, seed {args.seed})")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(rep | {"episodes_detail": results}, indent=1))
    return 0
