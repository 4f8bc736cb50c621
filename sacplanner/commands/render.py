"""``sacplanner render``: pictures of a scenario as the planner sees it.

Writes ``world.png`` (map, robot footprint, LiDAR rays and hits, global path,
waypoint, goal, pedestrians), ``costmap.png`` (the local 8 m costmap, updated
from the simulated scans over the static map), ``polar.png`` (the polar state)
and ``overview.png`` (the three side by side). The robot holds its start pose;
``--steps`` advances the world (pedestrians) by that many scan periods first,
every scan going into the costmap as it would on the robot.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from common.costmap import CostmapGrid, CostmapParams, LayeredCostmap
from common.grid import OccupancyGrid
from common.gridpath import point_along
from common.polar import StateBuilder
from sim.lidar import Lidar
from sim.render import PATH, PEDESTRIAN, WAYPOINT, WorldCanvas, costmap_image, state_image
from sim.scenarios.training import TrainingScenarioGenerator
from sim.scenarios.unix_maze import CASES, add_unexpected, make_scenario, plan_path
from sim.world import World

ROBOT_ID = "robot"
WAYPOINT_DISTANCE = 2.5  # m along the global path, as the waypoint generator places it
WORLD_SCALE = 50  # pixels per metre in world.png
COSTMAP_SCALE = 4
POLAR_SCALE = 8
PANEL_HEIGHT = 480
GOAL = (30, 150, 30)
WINDOW = (140, 140, 140)


@dataclass
class Snapshot:
    """What is drawn: the true world, the known map, the robot's pose and its targets."""

    title: str
    known: OccupancyGrid
    world: World
    pose: tuple[float, float, float]
    goal: tuple[float, float]
    waypoint: tuple[float, float]
    path: np.ndarray | None
    caption: str = ""


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "render", help="draw a scenario: world, local costmap and polar state as PNGs"
    )
    parser.add_argument("--scenario", choices=[*CASES, "train"], default="c1")
    parser.add_argument("--seed", type=int, default=0, help="training episode seed (train)")
    parser.add_argument(
        "--steps", type=_non_negative, default=0, help="scan periods to simulate first"
    )
    parser.add_argument("--swap", action="store_true", help="exchange start and goal (c1-c4)")
    parser.add_argument("--out", type=Path, default=Path("runs/render"), help="output folder")
    parser.set_defaults(func=run)


def _non_negative(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError("must be >= 0")
    return value


def run(args: argparse.Namespace) -> int:
    snap = _training_snapshot(args.seed) if args.scenario == "train" else _maze_snapshot(args)
    lidar = Lidar()
    dt = 1.0 / lidar.params.rate_hz
    costmap = LayeredCostmap(CostmapParams(), static_map=snap.known)
    rng = np.random.default_rng(args.seed)
    for k in range(args.steps + 1):
        if k:
            snap.world.step(dt)
        ranges, local = _scan_into(costmap, lidar, snap, rng)
    x, y, yaw = snap.pose
    state = StateBuilder().build(local, x, y, yaw, *snap.waypoint)
    images = {
        "world": _world_image(snap, lidar, ranges, costmap),
        "costmap": costmap_image(local, COSTMAP_SCALE),
        "polar": state_image(state.image, POLAR_SCALE),
    }
    images["overview"] = _overview(
        [
            (f"{snap.title}  t={snap.world.time:.1f} s", images["world"]),
            ("local costmap (8 m)", images["costmap"]),
            ("polar state (rows: angle, cols: range)", images["polar"]),
        ],
        snap.caption,
    )
    args.out.mkdir(parents=True, exist_ok=True)
    for name, rgb in images.items():
        path = args.out / f"{name}.png"
        if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
            raise SystemExit(f"cannot write {path}")
        print(path)
    return 0


def _maze_snapshot(args: argparse.Namespace) -> Snapshot:
    scenario = make_scenario(args.scenario, swap=args.swap)
    world = scenario.world_factory()
    path = plan_path(scenario.map, scenario.start, scenario.goal)
    add_unexpected(world, scenario, path)  # after planning, as in C2
    waypoint, _ = point_along(path, WAYPOINT_DISTANCE)
    return Snapshot(
        scenario.name.upper() + (" swapped" if scenario.swapped else ""),
        scenario.map,
        world,
        scenario.start,
        scenario.goal[:2],
        (float(waypoint[0]), float(waypoint[1])),
        path,
        scenario.description,
    )


def _training_snapshot(seed: int) -> Snapshot:
    episode = TrainingScenarioGenerator().sample("train", seed, 0)
    return Snapshot(
        f"train {episode.family} (seed {seed})",
        episode.known_map,
        episode.world,
        episode.start,
        tuple(float(v) for v in episode.path[-1]),
        episode.waypoint,
        episode.path,
        f"Training layout '{episode.family}': waypoint {episode.path_length:.1f} m along the path.",
    )


def _scan_into(
    costmap: LayeredCostmap, lidar: Lidar, snap: Snapshot, rng: np.random.Generator
) -> tuple[np.ndarray, CostmapGrid]:
    x, y, yaw = snap.pose
    world = snap.world
    world.robots[ROBOT_ID] = snap.pose  # pedestrians react to the robot (C3 stops)
    ranges = lidar.cast(
        world.occupancy(exclude_robot=ROBOT_ID), world.resolution, world.origin, x, y, yaw, rng
    )
    p = lidar.params
    local = costmap.update(
        ranges, p.angle_min, p.angle_increment, p.range_min, p.range_max, x, y, yaw
    )
    return ranges, local


def _world_image(
    snap: Snapshot, lidar: Lidar, ranges: np.ndarray, costmap: LayeredCostmap
) -> np.ndarray:
    world = snap.world
    canvas = WorldCanvas(
        world.occupancy(exclude_robot=ROBOT_ID), world.resolution, world.origin, WORLD_SCALE
    )
    ox, oy = costmap.origin
    w, h = costmap.params.width_m, costmap.params.height_m
    cv2.rectangle(canvas.image, canvas.px(ox, oy + h), canvas.px(ox + w, oy), WINDOW, 1)
    if snap.path is not None:
        canvas.polyline(snap.path, PATH)
    x, y, yaw = snap.pose
    canvas.rays(x, y, yaw, lidar.angles, ranges)
    for ob in world.obstacles:
        canvas.disc(ob.x, ob.y, ob.radius, PEDESTRIAN)
    canvas.marker(*snap.goal, GOAL, size=0.15)
    canvas.marker(*snap.waypoint, WAYPOINT)
    canvas.robot(x, y, yaw, world.footprint.length, world.footprint.width)
    return canvas.image


def _overview(
    panels: list[tuple[str, np.ndarray]], caption: str, gap: int = 12, title_h: int = 36
) -> np.ndarray:
    """Panels scaled to one height, side by side, each under its title, above a caption."""
    columns = []
    for title, rgb in panels:
        width = int(round(rgb.shape[1] * PANEL_HEIGHT / rgb.shape[0]))
        body = cv2.resize(rgb, (width, PANEL_HEIGHT), interpolation=cv2.INTER_NEAREST)
        head = np.full((title_h, width, 3), 255, np.uint8)
        cv2.putText(head, title, (4, 25), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
        columns += [
            np.vstack([head, body]),
            np.full((title_h + PANEL_HEIGHT, gap, 3), 255, np.uint8),
        ]
    row = np.hstack(columns[:-1])
    foot = np.full((title_h, row.shape[1], 3), 255, np.uint8)
    cv2.putText(foot, caption, (4, 25), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (60, 60, 60), 1, cv2.LINE_AA)
    return np.vstack([row, foot])
