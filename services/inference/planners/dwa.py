"""The Dynamic Window Approach local planner, as ROS dwa_local_planner (the paper's baseline).

Every tick: sample (v, w) in the dynamic window the acceleration limits allow within one
control period (``sim_period``), roll each sample out at constant velocity for ``sim_time``,
and score the rollouts as DWAPlanner does:

    path_distance_bias * res * (path_dist + path_dist of the forward point)
  + goal_distance_bias * res * (goal_dist + goal_dist of the forward point)
  + occdist_scale * max cell cost along the rollout

path_dist / goal_dist are base_local_planner MapGrid distances: 4-connected breadth-first
distances in cells, through cells below INSCRIBED, from the global plan's cells in the local
window / from the local goal (where the plan leaves the window). The forward point sits
``forward_point_distance`` ahead of the rollout's end pose, attracted to the plan (alignment)
and to a point that far beyond the local goal (goal_front); the alignment term is dropped
within that distance of the goal, as ROS does. Rollouts through cells >= INSCRIBED (lethal,
inscribed, unknown), whose footprint edges touch a lethal cell, that leave the window, or
whose path/goal distance is unreachable are invalid. All samples are scored at once with
numpy arrays of shape (n_samples, n_steps).

Deviations from ROS, on purpose:
- the rollout's start pose is not collision-checked: the robot is already there, and ROS's
  check freezes a robot that stands in an inscribed cell until a recovery behaviour runs;
- no valid rollout gives zero velocity (ROS reports failure and move_base rotates in place
  as a recovery; here the robot agent and waypoint stage decide what to do next);
- no oscillation or twirling critics, and no latched stop-and-rotate at the goal: the stage
  reports the goal reached and the robot agent stops.
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Literal

import numpy as np
from pydantic import BaseModel, Field
from skimage.graph import MCP

from common.costmap import INSCRIBED, LETHAL, UNKNOWN, CostmapGrid, read_cells
from common.geometry import rectangle_points
from common.robot import DEFAULT_ROBOT, DriveLimits
from services.inference.planners.base import LocalPlanner, PlannerInput, PlannerOutput


class DWAParams(BaseModel):
    sim_time: float = Field(1.7, gt=0, description="Rollout horizon, s (ROS sim_time 1.7).")
    sim_period: float = Field(
        0.2,
        gt=0,
        description="Control period the dynamic window spans, s (ROS: 1/controller_frequency; "
        "the paper's 5 Hz tick).",
    )
    sim_granularity: float = Field(
        0.025, gt=0, description="Step between collision checks along a rollout, m (ROS 0.025)."
    )
    angular_sim_granularity: float = Field(
        0.1, gt=0, description="Step between collision checks while turning, rad (ROS 0.1)."
    )
    vx_samples: int = Field(
        11,
        ge=1,
        description="Linear velocity samples (ROS default 3; 11 samples the 0.5 m/s-wide "
        "window about every 0.05 m/s).",
    )
    vth_samples: int = Field(20, ge=1, description="Angular velocity samples (ROS 20).")
    min_vel_x: float = Field(
        0.0,
        description="Lowest linear velocity sampled, m/s (ROS min_vel_x 0.0: DWA does not "
        "reverse, though DriveLimits.v_min would allow it); raised to v_min if below it.",
    )
    min_vel_trans: float = Field(
        0.1,
        ge=0,
        description="Samples slower than this that also turn slower than min_vel_theta are "
        "invalid, m/s (ROS min_vel_trans 0.1: the base cannot follow such creeping commands).",
    )
    min_vel_theta: float = Field(
        0.4, ge=0, description="See min_vel_trans, rad/s (ROS min_vel_theta 0.4)."
    )
    path_distance_bias: float = Field(
        32.0, ge=0, description="Weight of the distance to the plan (ROS 32.0), x resolution."
    )
    goal_distance_bias: float = Field(
        24.0, ge=0, description="Weight of the distance to the local goal (ROS 24.0), x resolution."
    )
    occdist_scale: float = Field(
        0.01, ge=0, description="Weight of the highest cell cost on the rollout (ROS 0.01)."
    )
    forward_point_distance: float = Field(
        0.325,
        ge=0,
        description="Scoring point ahead of the rollout's end, m (ROS 0.325); 0 disables the "
        "alignment and goal_front critics.",
    )
    footprint_length: float = Field(
        DEFAULT_ROBOT.footprint.length,
        ge=0,
        description="Footprint length checked against lethal cells, m; 0 checks the centre only.",
    )
    footprint_width: float = Field(
        DEFAULT_ROBOT.footprint.width, ge=0, description="Footprint width, m."
    )
    local_goal: Literal["plan", "waypoint"] = Field(
        "plan",
        description="'plan': the goal is where the global plan leaves the local window (ROS); "
        "'waypoint': the waypoint stage's selected waypoint when it is in the window.",
    )


class DWAPlanner(LocalPlanner):
    name = "dwa"

    def __init__(self, limits: DriveLimits | None = None, params: DWAParams | None = None):
        self.limits = limits or DriveLimits()
        self.params = params or DWAParams()

    # -- sampling and rollout -------------------------------------------------------------
    def velocity_samples(self, v0: float, w0: float) -> tuple[np.ndarray, np.ndarray]:
        """Every (v, w) sample of the dynamic window around (v0, w0), flattened: (n,), (n,)."""
        lim, p, dt = self.limits, self.params, self.params.sim_period
        # Slowing towards zero may use the braking limit, as in DriveLimits.ramp.
        rise, fall = (lim.acc_v, lim.dec_v) if v0 >= 0 else (lim.dec_v, lim.acc_v)
        v_hi = min(lim.v_max, v0 + rise * dt)
        v_lo = max(max(lim.v_min, p.min_vel_x), v0 - fall * dt)
        w_hi = min(lim.w_max, w0 + lim.acc_w * dt)
        w_lo = max(-lim.w_max, w0 - lim.acc_w * dt)
        vs = _window(min(v_lo, v_hi), v_hi, p.vx_samples)
        ws = _window(min(w_lo, w_hi), w_hi, p.vth_samples)
        v, w = np.meshgrid(vs, ws, indexing="ij")
        return v.ravel(), w.ravel()

    def rollout(
        self, x: float, y: float, yaw: float, v: np.ndarray, w: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Poses after each step at constant (v, w), Euler as ROS: three (n, n_steps) arrays.

        One step count for all samples: the finest any sample needs, so none is under-checked.
        """
        p = self.params
        n_steps = max(
            1,
            math.ceil(
                max(
                    float(np.abs(v).max(initial=0.0)) * p.sim_time / p.sim_granularity,
                    float(np.abs(w).max(initial=0.0)) * p.sim_time / p.angular_sim_granularity,
                )
            ),
        )
        dt = p.sim_time / n_steps
        k = np.arange(n_steps + 1)
        heading = yaw + w[:, None] * k * dt  # heading before step k+1, and after the last
        vdt = v[:, None] * dt
        xs = x + np.cumsum(vdt * np.cos(heading[:, :-1]), axis=1)
        ys = y + np.cumsum(vdt * np.sin(heading[:, :-1]), axis=1)
        return xs, ys, heading[:, 1:]

    # -- planning -------------------------------------------------------------------------
    def plan(self, inp: PlannerInput) -> PlannerOutput:
        p = self.params
        v, w = self.velocity_samples(inp.v, inp.w)
        xs, ys, yaws = self.rollout(inp.x, inp.y, inp.yaw, v, w)
        eps = 1e-4
        creeping = (np.abs(v) + eps < p.min_vel_trans) & (np.abs(w) + eps < p.min_vel_theta)
        occ = np.where(creeping, np.inf, self._obstacle_costs(inp.costmap, xs, ys, yaws))
        distance, goal = self._distance_costs(inp, xs, ys, yaws, np.isfinite(occ))
        total = p.occdist_scale * occ + distance  # inf marks an invalid rollout
        valid = np.isfinite(total)
        info = {"n_samples": int(len(v)), "n_valid": int(valid.sum()), "local_goal": goal}
        if not valid.any():
            return PlannerOutput(0.0, 0.0, info={**info, "status": "no_valid_trajectory"})
        best = int(np.argmin(total))  # ties: the first sample, as ROS's strict '<'
        trajectory = np.stack([xs[best], ys[best]], axis=-1)
        return PlannerOutput(
            float(v[best]),
            float(w[best]),
            info={**info, "status": "ok", "cost": float(total[best]), "trajectory": trajectory},
        )

    def _obstacle_costs(
        self, grid: CostmapGrid, xs: np.ndarray, ys: np.ndarray, yaws: np.ndarray
    ) -> np.ndarray:
        """ObstacleCostFunction: the highest cell cost along each rollout (n,), inf when the
        centre crosses a cell >= INSCRIBED or leaves the window, or a footprint edge is lethal."""
        p = self.params
        cell_cost = grid.cost_at(xs, ys, outside=UNKNOWN)
        occ = np.where(
            (cell_cost < INSCRIBED).all(axis=1), cell_cost.max(axis=1).astype(np.float64), np.inf
        )
        if p.footprint_length > 0 and p.footprint_width > 0:
            edge_cost = self._footprint_costs(grid, xs, ys, yaws, np.isfinite(occ))
            occ = np.where(edge_cost < LETHAL, np.maximum(occ, edge_cost), np.inf)
        return occ

    def _footprint_costs(
        self, grid: CostmapGrid, xs: np.ndarray, ys: np.ndarray, yaws: np.ndarray, check
    ) -> np.ndarray:
        """Highest cell cost under the footprint's edges along each rollout (n,).

        Only the rollouts in ``check`` are checked (the others read LETHAL), at every other step
        and the last, to halve the work: the edges move about one cell between checks, and the
        centre's inscribed check runs at every step.
        """
        p = self.params
        out = np.full(len(xs), LETHAL, np.float64)
        idx = np.nonzero(check)[0]
        if len(idx) == 0:
            return out
        n_steps = xs.shape[1]
        steps = np.unique(np.append(np.arange(1, n_steps, 2), n_steps - 1))
        sel = np.ix_(idx, steps)
        edge = _perimeter(p.footprint_length, p.footprint_width, grid.resolution)
        c, s = np.cos(yaws[sel])[..., None], np.sin(yaws[sel])[..., None]
        px = xs[sel][..., None] + c * edge[:, 0] - s * edge[:, 1]
        py = ys[sel][..., None] + s * edge[:, 0] + c * edge[:, 1]
        out[idx] = grid.cost_at(px, py, outside=UNKNOWN).max(axis=(1, 2))
        return out

    def _distance_costs(
        self, inp: PlannerInput, xs: np.ndarray, ys: np.ndarray, yaws: np.ndarray, check
    ) -> tuple[np.ndarray, np.ndarray]:
        """The MapGrid critics (path, goal, alignment, goal_front), summed per rollout (n,) with
        inf where ROS rejects the rollout; and the local goal. Only ``check`` rollouts count."""
        p, grid = self.params, inp.costmap
        plan = _local_plan(inp.path, inp.x, inp.y, inp.waypoint, grid)
        goal = plan[-1]
        if p.local_goal == "waypoint" and _inside(grid, *inp.waypoint):
            goal = np.asarray(inp.waypoint, np.float64)
        passable = grid.data < INSCRIBED
        if _inside(grid, inp.x, inp.y):
            passable[tuple(grid.world_to_cell(inp.x, inp.y))] = True  # ROS: cells under the robot
        # The distances are read only where rollouts and their forward points fall: the
        # searches stop once those cells are settled.
        fpd = p.forward_point_distance
        fx, fy = xs[:, -1] + fpd * np.cos(yaws[:, -1]), ys[:, -1] + fpd * np.sin(yaws[:, -1])
        needed = _needed_cells(grid, passable, [(xs, ys), (fx, fy)] if fpd > 0 else [(xs, ys)])
        map_grid = _MapGrid(grid, passable, needed)
        path_dist = map_grid.distances(plan)
        goal_dist = map_grid.distances(goal[None])

        # Path and goal distance along the whole rollout: unreachable anywhere is invalid.
        on_path = _sample(path_dist, grid, xs, ys)
        to_goal = _sample(goal_dist, grid, xs, ys)
        reachable = check & np.isfinite(on_path).all(axis=1) & np.isfinite(to_goal).all(axis=1)
        pdist = p.path_distance_bias * grid.resolution
        gdist = p.goal_distance_bias * grid.resolution
        total = pdist * on_path[:, -1] + gdist * to_goal[:, -1]

        if fpd > 0:
            reachable &= _inside(grid, fx, fy)  # ROS: a scoring point off the map is invalid
            # goal_front: the nose is drawn to a point fpd beyond the local goal, seen from the
            # robot (ROS: the robot's final position before any turn on the spot).
            bearing = math.atan2(goal[1] - inp.y, goal[0] - inp.x)
            front_goal = goal + fpd * np.array([math.cos(bearing), math.sin(bearing)])
            front_dist = map_grid.distances(front_goal[None])
            total = total + gdist * _capped(_sample(front_dist, grid, fx, fy), grid)
            # alignment: the nose on the plan, except near the goal where it destabilises.
            if math.hypot(goal[0] - inp.x, goal[1] - inp.y) > fpd:
                total = total + pdist * _capped(_sample(path_dist, grid, fx, fy), grid)
        return np.where(reachable, total, np.inf), goal


