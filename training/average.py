"""A uniform weight average of the served policies of one run's checkpoints.

The served EMA averages the actor over about 1,000 updates; policies a few
thousand updates apart still differ by a point of success here and there on the
same 1,000 episodes. Averaging checkpoints of one run (they share one basin, so
the mean of their weights is a policy too) smooths that out further.
Only policies of the same run may be averaged: the weights of two runs are not
aligned unit for unit, and their mean is no policy at all.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch

from services.inference.policy import stacking

# What must be equal for two checkpoints to count as the same run's (the
# stacked states are compared through `stacking`, which fills in the defaults).
SAME_RUN_META = ("seed", "algo", "obs", "state")


def average_policies(paths: Sequence[Path]) -> dict:
    """The policy blob whose weights are the mean of `paths`' (meta of the newest one)."""
    if len(paths) < 2:
        raise ValueError("averaging needs at least two policies")
    blobs = [torch.load(Path(p), map_location="cpu", weights_only=False) for p in paths]
    first = blobs[0]
    for path, blob in zip(paths[1:], blobs[1:], strict=True):
        if blob["network_config"] != first["network_config"]:
            raise ValueError(f"{path}: another network than {paths[0]}")
        for key in SAME_RUN_META:
            if blob["meta"].get(key) != first["meta"].get(key):
                raise ValueError(f"{path}: another run than {paths[0]} (meta {key!r} differs)")
        if stacking(blob["meta"]) != stacking(first["meta"]):
            raise ValueError(f"{path}: another run than {paths[0]} (states stacked otherwise)")
        if blob["policy"].keys() != first["policy"].keys():
            raise ValueError(f"{path}: other parameters than {paths[0]}")
    weights = {}
    for name, tensor in first["policy"].items():
        stack = [b["policy"][name] for b in blobs]
        if tensor.is_floating_point():
            weights[name] = (sum(t.double() for t in stack) / len(stack)).to(tensor.dtype)
        elif all(torch.equal(t, tensor) for t in stack):
            weights[name] = tensor  # counters and the like: equal, or no average exists
        else:
            raise ValueError(f"{name}: integer buffers differ, cannot average")
    newest = max(blobs, key=lambda b: b["meta"].get("updates", 0))
    meta = dict(newest["meta"])
    meta["averaged_from"] = [
        {"path": str(p), **{k: b["meta"].get(k) for k in ("episodes", "updates", "wall_s")}}
        for p, b in zip(paths, blobs, strict=True)
    ]
    return {"policy": weights, "network_config": first["network_config"], "meta": meta}
