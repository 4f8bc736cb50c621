"""The paper's test facility: the UNIX maze (four rooms) and an open room, cases C1-C4.

Layout (metres, x right, y up, map 20 x 12 at 0.05 m): the open room fills
y < 6; above it four 5 x 6 m rooms spell U N I X from left to right, each with
its letter drawn as thick wall strokes. Rooms are joined by narrow doorways
(0.85 m; the Jackal is 0.42 x 0.33 m). The open room holds two tables by the
walls, out of the test paths (the paper's open room has tables and chairs).

Cases (paper, "Design of Robot Experiments"):

- C1: room I to room N through the top doorway of their shared wall: up,
  through, and back down, a 180-degree turn. Every obstacle is in the map.
- C2: room I to room X; once the global plan exists a 0.4 m box (a cardboard
  person) is dropped on it (``add_unexpected``); the known map never has it.
- C3: a straight 8 m path in the open room; a pedestrian walks head-on and
  stops 1 m in front of the robot.
- C4: the same path; a pedestrian crosses it perpendicularly at 40 % of its
  length, timed to meet a robot cruising at ``NOMINAL_SPEED``.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import numpy as np

from common.costmap import CostmapParams
from common.geometry import wrap_angle
from common.grid import OccupancyGrid, empty_grid, save_map
from common.gridpath import path_length, point_along
from services.waypoint.global_planner import GlobalPlanner, GlobalPlannerParams
from sim.shapes import border_walls, fill_box, fill_segment
from sim.world import MovingObstacle, World

Pose = tuple[float, float, float]

WIDTH_M, HEIGHT_M, RESOLUTION = 20.0, 12.0, 0.05
WALL_THICKNESS = 0.15
STROKE_THICKNESS = 0.2  # letters: thick enough for the LiDAR to never see through
DOOR_WIDTH = 0.85
LETTER_WIDTH, LETTER_HEIGHT = 1.4, 2.0
MAZE_FLOOR_Y = 6.0  # the wall between the open room (below) and the maze rooms (above)
NOMINAL_SPEED = 0.4  # m/s, a planner's cruise (paper's mean speeds: 0.3-0.36); C4's timing
SHIPPED_MAP = Path(__file__).resolve().parent.parent / "maps" / "unix_maze.yaml"


@dataclass(frozen=True)
class Room:
    name: str
    x0: float
    y0: float
    x1: float
    y1: float

    def contains(self, x: float, y: float) -> bool:
        return self.x0 < x < self.x1 and self.y0 < y < self.y1


@dataclass(frozen=True)
class Door:
    """A gap of ``width`` centred on (x, y) in a wall that runs vertically or horizontally."""

    x: float
    y: float
    vertical_wall: bool
    width: float = DOOR_WIDTH


ROOMS = {
    "U": Room("U", 0.0, MAZE_FLOOR_Y, 5.0, HEIGHT_M),
    "N": Room("N", 5.0, MAZE_FLOOR_Y, 10.0, HEIGHT_M),
    "I": Room("I", 10.0, MAZE_FLOOR_Y, 15.0, HEIGHT_M),
    "X": Room("X", 15.0, MAZE_FLOOR_Y, 20.0, HEIGHT_M),
    "open": Room("open", 0.0, 0.0, WIDTH_M, MAZE_FLOOR_Y),
}
# N is set left of its room's centre so that C1's descent runs in a 1.3 m lane beside it.
LETTER_CENTRES = {"U": (2.5, 9.2), "N": (7.8, 9.2), "I": (12.5, 9.2), "X": (17.5, 9.2)}
DOORS = {
    "U-N": Door(5.0, 7.2, vertical_wall=True),
    "N-I": Door(10.0, 10.9, vertical_wall=True),  # C1: at the top, 0.5 m below the outer wall
    "I-X": Door(15.0, 7.0, vertical_wall=True),  # C2
    "N-open": Door(6.5, MAZE_FLOOR_Y, vertical_wall=False),
}
TABLES = [(2.0, 1.5, 1.2, 0.7), (18.0, 4.5, 1.2, 0.7)]  # (cx, cy, length, width)


def _letter_strokes(letter: str) -> list[tuple[float, float, float, float]]:
    """Stroke segments of a capital letter in a box centred on the origin."""
    w, h = LETTER_WIDTH / 2, LETTER_HEIGHT / 2
    serif = 0.5
    return {
        "U": [(-w, h, -w, -h), (-w, -h, w, -h), (w, -h, w, h)],
        "N": [(-w, -h, -w, h), (-w, h, w, -h), (w, -h, w, h)],
        "I": [(0.0, -h, 0.0, h), (-serif, h, serif, h), (-serif, -h, serif, -h)],
        "X": [(-w, -h, w, h), (-w, h, w, -h)],
    }[letter]


def _wall_with_doors(grid: OccupancyGrid, a: tuple[float, float], b: tuple[float, float]) -> None:
    """An axis-aligned wall from a to b, leaving a gap at every door that lies on it."""
    vertical = a[0] == b[0]
    axis = 1 if vertical else 0
    on_wall = [
        d
        for d in DOORS.values()
        if d.vertical_wall == vertical
        and (d.x if vertical else d.y) == (a[0] if vertical else a[1])
        and min(a[axis], b[axis]) < (d.y if vertical else d.x) < max(a[axis], b[axis])
    ]
    # fill_segment adds half a thickness at each end: pull the ends back so gaps keep their width.
    cuts = [a[axis]]
    for d in sorted(on_wall, key=lambda d: d.y if vertical else d.x):
        c = d.y if vertical else d.x
        cuts += [c - d.width / 2 - WALL_THICKNESS / 2, c + d.width / 2 + WALL_THICKNESS / 2]
    cuts.append(b[axis])
    fixed = a[0] if vertical else a[1]
    for lo, hi in zip(cuts[::2], cuts[1::2], strict=True):
        if vertical:
            fill_segment(grid, fixed, lo, fixed, hi, WALL_THICKNESS)
        else:
            fill_segment(grid, lo, fixed, hi, fixed, WALL_THICKNESS)


def build_unix_maze() -> OccupancyGrid:
    """The facility's known map: walls, doorways, the four letters and the tables."""
    grid = empty_grid(WIDTH_M, HEIGHT_M, RESOLUTION)
    border_walls(grid, WALL_THICKNESS)
    _wall_with_doors(grid, (0.0, MAZE_FLOOR_Y), (WIDTH_M, MAZE_FLOOR_Y))
    for x in (5.0, 10.0, 15.0):
        _wall_with_doors(grid, (x, MAZE_FLOOR_Y), (x, HEIGHT_M))
    for letter, (cx, cy) in LETTER_CENTRES.items():
        for x0, y0, x1, y1 in _letter_strokes(letter):
            fill_segment(grid, cx + x0, cy + y0, cx + x1, cy + y1, STROKE_THICKNESS)
    for cx, cy, length, width in TABLES:
        fill_box(grid, cx, cy, length, width)
    return grid


