"""SACPlanner: the shipped policy acting on the polar state of the local costmap."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from common.polar import StateBuilder
from services.inference.frames import FrameHistory
from services.inference.planners.base import LocalPlanner, PlannerInput, PlannerOutput
from services.inference.policy import SACPolicy

DEFAULT_POLICY = Path(__file__).resolve().parents[3] / "models" / "sacplanner-drq.pt"


class SACPlanner(LocalPlanner):
    name = "sac"

    def __init__(self, policy: SACPolicy | str | Path = DEFAULT_POLICY, device: str = "auto"):
        if not isinstance(policy, SACPolicy):
            path = Path(policy)
            if not path.exists():
                raise FileNotFoundError(f"policy checkpoint not found: {path}")
            policy = SACPolicy.load(path, device, check_card=True)  # what its card describes
        self.policy = policy
        # The policy's input is these states stacked (its network is built to their shape).
        meta = policy.meta
        self.states = StateBuilder(meta.state)
        self.history = FrameHistory(meta.frame_stack, meta.stack_period)

    def state(self, inp: PlannerInput):
        return self.states.build(inp.costmap, inp.x, inp.y, inp.yaw, *inp.waypoint)

    def plan(self, inp: PlannerInput) -> PlannerOutput:
        return self.plan_batch([inp])[0]

    def plan_batch(self, inputs: list[PlannerInput]) -> list[PlannerOutput]:
        """One forward pass for all robots' states."""
        if not inputs:
            return []
        states = [self.state(i) for i in inputs]
        stacked = [
            self.history.stack(i.robot_id, i.stamp, s.image)
            for i, s in zip(inputs, states, strict=True)
        ]
        actions = self.policy.act(np.stack(stacked))
        return [
            PlannerOutput(float(a[0]), float(a[1]), lost_sight=s.lost_sight)
            for a, s in zip(actions, states, strict=True)
        ]

    def warm_up(self, max_batch: int) -> None:
        self.policy.warm_up(max_batch)

    def forget(self, robot_id: str) -> None:
        self.history.forget(robot_id)