def _window(lo: float, hi: float, n: int) -> np.ndarray:
    """ROS VelocityIterator: n evenly spaced samples from lo to hi, plus 0 when it lies between."""
    if hi - lo < 1e-9:
        return np.array([hi])
    samples = np.linspace(lo, hi, max(n, 2))
    if lo < 0 < hi and not np.any(np.isclose(samples, 0.0)):
        samples = np.sort(np.append(samples, 0.0))
    return samples


@lru_cache(maxsize=8)
def _perimeter(length: float, width: float, spacing: float) -> np.ndarray:
    """Points on the edges of a footprint rectangle centred on the robot (x forward)."""
    pts = rectangle_points(length, width, spacing)
    edge = np.isclose(np.abs(pts[:, 0]), length / 2) | np.isclose(np.abs(pts[:, 1]), width / 2)
    return pts[edge]


def _inside(grid: CostmapGrid, x, y) -> np.ndarray:
    row, col = grid.world_to_cell(x, y)
    rows, cols = grid.data.shape
    return (row >= 0) & (row < rows) & (col >= 0) & (col < cols)


def _sample(values: np.ndarray, grid: CostmapGrid, x, y) -> np.ndarray:
    """``values`` (a grid-shaped float array) at world points; inf outside the window."""
    row, col = grid.world_to_cell(x, y)
    return read_cells(values, row, col, np.inf)


