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

from training.record import AveragedSource, RecordedPolicy, read_recorded_policy

# What must be equal in two policies' records for them to be one run's (their states and
# stacking are compared too, in their PolicyMeta).
SAME_RUN_RECORD = ("seed", "algo")


def average_policies(paths: Sequence[Path]) -> RecordedPolicy:
    """The policy whose weights are the mean of ``paths``' (the record of the newest one,
    with the policies it averages)."""
    if len(paths) < 2:
        raise ValueError("averaging needs at least two policies")
    policies = [read_recorded_policy(p) for p in paths]
    first = policies[0]
    for path, policy in zip(paths[1:], policies[1:], strict=True):
        _check_same_run(path, policy, paths[0], first)
    weights = {}
    for name, tensor in first.weights.items():
        stack = [p.weights[name] for p in policies]
        if tensor.is_floating_point():
            weights[name] = (sum(t.double() for t in stack) / len(stack)).to(tensor.dtype)
        elif all(torch.equal(t, tensor) for t in stack):
            weights[name] = tensor  # counters and the like: equal, or no average exists
        else:
            raise ValueError(f"{name}: integer buffers differ, cannot average")
    newest = max(policies, key=lambda p: p.record.updates)
    sources = [
        AveragedSource(
            path=str(path),
            episodes=p.record.episodes,
            updates=p.record.updates,
            wall_s=p.record.wall_s,
        )
        for path, p in zip(paths, policies, strict=True)
    ]
    record = newest.record.model_copy(update={"averaged_from": sources})
    return RecordedPolicy(weights, first.meta, record)


def _check_same_run(path: Path, policy: RecordedPolicy, first_path: Path, first: RecordedPolicy):
    a, b = policy.meta, first.meta
    if (a.network, a.action_low, a.action_high) != (b.network, b.action_low, b.action_high):
        raise ValueError(f"{path}: another network than {first_path}")
    for key in SAME_RUN_RECORD:
        if getattr(policy.record, key) != getattr(first.record, key):
            raise ValueError(f"{path}: another run than {first_path} (record {key!r} differs)")
    if a.state != b.state:
        raise ValueError(f"{path}: another run than {first_path} (its state differs)")
    if (a.frame_stack, a.stack_period) != (b.frame_stack, b.stack_period):
        raise ValueError(f"{path}: another run than {first_path} (states stacked otherwise)")
    if policy.weights.keys() != first.weights.keys():
        raise ValueError(f"{path}: other parameters than {first_path}")
