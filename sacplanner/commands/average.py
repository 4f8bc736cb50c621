"""``sacplanner average``: one policy whose weights are the mean of one run's checkpoints."""

from __future__ import annotations

from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser("average", help="average the weights of policies from one run's checkpoints")
    p.add_argument("policies", type=Path, nargs="+", help="policy checkpoints of one run")
    p.add_argument("--out", type=Path, required=True, help="the averaged policy (.pt)")
    p.set_defaults(func=run)


def run(args) -> int:
    from training.average import average_policies
    from training.train import atomic_save

    try:
        averaged = average_policies(args.policies)
    except ValueError as exc:
        print(f"sacplanner average: {exc}")
        return 2
    atomic_save(averaged.blob(), args.out)
    sources = ", ".join(str(s.episodes) for s in averaged.record.averaged_from)
    print(f"{args.out}: mean of {len(args.policies)} policies (at episodes {sources})")
    return 0
