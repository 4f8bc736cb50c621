"""The paper's dummy training environment: random obstacle layouts with one waypoint.

Each episode is drawn from a seeded generator and labelled with its family, so
success can be reported per family. The waypoint is placed as the waypoint
generator places it: a few metres along a collision-free global path planned on
the known map. Obstacles that are "unexpected" (dropped on the path, moving) are
absent from the known map and are seen only by the LiDAR.

Seeds: an episode is fully determined by (split, seed, index); the split is part
of the generator's entropy, so training and evaluation episodes never coincide.

Besides the training mix (``FAMILIES``) it draws, on request only, ``clutter``: a
BARN-like field of cylinders and short bars in staggered rows across the robot's way,
every passage between two of them (and between rows) 1.1-1.6 robot widths wide, as in the
BARN worlds where the shipped policy stood behind the shield (docs/results.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, Field

from common.costmap import INSCRIBED, CostmapParams, inflate
from common.geometry import wrap_angle
from common.grid import OccupancyGrid, empty_grid
from common.gridpath import PotentialField, path_length, point_along
from services.waypoint.global_planner import GlobalPlanner, GlobalPlannerParams
from sim.shapes import border_walls, fill_box, fill_disc, fill_segment
from sim.world import MovingObstacle, World

FAMILIES = ("open", "doorway", "tight_turn", "obstacle_in_way", "moving_obstacle")
EXTRA_FAMILIES = ("clutter",)  # drawn on request (`family=`), not in the training mix
ALL_FAMILIES = FAMILIES + EXTRA_FAMILIES
SPLITS = {"train": 0, "eval": 1, "test": 2}
# The global planner as the episodes are drawn with it: a start or target in an impassable
# cell makes the layout infeasible (no tolerance), and the path is the raw cell-centre one,
# ending at the target's cell centre.
_PLANNER = GlobalPlannerParams(endpoint_tolerance=0.0, smoothing_window=1, end_at_goal=False)


class GeneratorParams(BaseModel):
    arena_m: float = Field(12.0, description="Side of the square arena, m.")
    resolution: float = Field(0.05, description="Grid resolution, m.")
    family_weights: dict[str, float] = Field(
        default_factory=lambda: {
            "open": 0.2,
            "doorway": 0.2,
            "tight_turn": 0.2,
            "obstacle_in_way": 0.25,
            "moving_obstacle": 0.15,
        }
    )
    waypoint_min: float = Field(1.5, description="Shortest path distance to the waypoint, m.")
    waypoint_max: float = Field(3.5, description="Longest path distance to the waypoint, m.")
    clearance: float = Field(0.22, description="Free clearance a feasible path keeps, m.")
    clutter_passages: tuple[float, float] = Field(
        (1.1, 1.6), description="clutter: passage widths drawn from, in robot widths."
    )


@dataclass
class Episode:
    family: str
    known_map: OccupancyGrid
    world: World
    start: tuple[float, float, float]
    waypoint: tuple[float, float]
    path: np.ndarray  # (N, 2) global path on the known map, start -> beyond the waypoint
    path_length: float  # along the path from the start to the waypoint, m
    seed: tuple[int, int, int]


class InfeasibleLayout(Exception):
    """A random layout without a clear path; the generator draws another."""


class TrainingScenarioGenerator:
    def __init__(self, params: GeneratorParams | None = None, costmap: CostmapParams | None = None):
        self.params = params or GeneratorParams()
        self.costmap = costmap or CostmapParams()

    def sample(self, split: str, seed: int, index: int, family: str | None = None) -> Episode:
        key = (SPLITS[split], int(seed), int(index))
        rng = np.random.default_rng(list(key))
        if family is not None and family not in ALL_FAMILIES:
            raise ValueError(f"unknown family {family!r}: one of {', '.join(ALL_FAMILIES)}")
        if family is None:
            names = list(self.params.family_weights)
            w = np.array([self.params.family_weights[n] for n in names], float)
            family = names[int(rng.choice(len(names), p=w / w.sum()))]
        for _ in range(200):
            try:
                return self._build(family, rng, key)
            except InfeasibleLayout:
                continue
        raise RuntimeError(f"could not draw a feasible {family} episode for seed {key}")

    # -- layout --------------------------------------------------------------------------
    def _build(self, family: str, rng: np.random.Generator, key) -> Episode:
        p = self.params
        known = empty_grid(p.arena_m, p.arena_m, p.resolution)
        border_walls(known)
        half = p.arena_m / 2
        theta = rng.uniform(-math.pi, math.pi)
        frame = _Frame(half, half, theta)
        target = getattr(self, f"_layout_{family}")(known, frame, rng)
        start = frame.apply(0.0, 0.0)
        true_grid = known.copy()
        moving: list[MovingObstacle] = []

        path = self._plan(known, start, frame.apply(*target))
        s_wp = rng.uniform(p.waypoint_min, min(p.waypoint_max, path_length(path)))
        if family == "obstacle_in_way":
            s_ob = max(1.0, rng.uniform(0.35, 0.6) * s_wp)  # leave room to react
            (ox, oy), _ = point_along(path, s_ob)
            lateral = rng.uniform(-0.15, 0.15)
            heading = _heading_at(path, s_ob)
            ox, oy = ox - lateral * math.sin(heading), oy + lateral * math.cos(heading)
            if rng.random() < 0.5:
                fill_disc(true_grid, ox, oy, rng.uniform(0.15, 0.35))
            else:
                fill_box(
                    true_grid,
                    ox,
                    oy,
                    rng.uniform(0.25, 0.6),
                    rng.uniform(0.25, 0.8),
                    rng.uniform(-math.pi, math.pi),
                )
            s_wp = max(s_wp, s_ob + 1.0)
        (wx, wy), _ = point_along(path, s_wp)
        if family == "moving_obstacle":
            moving.append(self._pedestrian(path, s_wp, rng))

        # A clutter field's passages are narrower than the mix's clearance: there the robot's
        # own half width must fit (the global plan's rule), no more.
        clearance = self.costmap.footprint_width / 2 if family == "clutter" else p.clearance
        self._check_feasible(true_grid, start, (wx, wy), clearance)
        yaw0 = _heading_at(path, 0.2)
        if rng.random() < 0.15:
            yaw = rng.uniform(-math.pi, math.pi)
        else:
            yaw = wrap_angle(yaw0 + rng.uniform(-math.pi / 2, math.pi / 2))
        world = World(true_grid, moving)
        if world.collides(start[0], start[1], yaw):
            raise InfeasibleLayout("start pose in collision")
        return Episode(
            family,
            known,
            world,
            (start[0], start[1], yaw),
            (float(wx), float(wy)),
            path.astype(np.float32),
            float(min(s_wp, path_length(path))),
            key,
        )

    def _plan(self, grid: OccupancyGrid, start, target) -> np.ndarray:
        """The global path on the known map, in world coordinates, from the start to the centre
        of the target's cell (the waypoint stage's planner, raw: see ``_PLANNER``)."""
        params = _PLANNER.model_copy(update={"costmap": self.costmap})
        plan = GlobalPlanner(grid, params).plan(start[:2], target)
        if not plan.ok or len(plan.points) < 2:
            raise InfeasibleLayout(f"no global path ({plan.status})")
        if path_length(plan.points) < self.params.waypoint_min:
            raise InfeasibleLayout("target too close")
        return plan.points

    def _check_feasible(self, grid: OccupancyGrid, start, waypoint, clearance: float) -> None:
        """A path with `clearance` must exist in the true world (unexpected obstacles too)."""
        blocked = inflate(
            grid.occupied(),
            self.costmap.model_copy(
                update={
                    "footprint_width": 2 * clearance,
                    "footprint_length": 2 * clearance,
                }
            ),
        )
        costs = np.where(blocked >= INSCRIBED, np.inf, 1.0)
        s, g = _cell(grid, start), _cell(grid, waypoint)
        if not (np.isfinite(costs[s]) and np.isfinite(costs[g])):
            raise InfeasibleLayout("start or waypoint without clearance")
        if not PotentialField(costs, s, ends=[g]).reachable(g):
            raise InfeasibleLayout("no clear path in the true world")

    def _pedestrian(self, path: np.ndarray, s_wp: float, rng) -> MovingObstacle:
        speed = rng.uniform(0.3, 0.7)
        radius = rng.uniform(0.2, 0.3)
        if rng.random() < 0.5:  # head-on: walks down the path towards the robot, stops in front
            (bx, by), _ = point_along(path, s_wp + rng.uniform(0.5, 1.5))
            (ex, ey), _ = point_along(path, 0.0)
            return MovingObstacle(
                bx,
                by,
                radius,
                speed,
                [(ex, ey)],
                stop_distance=rng.uniform(0.8, 1.3),
                name="head_on",
            )
        s_cross = rng.uniform(0.4, 0.8) * s_wp
        (cx, cy), _ = point_along(path, s_cross)
        h = _heading_at(path, s_cross) + math.pi / 2 * rng.choice([-1, 1])
        d = rng.uniform(1.5, 2.5)
        return MovingObstacle(
            cx - d * math.cos(h),
            cy - d * math.sin(h),
            radius,
            speed,
            [(cx + d * math.cos(h), cy + d * math.sin(h))],
            start_delay=rng.uniform(0.0, 2.0),
            name="crossing",
        )

    # Each layout draws in the task frame (robot at the origin facing +x) and returns
    # the target the global path is planned to, also in the task frame.
    def _scatter_boxes(self, grid, frame, rng, n, keep_clear: list[tuple[float, float]]):
        for _ in range(n):
            x, y = rng.uniform(-4.0, 4.5), rng.uniform(-4.0, 4.0)
            if any(math.hypot(x - kx, y - ky) < 1.0 for kx, ky in keep_clear):
                continue
            wx, wy = frame.apply(x, y)
            fill_box(
                grid,
                wx,
                wy,
                rng.uniform(0.2, 1.2),
                rng.uniform(0.2, 1.2),
                rng.uniform(-math.pi, math.pi),
            )

    def _layout_open(self, grid, frame, rng):
        ang = rng.uniform(-math.pi / 3, math.pi / 3)
        dist = rng.uniform(2.5, 4.0)
        target = (dist * math.cos(ang), dist * math.sin(ang))
        self._scatter_boxes(grid, frame, rng, rng.integers(3, 9), [(0, 0), target])
        return target

    def _layout_doorway(self, grid, frame, rng):
        d = rng.uniform(0.8, 1.8)
        thick = rng.uniform(0.1, 0.25)
        door_y = rng.uniform(-1.2, 1.2)
        door_w = rng.uniform(0.75, 1.1)
        tilt = rng.uniform(-0.3, 0.3)
        for y0, y1 in ((-6.0, door_y - door_w / 2), (door_y + door_w / 2, 6.0)):
            a = frame.apply(d + y0 * math.tan(tilt), y0)
            b = frame.apply(d + y1 * math.tan(tilt), y1)
            fill_segment(grid, *a, *b, thick)
        target = (d + rng.uniform(1.0, 2.2), door_y + rng.uniform(-1.5, 1.5))
        self._scatter_boxes(grid, frame, rng, rng.integers(0, 3), [(0, 0), target, (d, door_y)])
        return target

    def _layout_tight_turn(self, grid, frame, rng):
        side = rng.choice([-1.0, 1.0])
        width = rng.uniform(0.8, 1.2)  # corridor width
        length = rng.uniform(0.8, 2.0)  # divider length ahead of the robot
        gap = rng.uniform(0.75, 1.1)  # opening at the divider's end
        t = 0.15
        y_div = side * width / 2  # divider between the robot's corridor and the return one
        y_out = -side * width / 2  # the robot's outer wall
        y_ret = y_div + side * width  # the return corridor's outer wall
        walls = [
            ((-3.0, y_div), (length, y_div)),
            ((-3.0, y_out), (length + gap, y_out)),
            ((length + gap, y_out), (length + gap, y_ret)),
            ((-3.0, y_ret), (length + gap, y_ret)),
        ]
        if rng.random() < 0.4:  # an L-turn instead: open the far end of the return corridor
            walls = [
                ((-3.0, y_out), (length + gap, y_out)),
                ((length + gap, y_out), (length + gap, y_ret + side * 3)),
                ((-3.0, y_div), (length, y_div)),
                ((length, y_div), (length, y_ret + side * 3)),
            ]
            target = (length + gap / 2, y_div + side * rng.uniform(1.0, 2.0))
        else:
            target = (length - rng.uniform(0.5, 1.5), y_div + side * width / 2)
        for a, b in walls:
            fill_segment(grid, *frame.apply(*a), *frame.apply(*b), t)
        return target

    def _layout_obstacle_in_way(self, grid, frame, rng):
        dist = rng.uniform(3.0, 4.0)
        ang = rng.uniform(-0.3, 0.3)
        target = (dist * math.cos(ang), dist * math.sin(ang))
        keep = [(0, 0), target] + [(f * target[0], f * target[1]) for f in (0.25, 0.5, 0.75)]
        self._scatter_boxes(grid, frame, rng, rng.integers(0, 5), keep)
        return target

    def _layout_moving_obstacle(self, grid, frame, rng):
        return self._layout_obstacle_in_way(grid, frame, rng)

    def _layout_clutter(self, grid, frame, rng):
        """A walled room (|y| <= 1.2-2 m, x from -1 m to 2 m past the field) with rows of
        cylinders and short bars across it from x = 0.9 m for 2-3 m: each gap along a row,
        to the walls, and between rows drawn from the passage widths, so no way round the
        field. The target lies beyond it."""
        lo, hi = (w * self.costmap.footprint_width for w in self.params.clutter_passages)
        half = rng.uniform(1.2, 2.0)
        x, x_end = 0.9, 0.9 + rng.uniform(2.0, 3.0)
        t = 0.1
        corners = [(-1.0, -half - t / 2), (x_end + 2.0, -half - t / 2)]
        corners += [(x_end + 2.0, half + t / 2), (-1.0, half + t / 2)]
        for a, b in zip(corners, corners[1:] + corners[:1], strict=True):
            fill_segment(grid, *frame.apply(*a), *frame.apply(*b), t)
        while True:
            depth = rng.uniform(0.15, 0.2)  # the row's extent along the way
            if x + depth > x_end:
                break
            for cy, size in _row(2.0 * half, depth, lo, hi, rng):
                centre = frame.apply(x + depth / 2, cy - half)
                if size == depth:
                    fill_disc(grid, *centre, depth / 2)
                else:
                    fill_box(grid, *centre, depth, size, frame.theta)
            x += depth + rng.uniform(lo, hi)
        return (x_end + rng.uniform(0.6, 1.2), rng.uniform(-0.5, 0.5) * half)


def _row(span: float, depth: float, lo: float, hi: float, rng) -> list[tuple[float, float]]:
    """(centre, size) of the obstacles of one clutter row across `span`: cylinders (size
    `depth`) and short bars, each gap (the first and last to the walls) in [lo, hi]; what a
    whole obstacle cannot fill is shared out to the obstacles, which grow into bars."""
    gaps, sizes = [rng.uniform(lo, hi)], []
    while True:
        size = depth if rng.random() < 0.5 else rng.uniform(0.25, 0.45)
        gap = rng.uniform(lo, hi)
        if sum(gaps) + sum(sizes) + size + gap > span:
            break
        sizes.append(size)
        gaps.append(gap)
    if not sizes:  # too narrow for one obstacle: a single gap is the whole row
        return []
    extra = (span - sum(gaps) - sum(sizes)) / len(sizes)
    row, y = [], gaps[0]
    for size, gap in zip(sizes, gaps[1:], strict=True):
        grown = size + extra if extra > 1e-9 else size
        row.append((y + grown / 2, grown))
        y += grown + gap
    return row


@dataclass
class _Frame:
    """Task frame -> world: a rotation by ``theta`` about, and a shift to, (cx, cy)."""

    cx: float
    cy: float
    theta: float

    def apply(self, x: float, y: float) -> tuple[float, float]:
        c, s = math.cos(self.theta), math.sin(self.theta)
        return (self.cx + c * x - s * y, self.cy + s * x + c * y)


def _cell(grid: OccupancyGrid, xy) -> tuple[int, int]:
    row, col = grid.world_to_cell(xy[0], xy[1])
    rows, cols = grid.shape
    if not (0 <= row < rows and 0 <= col < cols):
        raise InfeasibleLayout("point outside the arena")
    return int(row), int(col)


def _heading_at(path: np.ndarray, s: float) -> float:
    a, _ = point_along(path, max(s - 0.1, 0.0))
    b, _ = point_along(path, s + 0.1)
    return math.atan2(b[1] - a[1], b[0] - a[0])