def save_maze_map(directory: str | Path) -> Path:
    """Write the maze as map_server files ``unix_maze.yaml`` + ``.pgm``; returns the YAML path."""
    return save_map(build_unix_maze(), Path(directory) / "unix_maze.yaml")


@dataclass(frozen=True)
class PathBox:
    """A square box dropped on the global plan once it exists (C2's cardboard person)."""

    size: float = 0.4
    fraction: float = 0.55  # of the path length, from the path's start

    def pose_on(self, path: np.ndarray) -> Pose:
        s = self.fraction * path_length(path)
        (x, y), _ = point_along(path, s)
        (ax, ay), _ = point_along(path, max(s - 0.1, 0.0))
        (bx, by), _ = point_along(path, s + 0.1)
        return float(x), float(y), math.atan2(by - ay, bx - ax)

    def draw(self, grid: OccupancyGrid, path: np.ndarray) -> Pose:
        x, y, heading = self.pose_on(path)
        fill_box(grid, x, y, self.size, self.size, heading)
        return x, y, heading


@dataclass
class Scenario:
    name: str
    map: OccupancyGrid  # the known map: what the costmap's static layer and the planner get
    world_factory: Callable[[], World]  # a fresh World: true obstacles, new pedestrians
    start: Pose
    goal: Pose
    description: str
    unexpected_static: list[PathBox] = field(default_factory=list)  # added once planned (C2)
    swapped: bool = False


def add_unexpected(
    target: World | OccupancyGrid, scenario: Scenario, path: np.ndarray
) -> list[Pose]:
    """Drop the scenario's unexpected obstacles on ``path`` in the true world (never the map).

    Call it once the global plan exists. A World's collision grid is refreshed too.
    Returns the obstacles' poses (x, y, heading of the path there).
    """
    grid = target.grid if isinstance(target, World) else target
    poses = [box.draw(grid, path) for box in scenario.unexpected_static]
    if isinstance(target, World):
        target.static = grid.occupied()
    return poses


