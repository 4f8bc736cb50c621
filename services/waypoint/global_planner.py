"""NavFn-style global planner: Dijkstra over a global costmap, the path read back by descent.

The global costmap is the one NavFn plans on in the paper's ROS stack: the static map's
obstacles plus the obstacles the local costmap sees at the time of planning, inflated with
the local costmap's parameters (costmap_2d semantics, so both agree on clearance). A cell
costs 50 + 0.8 * cost as in NavFn; lethal and inscribed cells are impassable. A start or goal
inside an impassable cell (a robot parked near a wall, a goal on a shelf edge) moves to the
nearest passable cell within ``endpoint_tolerance``.

Without a static map (a robot that runs without one) the planner plans on a free canvas that
covers the local window, the robot and the goal: space the robot has not seen is free, as
with NavFn's ``allow_unknown`` on a rolling global costmap.

It is the one global planner of the project: the test scenarios (C1-C4) and the training
episode generator plan with it too, on their known map alone, with ``endpoint_tolerance`` 0
and ``smoothing_window`` 1 (the raw path of cell centres between the exact end points).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import BaseModel, Field
from scipy.ndimage import uniform_filter1d

from common.costmap import INSCRIBED, LETHAL, UNKNOWN, CostmapGrid, CostmapParams, inflate
from common.grid import OCCUPIED_THRESHOLD, OccupancyGrid
from common.gridpath import navfn_costs, shortest_path

PlanStatus = Literal[
    "ok",
    "planning",  # the first plan of a goal, being made in the background (not by `plan`)
    "no_path",
    "goal_blocked",
    "start_blocked",
    "start_outside_map",
    "goal_outside_map",
]


class GlobalPlannerParams(BaseModel):
    costmap: CostmapParams = Field(
        default_factory=CostmapParams,
        description="Footprint and inflation of the global costmap: the local costmap's, so the "
        "global plan keeps the clearance the local planner needs (resolution comes from the map).",
    )
    endpoint_tolerance: float = Field(
        0.5,
        ge=0,
        description="Radius searched for a passable cell when the start or goal is impassable, m "
        "(NavFn's default_tolerance; 0.5 m is more than the 0.165 m inscribed radius a robot can "
        "be inside, and about the size of a goal clicked on an obstacle's edge).",
    )
    smoothing_window: int = Field(
        5,
        ge=1,
        description="Moving average over path points, cells (5 = 0.25 m): removes the 8-connected "
        "staircase so waypoint headings are steady; points it would move onto impassable cells "
        "keep their raw position. 1 disables it.",
    )
    end_at_goal: bool = Field(
        True,
        description="The path's last point is the requested goal; False leaves the centre of "
        "the goal's cell (the training generator's paths, along which it draws its waypoints "
        "and obstacles).",
    )
    canvas_margin: float = Field(
        2.0, ge=0, description="No static map: free margin around window, robot and goal, m."
    )
    max_canvas_cells: int = Field(
        2048,
        ge=16,
        description="No static map: longest canvas side, cells (2048 = 102 m at 0.05 m, and "
        "about a second of Dijkstra); farther goals are reported 'goal_outside_map'.",
    )


@dataclass
class GlobalPlan:
    status: PlanStatus
    points: np.ndarray  # (N, 2) world x, y from start to goal; empty unless status is "ok"
    # The global costmap the plan was made on; None from the planner process (the map stays
    # there: services.waypoint.background).
    costmap: CostmapGrid | None
    start_cell: tuple[int, int] | None = None  # (row, col) the search started from
    goal_cell: tuple[int, int] | None = None  # (row, col) the path ends in

    @property
    def ok(self) -> bool:
        return self.status == "ok"


@dataclass
class _Canvas:
    """Boolean layers of the grid the global costmap is built on."""

    lethal: np.ndarray
    unknown: np.ndarray
    resolution: float
    origin_x: float
    origin_y: float


class GlobalPlanner:
    """Plans world paths on the static map (or none) plus the obstacles seen now."""

    def __init__(
        self, static_map: OccupancyGrid | None = None, params: GlobalPlannerParams | None = None
    ):
        self.static_map = static_map
        self.params = params or GlobalPlannerParams()

    def plan(
        self,
        start_xy: tuple[float, float],
        goal_xy: tuple[float, float],
        local: CostmapGrid | None = None,
    ) -> GlobalPlan:
        """A path from ``start_xy`` to ``goal_xy`` with the local costmap's obstacles merged in."""
        costmap = self.global_costmap(start_xy, goal_xy, local)
        costs = navfn_costs(costmap.data)
        rows, cols = costs.shape
        start, goal = (_cell_of(costmap, *p) for p in (start_xy, goal_xy))
        if not (0 <= start[0] < rows and 0 <= start[1] < cols):
            return GlobalPlan("start_outside_map", _no_points(), costmap)
        if not (0 <= goal[0] < rows and 0 <= goal[1] < cols):
            return GlobalPlan("goal_outside_map", _no_points(), costmap, start)
        radius = int(math.ceil(self.params.endpoint_tolerance / costmap.resolution))
        start_ok = _nearest_passable(costs, start, radius)
        if start_ok is None:
            return GlobalPlan("start_blocked", _no_points(), costmap, start)
        goal_ok = _nearest_passable(costs, goal, radius)
        if goal_ok is None:
            return GlobalPlan("goal_blocked", _no_points(), costmap, start_ok, goal)
        cells = shortest_path(costs, start_ok, goal_ok)
        if len(cells) == 0:
            return GlobalPlan("no_path", _no_points(), costmap, start_ok, goal_ok)
        px, py = costmap.cell_to_world(cells[:, 0], cells[:, 1])
        points = _smooth(np.stack([px, py], axis=-1), costs, costmap, self.params.smoothing_window)
        # Exact endpoints where they are the requested ones (they lie in the end cells).
        if start_ok == start:
            points[0] = start_xy
        if goal_ok == goal and self.params.end_at_goal:
            points[-1] = goal_xy
        return GlobalPlan("ok", points, costmap, start_ok, goal_ok)

    def global_costmap(
        self,
        start_xy: tuple[float, float],
        goal_xy: tuple[float, float],
        local: CostmapGrid | None = None,
    ) -> CostmapGrid:
        """The inflated static map (or free canvas) with the local costmap's lethal cells."""
        canvas = self._canvas(start_xy, goal_xy, local)
        if local is not None:
            _paste_lethal(canvas, local)
        inflation = self.params.costmap.model_copy(update={"resolution": canvas.resolution})
        cost = inflate(canvas.lethal, inflation)
        if self.params.costmap.track_unknown_space:
            cost[canvas.unknown & (cost < INSCRIBED)] = UNKNOWN
        return CostmapGrid(cost, canvas.resolution, canvas.origin_x, canvas.origin_y)

    def _canvas(self, start_xy, goal_xy, local: CostmapGrid | None) -> _Canvas:
        m = self.static_map
        if m is not None:
            return _Canvas(
                m.data >= OCCUPIED_THRESHOLD, m.data < 0, m.resolution, m.origin_x, m.origin_y
            )
        if local is None:
            raise ValueError("planning without a static map needs the local costmap")
        return self._free_canvas(start_xy, goal_xy, local)

    def _free_canvas(self, start_xy, goal_xy, local: CostmapGrid) -> _Canvas:
        """A free grid on the local costmap's lattice around window, start and goal."""
        res = local.resolution
        rows, cols = local.data.shape
        margin = self.params.canvas_margin
        xs = [local.origin_x, local.origin_x + cols * res, start_xy[0], goal_xy[0]]
        ys = [local.origin_y, local.origin_y + rows * res, start_xy[1], goal_xy[1]]
        c0 = math.floor((min(xs) - margin - local.origin_x) / res)
        c1 = math.ceil((max(xs) + margin - local.origin_x) / res)
        r0 = math.floor((min(ys) - margin - local.origin_y) / res)
        r1 = math.ceil((max(ys) + margin - local.origin_y) / res)
        # A canvas too large to search stops short of the goal: the goal reads as outside it.
        c1, r1 = (
            min(c1, c0 + self.params.max_canvas_cells),
            min(r1, r0 + self.params.max_canvas_cells),
        )
        shape = (r1 - r0, c1 - c0)
        return _Canvas(
            np.zeros(shape, bool),
            np.zeros(shape, bool),
            res,
            local.origin_x + c0 * res,
            local.origin_y + r0 * res,
        )


