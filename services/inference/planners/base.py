"""The one interface every local planner implements (SAC, DWA, shortest path)."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np

from common.costmap import CostmapGrid


@dataclass
class PlannerInput:
    """What a local planner sees at one control tick (map frame, SI units)."""

    costmap: CostmapGrid
    x: float
    y: float
    yaw: float
    v: float
    w: float
    waypoint: tuple[float, float]
    path: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.float32))
    goal: tuple[float, float] | None = None
    robot_id: str = ""
    stamp: float | None = None
    """Robot-clock time of the scan behind ``costmap`` (None: unknown)."""


@dataclass
class PlannerOutput:
    v: float
    w: float
    lost_sight: bool = False
    info: dict = field(default_factory=dict)


class LocalPlanner(ABC):
    name: str = "planner"

    @abstractmethod
    def plan(self, inp: PlannerInput) -> PlannerOutput:
        """One velocity command for one robot."""

    def plan_batch(self, inputs: list[PlannerInput]) -> list[PlannerOutput]:
        """Commands for many robots; planners that gain from batching override this."""
        return [self.plan(i) for i in inputs]

    def warm_up(self, max_batch: int) -> None:  # noqa: B027 - optional hook
        """Pay the one-time costs of batches of up to ``max_batch`` before serving (the SAC
        policy builds kernels per batch size), so no robot's tick pays them."""

    def forget(self, robot_id: str) -> None:  # noqa: B027 - optional hook, most planners are stateless
        """Forget one robot's history (the robot is gone)."""