def plan_path(
    grid: OccupancyGrid, start: Pose, goal: Pose, costmap: CostmapParams | None = None
) -> np.ndarray:
    """The global plan (N, 2) in world coordinates, from the exact start to the exact goal.

    The waypoint stage's planner on the known map alone, without endpoint tolerance or
    smoothing: the raw cell-centre path, which C2's box is placed on.
    """
    params = GlobalPlannerParams(
        costmap=costmap or CostmapParams(), endpoint_tolerance=0.0, smoothing_window=1
    )
    plan = GlobalPlanner(grid, params).plan(start[:2], goal[:2])
    if not plan.ok or len(plan.points) < 2:
        raise ValueError(f"no global path from {start[:2]} to {goal[:2]} ({plan.status})")
    return plan.points


def _fresh_world(grid: OccupancyGrid, pedestrians: list[MovingObstacle]) -> World:
    return World(grid.copy(), [copy.deepcopy(p) for p in pedestrians])


class _Line:
    """Coordinates along (s) and to the left of (d) the straight line from start to goal."""

    def __init__(self, start: Pose, goal: Pose):
        self.x, self.y = start[0], start[1]
        self.length = math.hypot(goal[0] - start[0], goal[1] - start[1])
        self.ux, self.uy = (goal[0] - start[0]) / self.length, (goal[1] - start[1]) / self.length

    def at(self, s: float, d: float = 0.0) -> tuple[float, float]:
        return (self.x + s * self.ux - d * self.uy, self.y + s * self.uy + d * self.ux)


def _head_on_pedestrian(line: _Line) -> MovingObstacle:
    """Walks from 1 m beyond the goal down the path and stops 1 m in front of the robot."""
    x, y = line.at(line.length + 1.0)
    return MovingObstacle(
        x, y, 0.25, 0.5, [line.at(-1.0)], stop_distance=1.0, name="head_on_pedestrian"
    )


def _crossing_pedestrian(line: _Line, side: float = 2.5, speed: float = 0.55) -> MovingObstacle:
    """Crosses the path at 40 % from the right, reaching it when a cruising robot does."""
    s_cross = 0.4 * line.length
    delay = s_cross / NOMINAL_SPEED - side / speed
    x, y = line.at(s_cross, -side)
    return MovingObstacle(
        x, y, 0.25, speed, [line.at(s_cross, side)], start_delay=delay, name="crossing_pedestrian"
    )


_CASES = {
    "c1": (
        (10.9, 7.2, math.pi / 2),
        (9.2, 7.2, -math.pi / 2),
        "C1: room I to room N through a narrow doorway, turning 180 degrees; obstacles all known.",
    ),
    "c2": (
        (13.5, 7.0, 0.0),
        (19.0, 7.0, 0.0),
        "C2: room I to room X; a 0.4 m box is dropped on the global plan after it is made.",
    ),
    "c3": (
        (6.0, 3.0, 0.0),
        (14.0, 3.0, 0.0),
        "C3: straight 8 m path in the open room; a pedestrian walks head-on and stops in front.",
    ),
    "c4": (
        (6.0, 3.0, 0.0),
        (14.0, 3.0, 0.0),
        "C4: straight 8 m path in the open room; a pedestrian crosses it perpendicularly.",
    ),
}
CASES = tuple(_CASES)


def _reverse(pose: Pose) -> Pose:
    return (pose[0], pose[1], wrap_angle(pose[2] + math.pi))


def make_scenario(name: str, swap: bool = False) -> Scenario:
    """Case ``c1``..``c4``; ``swap`` exchanges start and goal (the paper swaps half of C1/C2)."""
    key = name.lower()
    if key not in _CASES:
        raise ValueError(f"unknown scenario {name!r}; expected one of {', '.join(CASES)}")
    start, goal, description = _CASES[key]
    if swap:
        start, goal = _reverse(goal), _reverse(start)
    known = build_unix_maze()
    line = _Line(start, goal)
    pedestrians = {"c3": [_head_on_pedestrian(line)], "c4": [_crossing_pedestrian(line)]}
    # The box stays at the same spot whichever way the robot travels.
    unexpected = [PathBox(fraction=0.45 if swap else 0.55)] if key == "c2" else []
    return Scenario(
        name=key,
        map=known,
        world_factory=partial(_fresh_world, known, pedestrians.get(key, [])),
        start=start,
        goal=goal,
        description=description + (" (start and goal swapped)" if swap else ""),
        unexpected_static=unexpected,
        swapped=swap,
    )
