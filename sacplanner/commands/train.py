"""``sacplanner train``: train a SAC / RAD / DrQ agent on the polar navigation env."""

from __future__ import annotations

import logging
import time
from dataclasses import replace
from pathlib import Path

from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

log = logging.getLogger("sacplanner.train")


def register(sub) -> None:
    p = sub.add_parser("train", help="train a policy (progress bar, CSV, checkpoints)")
    p.add_argument("--algo", choices=["drq", "rad", "sac"], default="drq")
    p.add_argument("--preset", default="edge-cpu", help="edge-cpu | edge-cpu-pure | paper | smoke")
    p.add_argument(
        "--obs", default="polar", choices=["polar", "cart_rotated", "cart_arrow", "cart_channel"]
    )
    p.add_argument("--episodes", type=int, default=None, help="episode budget (preset's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, required=True, help="run directory")
    p.add_argument("--resume", action="store_true", help="continue from the last checkpoint")
    p.add_argument("--device", default="auto", help="auto | cpu | cuda")
    p.add_argument("--family", default=None, help="train on one scenario family only")
    p.add_argument("--checkpoint-every", type=float, default=None, help="seconds")
    p.set_defaults(func=run)


def build_config(args):
    from training.presets import preset, with_network_input

    cfg = preset(args.preset)
    agent = replace(cfg.agent, algo=args.algo)
    env = cfg.env.model_copy(update={"obs": args.obs, "family": args.family})
    cfg = replace(cfg, agent=agent, env=env)
    if args.episodes is not None:
        cfg = replace(cfg, episodes=args.episodes)
    if args.checkpoint_every is not None:
        cfg = replace(cfg, checkpoint_every_s=args.checkpoint_every)
    return with_network_input(cfg)  # the observation chosen here (--obs) sets the input


def run(args) -> int:
    from services.inference.policy import pick_device
    from training.train import Trainer

    cfg = build_config(args)
    device = str(pick_device(args.device))
    with Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        TextColumn("{task.completed}/{task.total} ep"),
        TextColumn("{task.fields[stats]}"),
        TimeElapsedColumn(),
    ) as bar:
        task = bar.add_task("train", total=cfg.episodes, stats="")
        last = [0.0, time.monotonic()]

        def progress(tr) -> None:
            now = time.monotonic()
            if now - last[0] < 1.0:
                return
            last[0] = now
            if now - last[1] >= 60.0:  # a plain log line too, for runs in the background
                last[1] = now
                log.info(
                    "%s episode %d success100=%.3f updates=%d %.1f upd/s alpha=%.4f",
                    tr.phase,
                    tr.episodes,
                    tr.success_rate(),
                    tr.agent.updates,
                    tr._ups,
                    tr.agent.alpha.item(),
                )
            bar.update(
                task,
                completed=tr.episodes,
                description=tr.phase,
                stats=f"success100={tr.success_rate():.2f} upd={tr.agent.updates} "
                f"{tr._ups:.1f} upd/s alpha={tr.agent.alpha.item():.3f}",
            )

        trainer = Trainer(cfg, args.out, args.seed, device, progress)
        summary = trainer.run(resume=args.resume)
        bar.update(task, completed=trainer.episodes)
    print(
        f"done: {summary['episodes']} episodes, {summary['updates']} updates, "
        f"success (last 100) {summary['success_100']:.3f}; policy: {args.out / 'policy.pt'}"
    )
    return 0
