"""The Shortest Path (SP) local planner of the paper: every tick, a shortest path on the
local costmap to the selected waypoint; its next segment becomes (v, w).

Drives in straight segments: turns in place when the next segment is far off the
heading, otherwise drives while steering towards a look-ahead point on the path.
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import BaseModel, Field

from common.costmap import INSCRIBED, CostmapGrid
from common.geometry import distance_and_bearing
from common.gridpath import NEUTRAL_COST, navfn_costs, shortest_path
from common.robot import DriveLimits
from services.inference.planners.base import LocalPlanner, PlannerInput, PlannerOutput


class ShortestPathParams(BaseModel):
    lookahead: float = Field(0.5, gt=0, description="Look-ahead distance along the path, m.")
    turn_in_place: float = Field(0.6, gt=0, description="Heading error that stops and turns, rad.")
    k_heading: float = Field(2.0, gt=0, description="Yaw-rate gain on the heading error, 1/s.")
    k_distance: float = Field(1.0, gt=0, description="Speed gain near the waypoint, 1/s.")
    goal_search_radius: float = Field(0.6, ge=0, description="Nearest free cell search, m.")
    keep_left: float = Field(
        0.0,
        ge=0,
        description="Extra cost, as a fraction of a free cell's, of the cells right of the "
        "line from the robot to the waypoint: an obstacle on that line is passed on the left "
        "unless the right is clearly shorter (0: the plain shortest path).",
    )


class ShortestPathPlanner(LocalPlanner):
    name = "sp"

    def __init__(self, limits: DriveLimits | None = None, params: ShortestPathParams | None = None):
        self.limits = limits or DriveLimits()
        self.params = params or ShortestPathParams()

    def local_path(
        self, costmap: CostmapGrid, x: float, y: float, wx: float, wy: float
    ) -> np.ndarray:
        """World points (N, 2) of the shortest path from the robot to the waypoint."""
        rows, cols = costmap.data.shape
        costs = navfn_costs(costmap.data)
        sr, sc = (int(v) for v in costmap.world_to_cell(x, y))
        if not (0 <= sr < rows and 0 <= sc < cols):
            return np.zeros((0, 2))
        costs[sr, sc] = NEUTRAL_COST  # the robot may stand in an inflated cell
        if self.params.keep_left > 0:
            costs += self.params.keep_left * NEUTRAL_COST * self._right_of(costmap, x, y, wx, wy)
        goal = self._goal_cell(costmap, costs, wx, wy)
        if goal is None:
            return np.zeros((0, 2))
        cells = shortest_path(costs, (sr, sc), goal)
        if len(cells) == 0:
            return np.zeros((0, 2))
        px, py = costmap.cell_to_world(cells[:, 0], cells[:, 1])
        return np.stack([px, py], axis=-1)

    @staticmethod
    def _right_of(costmap: CostmapGrid, x: float, y: float, wx: float, wy: float) -> np.ndarray:
        """1 for the cells right of the line from (x, y) towards (wx, wy), else 0."""
        rows, cols = costmap.data.shape
        cx, cy = costmap.cell_to_world(np.arange(rows)[:, None], np.arange(cols)[None, :])
        return ((wx - x) * (cy - y) - (wy - y) * (cx - x) < 0).astype(np.float64)

    def _goal_cell(self, costmap: CostmapGrid, costs: np.ndarray, wx: float, wy: float):
        rows, cols = costs.shape
        gr, gc = (int(v) for v in costmap.world_to_cell(wx, wy))
        gr, gc = min(max(gr, 0), rows - 1), min(max(gc, 0), cols - 1)
        if np.isfinite(costs[gr, gc]):
            return (gr, gc)
        n = int(self.params.goal_search_radius / costmap.resolution)
        r0, r1, c0, c1 = (
            max(gr - n, 0),
            min(gr + n + 1, rows),
            max(gc - n, 0),
            min(gc + n + 1, cols),
        )
        free = np.isfinite(costs[r0:r1, c0:c1])
        if not free.any():
            return None
        rr, cc = np.nonzero(free)
        i = int(np.argmin((rr + r0 - gr) ** 2 + (cc + c0 - gc) ** 2))
        return (int(rr[i] + r0), int(cc[i] + c0))

    def _lookahead_point(self, costmap: CostmapGrid, path: np.ndarray, x: float, y: float):
        """The farthest path point within the look-ahead whose straight line from the robot
        stays clear of inscribed cells (so corners are not cut)."""
        d = np.hypot(path[:, 0] - x, path[:, 1] - y)
        beyond = np.nonzero(d >= self.params.lookahead)[0]
        end = int(beyond[0]) if len(beyond) else len(path) - 1
        for i in range(end, 0, -1):
            t = np.linspace(0.0, 1.0, max(2, int(d[i] / (0.5 * costmap.resolution))))
            line = costmap.cost_at(x + t * (path[i, 0] - x), y + t * (path[i, 1] - y))
            if (line[1:] < INSCRIBED).all():
                return path[i]
        return path[min(1, len(path) - 1)]

    def plan(self, inp: PlannerInput) -> PlannerOutput:
        p, lim = self.params, self.limits
        wx, wy = inp.waypoint
        path = self.local_path(inp.costmap, inp.x, inp.y, wx, wy)
        if len(path) < 2:
            return PlannerOutput(0.0, 0.0, info={"status": "no_path"})
        tx, ty = self._lookahead_point(inp.costmap, path, inp.x, inp.y)
        _, heading_error = distance_and_bearing(inp.x, inp.y, inp.yaw, tx, ty)
        dist_goal = math.hypot(wx - inp.x, wy - inp.y)
        w = float(np.clip(p.k_heading * heading_error, -lim.w_max, lim.w_max))
        if abs(heading_error) > p.turn_in_place:
            return PlannerOutput(0.0, w, info={"status": "turning", "path": path})
        v = lim.v_max * (1.0 - abs(heading_error) / p.turn_in_place)
        v = min(v, p.k_distance * dist_goal + 0.05)
        return PlannerOutput(float(v), w, info={"status": "driving", "path": path})
