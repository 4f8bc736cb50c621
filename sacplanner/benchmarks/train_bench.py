"""Training throughput: gradient updates/s per preset and algorithm, fp32 against bf16,
and env steps/s of the lock-step environments, all in one process."""

from __future__ import annotations

DESCRIPTION = "SAC/RAD/DrQ updates/s per preset, fp32 vs bf16 (+ channels-last), env steps/s"


def add_arguments(parser) -> None:
    parser.add_argument("--updates", type=int, default=20, help="timed updates per variant")
    parser.add_argument("--presets", default="edge-cpu,paper")
    parser.add_argument("--algos", default="drq,rad,sac")
    parser.add_argument("--threads", type=int, default=2, help="torch threads (the machine's)")


def _batch(shape, b, torch):
    g = torch.Generator().manual_seed(0)
    return {
        "obs": torch.randint(0, 256, (b, *shape), dtype=torch.uint8, generator=g),
        "next_obs": torch.randint(0, 256, (b, *shape), dtype=torch.uint8, generator=g),
        "action": torch.rand(b, 2, generator=g) * 0.4 - 0.2,
        "reward": torch.randn(b, generator=g),
        "not_done": torch.ones(b),
        "discount": torch.full((b,), 0.99),
    }


def run(args) -> dict:
    import time
    from dataclasses import replace

    import numpy as np
    import torch

    from common.host import cpu_flags
    from training.agent import SACAgent
    from training.env import PolarNavEnv
    from training.presets import preset

    torch.set_num_threads(args.threads)
    figures: dict = {
        "torch_threads": args.threads,
        "amx_bf16": "amx_bf16" in cpu_flags(),
    }
    for name in args.presets.split(","):
        cfg = preset(name)
        batch = _batch(cfg.agent.network.obs_shape, cfg.batch_size, torch)
        half = cfg.batch_size // 2
        demo_batch = {"obs": batch["obs"][:half], "action": batch["action"][:half]}
        n = args.updates if name != "paper" else max(3, args.updates // 5)
        for algo in args.algos.split(","):
            variants = {
                "fp32": {"bf16": False, "channels_last": False},
                "bf16": {"bf16": True, "channels_last": False},
                "bf16_cl": {"bf16": True, "channels_last": True},
            }
            if algo != "drq":
                variants = {
                    "fp32": {"bf16": False, "channels_last": False},
                    "bf16": {"bf16": True, "channels_last": False},
                }
            base = None
            for tag, extra in variants.items():
                # An update as training makes it once past the critic's warm-up: the actor
                # every second one, with the BC terms on half a batch of demonstrations
                # where the preset has them.
                agent = SACAgent(replace(cfg.agent, algo=algo, critic_warmup_updates=0, **extra))
                demo = demo_batch if agent.bc_active() else None
                for _ in range(2):
                    agent.update(batch, demo)
                t0 = time.perf_counter()
                for _ in range(n):
                    agent.update(batch, demo)
                ups = n / (time.perf_counter() - t0)
                figures[f"{name}_{algo}_{tag}_updates_per_s"] = round(ups, 2)
                if base is None:
                    base = ups
                else:
                    figures[f"{name}_{algo}_{tag}_vs_fp32"] = round(ups / base, 3)
        envs = [PolarNavEnv(cfg.env) for _ in range(cfg.num_envs)]
        for i, e in enumerate(envs):
            e.reset(seed=i)
        rng = np.random.default_rng(0)
        steps, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < 3.0:
            for e in envs:
                _, _, term, trunc, _ = e.step(rng.uniform(e.action_space.low, e.action_space.high))
                steps += 1
                if term or trunc:
                    e.reset()
        figures[f"{name}_env_steps_per_s"] = round(steps / (time.perf_counter() - t0), 1)
    return figures
