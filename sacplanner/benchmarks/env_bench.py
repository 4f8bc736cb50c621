"""The training environment on one core: steps per second under random actions, and the
cost of a reset (drawing and planning a new episode) measured apart."""

from __future__ import annotations

DESCRIPTION = "PolarNavEnv: steps/s with random actions (one core), reset cost apart"


def add_arguments(parser) -> None:
    parser.add_argument("--steps", type=int, default=3000, help="timed steps")
    parser.add_argument("--resets", type=int, default=30, help="timed resets")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--obs", default="polar", help="observation kind")


def run(args) -> dict:
    import time

    import numpy as np

    from sacplanner.benchmarks.common import summary
    from training.env import PolarNavEnv

    env = PolarNavEnv(obs=args.obs)
    env.action_space.seed(args.seed)
    clock = time.perf_counter
    resets = np.empty(args.resets)
    for i in range(args.resets):
        t0 = clock()
        env.reset(seed=args.seed if i == 0 else None)
        resets[i] = clock() - t0
    env.reset(seed=args.seed + 1)
    steps = np.empty(args.steps)
    episodes = 0
    outcomes: dict[str, int] = {}
    for i in range(args.steps):
        action = env.action_space.sample()
        t0 = clock()
        _, _, terminated, truncated, info = env.step(action)
        steps[i] = clock() - t0
        if terminated or truncated:  # resets are timed above, not here
            outcomes[info["outcome"]] = outcomes.get(info["outcome"], 0) + 1
            episodes += 1
            env.reset()
    figures = {
        "steps_per_s": round(float(args.steps / steps.sum()), 1),
        **summary("step", steps),
        **summary("reset", resets),
        "episodes_ended": episodes,
        "outcomes": ",".join(f"{k}:{v}" for k, v in sorted(outcomes.items())),
    }
    return figures