def _capped(dist: np.ndarray, grid: CostmapGrid) -> np.ndarray:
    """Forward-point critics do not reject: unreachable scores as MapGrid's obstacle cost."""
    return np.where(np.isfinite(dist), dist, float(grid.data.size))


def _needed_cells(grid: CostmapGrid, passable: np.ndarray, points) -> list[tuple[int, int]]:
    """The distinct passable cells under the given (x, y) point arrays: the only cells whose
    distances are read (a blocked one reads inf from any search)."""
    cols = passable.shape[1]
    flat = []
    for x, y in points:
        inside = _inside(grid, x, y)
        row, col = grid.world_to_cell(x[inside], y[inside])
        flat.append((row * cols + col).ravel())
    index = np.unique(np.concatenate(flat))  # 1-D: far cheaper than unique rows
    index = index[passable.ravel()[index]]
    return np.stack(np.divmod(index, cols), axis=-1).tolist()


class _MapGrid:
    """MapGrid distances in cells from target points' cells: 4-connected steps through
    passable cells (targets themselves expand even when blocked, as in ROS); inf elsewhere.

    The searches stop once the ``ends`` cells are settled (exact there only). One search
    object serves every call whose seeds are passable (the usual case); building it is a
    good part of a search's cost.
    """

    def __init__(self, grid: CostmapGrid, passable: np.ndarray, ends: list | None = None):
        self.grid, self.passable, self.ends = grid, passable, ends or None
        self._steps = np.where(passable, 1.0, np.inf)
        self._shared: MCP | None = None

    def distances(self, targets: np.ndarray) -> np.ndarray:
        grid, passable = self.grid, self.passable
        row, col = grid.world_to_cell(targets[:, 0], targets[:, 1])
        inside = _inside(grid, targets[:, 0], targets[:, 1])
        if not inside.any():
            return np.full(passable.shape, np.inf)
        cols = passable.shape[1]
        flat = np.unique(row[inside] * cols + col[inside])
        seeds = np.stack(np.divmod(flat, cols), axis=-1)
        if passable.ravel()[flat].all():
            if self._shared is None:
                self._shared = MCP(self._steps, fully_connected=False)
            mcp = self._shared
        else:
            steps = self._steps.copy()
            steps[seeds[:, 0], seeds[:, 1]] = 1.0
            mcp = MCP(steps, fully_connected=False)
        cumulative, _ = mcp.find_costs(seeds.tolist(), ends=self.ends)
        return cumulative - 1.0  # MCP counts the start cell


