"""SACPlanner: the shipped policy acting on the polar state of the local costmap."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from common.polar import StateBuilder, StateParams
from services.inference.frames import FrameHistory
from services.inference.planners.base import LocalPlanner, PlannerInput, PlannerOutput
from services.inference.policy import SACPolicy, stacking

DEFAULT_POLICY = Path(__file__).resolve().parents[3] / "models" / "sacplanner-drq.pt"


class SACPlanner(LocalPlanner):
    name = "sac"

    def __init__(self, policy: SACPolicy | str | Path = DEFAULT_POLICY, device: str = "auto"):
        if not isinstance(policy, SACPolicy):
            path = Path(policy)
            if not path.exists():
                raise FileNotFoundError(f"policy checkpoint not found: {path}")
            policy = SACPolicy.load(path, device)
        self.policy = policy
        state = policy.meta.get("state", {})
        self.states = StateBuilder(StateParams(**state) if state else StateParams())
        frames, period = stacking(policy.meta)
        self.history = FrameHistory(frames, period)
        c, h, w = self.states.shape
        if (c * frames, h, w) != policy.obs_shape:
            raise ValueError(
                f"policy expects {policy.obs_shape}, state is {frames} x {self.states.shape}"
            )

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

    def forget(self, robot_id: str) -> None:
        self.history.forget(robot_id)
