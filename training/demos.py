"""Demonstrations from the project's own shortest-path planner.

The planner sees what the agent sees (the local costmap) and steers to the same
waypoint; its transitions seed the replay buffer and its successful episodes feed
behaviour cloning.
"""

from __future__ import annotations

import numpy as np

from services.inference.planners.base import PlannerInput
from services.inference.planners.shortest_path import ShortestPathPlanner
from training.env import PolarNavEnv


def expert_action(
    env: PolarNavEnv, planner: ShortestPathPlanner, skip_no_path: bool = False
) -> np.ndarray | None:
    """The planner's (v, w) in the env's current state. With ``skip_no_path``, None where
    it finds no path (its stop there is not a demonstration worth imitating)."""
    r = env.robot
    out = planner.plan(
        PlannerInput(env.last_costmap, r.x, r.y, r.yaw, r.v, r.w, env.episode.waypoint)
    )
    if skip_no_path and out.info.get("status") == "no_path":
        return None
    return np.array([out.v, out.w], np.float32)