def _local_plan(
    path: np.ndarray, x: float, y: float, waypoint: tuple[float, float], grid: CostmapGrid
) -> np.ndarray:
    """The plan from the point closest to the robot until it first leaves the local window (or
    the half-window radius), densified to half a cell so its cells are contiguous (ROS
    prune_plan + transformGlobalPlan + adjustPlanResolution). No plan: the line to the waypoint.
    """
    path = np.asarray(path, np.float64).reshape(-1, 2)
    if len(path) == 0:
        path = np.array([[x, y], waypoint], np.float64)
    dense = _densify(path, 0.5 * grid.resolution)
    closest = int(np.argmin(np.hypot(dense[:, 0] - x, dense[:, 1] - y)))
    tail = dense[closest:]
    rows, cols = grid.data.shape
    radius = 0.5 * max(rows, cols) * grid.resolution
    keep = _inside(grid, tail[:, 0], tail[:, 1])
    keep &= np.hypot(tail[:, 0] - x, tail[:, 1] - y) <= radius
    n = len(tail) if keep.all() else max(int(np.argmin(keep)), 1)
    return tail[:n]


def _densify(path: np.ndarray, step: float) -> np.ndarray:
    if len(path) < 2:
        return path
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    s = np.append(np.arange(0.0, arc[-1], step), arc[-1])
    return np.stack([np.interp(s, arc, path[:, 0]), np.interp(s, arc, path[:, 1])], axis=-1)
