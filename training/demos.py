"""Demonstrations from the project's own shortest-path planner.

The planner sees what the agent sees (the local costmap) and steers to the same
waypoint; its transitions seed the replay buffer and its successful episodes feed
behaviour cloning. As a teacher it may be given two things the deployed planner does
not have (``ExpertParams``): a side to pass obstacles on, so that its labels do not
split left and right in look-alike states (a Gaussian actor imitating both learns their
mean: straight on, into the obstacle, or standing still), and the simulator's knowledge
of where the pedestrians walk, so that it waits for them instead of walking into them.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, Field

from common.costmap import LETHAL, CostmapGrid
from services.inference.planners.base import PlannerInput
from services.inference.planners.shortest_path import ShortestPathParams, ShortestPathPlanner
from training.env import AGENT_ID, PolarNavEnv


class ExpertParams(BaseModel):
    keep_left: float = Field(0.0, ge=0, description="ShortestPathParams.keep_left of the expert.")
    predict_s: float = Field(
        0.0,
        ge=0,
        description="Seconds of the moving obstacles' walk (at their current velocity) "
        "marked lethal in the expert's costmap; 0: it sees them only where they are.",
    )
    predict_step_s: float = Field(0.1, gt=0, description="Time step of that prediction, s.")


def expert_action(
    env: PolarNavEnv, planner: ShortestPathPlanner, skip_no_path: bool = False
) -> np.ndarray | None:
    """The planner's (v, w) in the env's current state. With ``skip_no_path``, None where
    it finds no path (its stop there is not a demonstration worth imitating)."""
    out = planner.plan(_planner_input(env, env.last_costmap))
    if skip_no_path and out.info.get("status") == "no_path":
        return None
    return np.array([out.v, out.w], np.float32)


class Expert:
    """The training teacher: the shortest-path planner with ``ExpertParams``."""

    def __init__(self, env_limits, params: ExpertParams | None = None):
        self.params = params or ExpertParams()
        self.planner = ShortestPathPlanner(
            env_limits, ShortestPathParams(keep_left=self.params.keep_left)
        )

    def action(self, env: PolarNavEnv, skip_no_path: bool = False) -> np.ndarray | None:
        swept = self.predicted_costmap(env)
        if swept is None:
            return expert_action(env, self.planner, skip_no_path)
        out = self.planner.plan(_planner_input(env, swept))
        if out.info.get("status") != "no_path":
            return np.array([out.v, out.w], np.float32)
        # No way past the pedestrians' walk: wait for them, where a way exists without it.
        plain = self.planner.plan(_planner_input(env, env.last_costmap))
        if skip_no_path and plain.info.get("status") == "no_path":
            return None
        return np.zeros(2, np.float32)

    def predicted_costmap(self, env: PolarNavEnv) -> CostmapGrid | None:
        """The env's costmap with the next ``predict_s`` of every moving obstacle's walk
        marked lethal (grown by the robot's inscribed radius); None when nothing walks, or
        when the walk crosses the robot where it stands (then it keeps to the plain path,
        which takes it off the pedestrian's line, instead of waiting to be hit)."""
        p = self.params
        world = env.episode.world
        if p.predict_s <= 0 or not world.obstacles:
            return None
        cm = env.last_costmap
        robots = [(x, y) for x, y, _ in world.robots.values()]
        rx, ry, _ = world.robots.get(AGENT_ID, (env.robot.x, env.robot.y, env.robot.yaw))
        grow = env.params.costmap.inscribed_radius
        rows, cols = cm.data.shape
        cx, cy = cm.cell_to_world(np.arange(rows)[:, None], np.arange(cols)[None, :])
        swept = np.zeros(cm.data.shape, bool)
        times = np.arange(p.predict_step_s, p.predict_s + 1e-9, p.predict_step_s)
        for ob in world.obstacles:
            vx, vy = ob.velocity(robots)
            if vx == 0.0 and vy == 0.0:
                continue
            reach = ob.radius + grow
            for t in times:
                px, py = ob.x + vx * t, ob.y + vy * t
                swept |= (cx - px) ** 2 + (cy - py) ** 2 <= reach * reach
        # Where the walk already covers the robot, it may still move off it.
        swept &= (cx - rx) ** 2 + (cy - ry) ** 2 > (2 * grow) ** 2
        if not swept.any():
            return None
        data = cm.data.copy()
        data[swept] = LETHAL
        return CostmapGrid(data, cm.resolution, cm.origin_x, cm.origin_y)


def _planner_input(env: PolarNavEnv, costmap: CostmapGrid) -> PlannerInput:
    r = env.robot
    return PlannerInput(costmap, r.x, r.y, r.yaw, r.v, r.w, env.episode.waypoint)
