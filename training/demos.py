"""Demonstrations from the project's own shortest-path planner.

The planner sees what the agent sees (the local costmap) and steers to the same
waypoint; its transitions seed the replay buffer and its successful episodes feed
behaviour cloning. As a teacher it may be given two things the deployed planner does
not have (``ExpertParams``): a side to pass obstacles on, so that its labels do not
split left and right in look-alike states (a Gaussian actor imitating both learns their
mean: straight on, into the obstacle, or standing still), and the simulator's knowledge
of where the pedestrians walk, so that it lets them pass instead of walking into them.
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import BaseModel, Field

from common.costmap import CostmapGrid
from services.inference.planners.base import PlannerInput
from services.inference.planners.shortest_path import ShortestPathParams, ShortestPathPlanner
from sim.kinematics import step
from training.env import PolarNavEnv


class ExpertParams(BaseModel):
    keep_left: float = Field(0.0, ge=0, description="ShortestPathParams.keep_left of the expert.")
    predict_s: float = Field(
        0.0,
        ge=0,
        description="Seconds of the moving obstacles' walk (at their current velocity) the "
        "expert foresees; it waits while its path crosses that walk (0: it does not).",
    )
    predict_step_s: float = Field(0.1, gt=0, description="Time step of that prediction, s.")
    yield_distance: float = Field(
        1.5, gt=0, description="Length of its own path checked against the walks, m."
    )
    escape: bool = Field(
        False,
        description="Where a walk comes over the robot and the plan would meet it, take "
        "whichever of plan, standing and slowly backing off keeps farthest from it "
        "(False: drive on as planned).",
    )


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
        out = self.planner.plan(_planner_input(env, env.last_costmap))
        if skip_no_path and out.info.get("status") == "no_path":
            return None
        walks = self.walks(env)
        if "path" in out.info and self.must_yield(env, out.info["path"], walks):
            return np.zeros(2, np.float32)
        planned = np.array([out.v, out.w], np.float32)
        if self.params.escape and self.walk_over_robot(env, walks):
            return self.escape(env, planned, walks)
        return planned

    def walks(self, env: PolarNavEnv) -> list[tuple[np.ndarray, float]]:
        """Each moving obstacle's next ``predict_s`` of positions (T, 2) at its current
        velocity, and the centre distance at which the robot would touch it."""
        p, world = self.params, env.episode.world
        if p.predict_s <= 0:
            return []
        robots = [(x, y) for x, y, _ in world.robots.values()]
        times = np.arange(0.0, p.predict_s + 1e-9, p.predict_step_s)[:, None]
        out = []
        for ob in world.obstacles:
            vx, vy = ob.velocity(robots)
            if vx or vy:
                pos = np.array([ob.x, ob.y]) + times * np.array([vx, vy])
                out.append((pos, ob.radius + env.params.costmap.circumscribed_radius))
        return out

    def walk_over_robot(self, env: PolarNavEnv, walks: list) -> bool:
        """Does a pedestrian's coming walk pass over the robot where it stands?"""
        here = np.array([[env.robot.x, env.robot.y]])
        return any(_closest(here, pos) < reach for pos, reach in walks)

    def escape(self, env: PolarNavEnv, planned: np.ndarray, walks: list) -> np.ndarray:
        """The plan where its rollout keeps clear of every walk; else whichever of the
        plan, standing and backing off at half the reverse limit keeps farthest from the
        walks at the same instants (rollouts held for ``predict_s`` on the env's drive
        model, off the static obstacles). Measured: backing off at full reverse speed or
        turning away lost sight of the waypoint in 7 of 300 episodes (docs/results.md)."""
        best = (self._clearance(env, planned, walks), planned)
        if best[0] > 0:
            return planned  # the plan keeps clear of the walk on its own
        lim = env.params.limits
        for other in (np.zeros(2, np.float32), np.array([lim.v_min / 2, 0.0], np.float32)):
            clearance = self._clearance(env, other, walks)
            if clearance > best[0]:  # a tie keeps the plan
                best = (clearance, other)
        return best[1]

    def _clearance(self, env: PolarNavEnv, command: np.ndarray, walks: list) -> float:
        """The least margin (m) between the robot holding ``command`` and the walks, at the
        walks' instants; -inf where the rollout meets a static obstacle."""
        p, world = self.params, env.episode.world
        state, least = env.robot, math.inf
        for k in range(1, len(walks[0][0])):
            state = step(
                state,
                float(command[0]),
                float(command[1]),
                p.predict_step_s,
                env.params.limits,
                substeps=1,
            )[-1]
            if world.collides(state.x, state.y, state.yaw, discs=False):
                return -math.inf
            for pos, reach in walks:
                least = min(least, math.hypot(pos[k, 0] - state.x, pos[k, 1] - state.y) - reach)
        return least

    def must_yield(self, env: PolarNavEnv, path: np.ndarray, walks: list | None = None) -> bool:
        """Does the first ``yield_distance`` of ``path`` cross a pedestrian's coming walk
        (``walks``: as ``walks(env)`` gives them, computed here if not given)? Not when the
        walk comes over the robot where it stands: waiting there may be being hit (with
        ``escape``, the teacher stands there only where that keeps farther from it)."""
        walks = self.walks(env) if walks is None else walks
        if not walks:
            return False
        if self.walk_over_robot(env, walks):
            return False
        steps = np.hypot(*np.diff(path, axis=0).T)
        ahead = path[1:][np.cumsum(steps) <= self.params.yield_distance]
        return len(ahead) > 0 and any(_closest(ahead, pos) < reach for pos, reach in walks)


def _closest(points: np.ndarray, positions: np.ndarray) -> float:
    d = points[:, None, :] - positions[None, :, :]
    return float(np.sqrt((d * d).sum(-1)).min())


def _planner_input(env: PolarNavEnv, costmap: CostmapGrid) -> PlannerInput:
    r = env.robot
    return PlannerInput(costmap, r.x, r.y, r.yaw, r.v, r.w, env.episode.waypoint)