def _no_points() -> np.ndarray:
    return np.zeros((0, 2), np.float64)


def _cell_of(grid: CostmapGrid, x: float, y: float) -> tuple[int, int]:
    row, col = grid.world_to_cell(x, y)
    return int(row), int(col)


def _paste_lethal(canvas: _Canvas, local: CostmapGrid) -> None:
    """Mark canvas cells whose centre falls on a lethal local cell (any lattice, any resolution)."""
    res = canvas.resolution
    rows, cols = canvas.lethal.shape
    lr, lc = local.data.shape
    c0 = max(math.floor((local.origin_x - canvas.origin_x) / res), 0)
    r0 = max(math.floor((local.origin_y - canvas.origin_y) / res), 0)
    c1 = min(math.ceil((local.origin_x + lc * local.resolution - canvas.origin_x) / res), cols)
    r1 = min(math.ceil((local.origin_y + lr * local.resolution - canvas.origin_y) / res), rows)
    if r0 >= r1 or c0 >= c1:
        return
    cx = canvas.origin_x + (np.arange(c0, c1) + 0.5) * res
    cy = canvas.origin_y + (np.arange(r0, r1) + 0.5) * res
    wx, wy = np.meshgrid(cx, cy)
    canvas.lethal[r0:r1, c0:c1] |= local.cost_at(wx, wy) == LETHAL


def _nearest_passable(
    costs: np.ndarray, cell: tuple[int, int], radius: int
) -> tuple[int, int] | None:
    """``cell`` if passable, else the nearest passable cell within ``radius`` cells, else None."""
    r, c = cell
    if np.isfinite(costs[r, c]):
        return cell
    rows, cols = costs.shape
    r0, r1 = max(r - radius, 0), min(r + radius + 1, rows)
    c0, c1 = max(c - radius, 0), min(c + radius + 1, cols)
    rr, cc = np.nonzero(np.isfinite(costs[r0:r1, c0:c1]))
    d2 = (rr + r0 - r) ** 2 + (cc + c0 - c) ** 2
    if len(d2) == 0 or d2.min() > radius * radius:
        return None
    i = int(np.argmin(d2))
    return int(rr[i] + r0), int(cc[i] + c0)


def _smooth(points: np.ndarray, costs: np.ndarray, grid: CostmapGrid, window: int) -> np.ndarray:
    """Moving-average the path, keeping every point on a passable cell and the ends fixed."""
    if window < 2 or len(points) < 3:
        return points.copy()
    smooth = uniform_filter1d(points, size=window, axis=0, mode="nearest")
    smooth[0], smooth[-1] = points[0], points[-1]
    row, col = grid.world_to_cell(smooth[:, 0], smooth[:, 1])
    rows, cols = costs.shape
    inside = (row >= 0) & (row < rows) & (col >= 0) & (col < cols)
    passable = np.zeros(len(points), bool)
    passable[inside] = np.isfinite(costs[row[inside], col[inside]])
    return np.where(passable[:, None], smooth, points)
