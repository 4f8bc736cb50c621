"""Inference latency of the shipped policy at batch 1, 8 and 64, and states/s: as served
(SACPolicy.act, the ONNX Runtime session) and, in the same process, the PyTorch modules
it was exported from."""

from __future__ import annotations

DESCRIPTION = (
    "SACPolicy.act latency at batch 1, 8 and 64, states/s, against the PyTorch modules "
    "(the shipped model)"
)


def add_arguments(parser) -> None:
    parser.add_argument("--policy", default=None, help="checkpoint (default: shipped model)")
    parser.add_argument("--calls", type=int, default=300)
    parser.add_argument("--threads", type=int, default=1)


def run(args) -> dict:
    import numpy as np
    import torch

    from sacplanner.benchmarks.common import summary, time_calls
    from services.inference.planners.sac import DEFAULT_POLICY
    from services.inference.policy import SACPolicy

    torch.set_num_threads(args.threads)
    policy = SACPolicy.load(args.policy or DEFAULT_POLICY, "cpu")
    rng = np.random.default_rng(0)
    figures: dict = {
        "torch_threads": args.threads,
        "obs_shape": "x".join(map(str, policy.obs_shape)),
    }
    for b in (1, 8, 64):
        states = rng.integers(0, 256, (b, *policy.obs_shape), dtype=np.uint8)
        t = time_calls(lambda i, s=states: policy.act(s), args.calls)
        figures |= summary(f"batch{b}", t)
        figures[f"batch{b}_states_per_s"] = round(b / float(np.median(t)), 1)
        x = torch.as_tensor(states)
        with torch.no_grad():
            t_modules = time_calls(lambda i, x=x: policy.network(x), args.calls)
        figures[f"modules_batch{b}_ms_median"] = round(1000 * float(np.median(t_modules)), 3)
        figures[f"batch{b}_modules_vs_served"] = round(
            float(np.median(t_modules)) / float(np.median(t)), 2
        )
    figures["batch64_vs_64x_batch1"] = round(
        64 * figures["batch1_ms_median"] / figures["batch64_ms_median"], 2
    )
    return figures
