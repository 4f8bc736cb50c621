"""Shortest paths on cost grids (Dijkstra via scikit-image's C implementation).

Used by the global planner (NavFn costs), the shortest-path local planner and
the training scenario generator. Grids are (rows = y, cols = x).
"""

from __future__ import annotations

import numpy as np
from skimage.graph import MCP_Geometric

from common.costmap import INSCRIBED, UNKNOWN
from common.geometry import distance_and_bearing

# How far along a plan, past its point nearest the robot, the plan's direction is taken
# (plan_bearing), m: beyond the robot's own half length, near enough that a tight turn's
# corner does not cut the way on.
PLAN_LOOKAHEAD_M = 0.5
NEUTRAL_COST = 50.0  # NavFn's cost of a free cell
COST_FACTOR = 0.8  # NavFn's weight of the costmap value


def navfn_costs(costmap: np.ndarray, allow_unknown: bool = True) -> np.ndarray:
    """Per-cell traversal costs as NavFn: 50 + 0.8 * cost, inf where impassable."""
    cost = NEUTRAL_COST + COST_FACTOR * costmap.astype(np.float64)
    blocked = (costmap >= INSCRIBED) & (costmap != UNKNOWN)
    if not allow_unknown:
        blocked |= costmap == UNKNOWN
    else:
        cost[costmap == UNKNOWN] = NEUTRAL_COST + COST_FACTOR * 252
    cost[blocked] = np.inf
    return cost


class PotentialField:
    """Cumulative cost from a start cell to every cell; paths are read back by descent.

    With ``ends`` the search stops once every end cell is settled: their costs and paths
    are exactly those of the full search (Dijkstra never revises a settled cell), and
    the rest of the field is partial. Only ask about the ends then.
    """

    def __init__(
        self,
        cell_costs: np.ndarray,
        start: tuple[int, int],
        ends: list[tuple[int, int]] | None = None,
    ):
        self.cell_costs = cell_costs
        self._mcp = MCP_Geometric(cell_costs, fully_connected=True)
        self.potential, _ = self._mcp.find_costs([start], ends=ends)
        self.start = start

    def reachable(self, cell: tuple[int, int]) -> bool:
        r, c = cell
        rows, cols = self.potential.shape
        return 0 <= r < rows and 0 <= c < cols and np.isfinite(self.potential[r, c])

    def path_to(self, cell: tuple[int, int]) -> np.ndarray:
        """Cells (N, 2) as (row, col) from the start to ``cell``; empty if unreachable."""
        if not self.reachable(cell):
            return np.zeros((0, 2), np.int64)
        return np.asarray(self._mcp.traceback(cell), dtype=np.int64)


def shortest_path(
    cell_costs: np.ndarray, start: tuple[int, int], goal: tuple[int, int]
) -> np.ndarray:
    """(row, col) cells from start to goal; empty when there is no path. The search
    stops at the goal."""
    return PotentialField(cell_costs, start, ends=[goal]).path_to(goal)


def path_length(points_xy: np.ndarray) -> float:
    if len(points_xy) < 2:
        return 0.0
    return float(np.linalg.norm(np.diff(points_xy, axis=0), axis=1).sum())


def point_along(points_xy: np.ndarray, distance: float) -> tuple[np.ndarray, int]:
    """The point ``distance`` metres along a polyline, and the index of the vertex after it."""
    if len(points_xy) == 0:
        raise ValueError("empty path")
    seg = np.linalg.norm(np.diff(points_xy, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    if distance >= cum[-1]:
        return points_xy[-1].copy(), len(points_xy) - 1
    i = int(np.searchsorted(cum, distance, side="right"))
    frac = (distance - cum[i - 1]) / max(seg[i - 1], 1e-12)
    return points_xy[i - 1] + frac * (points_xy[i] - points_xy[i - 1]), i


def plan_bearing(
    path: np.ndarray, x: float, y: float, yaw: float, lookahead_m: float = PLAN_LOOKAHEAD_M
) -> float | None:
    """The direction the plan leads on from the robot at (x, y, yaw): the bearing, rad from
    its heading in (-pi, pi], of the point `lookahead_m` along `path` past the path's point
    nearest the robot. None for a path of fewer than two points, or one that ends on the
    robot: no direction to send (VelocityCommand.plan_bearing)."""
    points = np.asarray(path, dtype=np.float64)
    if len(points) < 2:
        return None
    nearest = int(np.argmin(np.hypot(points[:, 0] - x, points[:, 1] - y)))
    (tx, ty), _ = point_along(points[nearest:], lookahead_m)
    distance, bearing = distance_and_bearing(x, y, yaw, float(tx), float(ty))
    return None if distance < 1e-6 else bearing
