"""The simulator core: every robot advanced in substeps, contacts reported, nobody overlaps."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.grid import empty_grid
from common.robot import DriveLimits, LidarParams
from sim import core
from sim.core import Body
from sim.kinematics import RobotState
from sim.lidar import Lidar
from sim.shapes import border_walls
from sim.world import MovingObstacle, World

LIMITS = DriveLimits()


def room(obstacles=None) -> World:
    grid = empty_grid(6.0, 4.0, 0.05)
    border_walls(grid, 0.1)
    return World(grid, obstacles)


def drive(world: World, bodies: dict[str, Body], seconds: float, dt: float = 0.2) -> dict:
    """Step until `seconds` have passed; the first contact of each robot."""
    first: dict = {}
    for _ in range(round(seconds / dt)):
        for robot_id, contact in core.step(world, bodies, dt).items():
            first.setdefault(robot_id, contact)
    return first


def test_a_robot_driving_into_a_wall_stops_short_of_it_and_is_told_so():
    world = room()
    body = Body(RobotState(1.0, 2.0, math.pi), LIMITS, (0.5, 0.0))
    contacts = drive(world, {"r1": body}, 4.0)
    assert contacts["r1"].kind == "static"
    assert body.state.v == 0.0 and body.state.w == 0.0
    # Where it stands it touches nothing; the pose it was refused was inside the wall.
    assert world.contact(*body.pose, robot_id="r1") is None
    assert world.collides(contacts["r1"].x, contacts["r1"].y, contacts["r1"].yaw)
    assert 0.1 < body.state.x - 0.21 < 0.1 + 0.03  # within one substep of the wall


def test_two_robots_driving_at_each_other_both_stop_without_overlapping():
    world = room()
    a = Body(RobotState(2.0, 2.0, 0.0), LIMITS, (0.5, 0.0))
    b = Body(RobotState(4.0, 2.0, math.pi), LIMITS, (0.5, 0.0))
    contacts = drive(world, {"a": a, "b": b}, 4.0)
    assert contacts["a"].kind == contacts["b"].kind == "robot"
    gap = b.state.x - a.state.x
    assert 0.42 <= gap < 0.42 + 0.06  # bodies 0.42 m long: touching, not overlapping
    assert world.robots["a"] == a.pose and world.robots["b"] == b.pose


def test_a_pedestrian_hit_is_named_in_the_contact():
    walker = MovingObstacle(3.0, 2.0, radius=0.25, speed=0.0)
    world = room([walker])
    body = Body(RobotState(1.5, 2.0, 0.0), LIMITS, (0.5, 0.0))
    contacts = drive(world, {"r1": body}, 4.0)
    assert contacts["r1"].kind == "obstacle" and contacts["r1"].obstacle is walker
    assert math.hypot(body.state.x - 3.0, body.state.y - 2.0) >= 0.25 + 0.21 - 1e-9


def test_a_pedestrian_sees_the_robot_where_it_is_within_the_step():
    # It stops for a robot closer than 1 m in front of it; 1.1 m apart, both closing in at
    # 0.5 m/s: after three of the four substeps they are 0.95 m apart and it stands.
    walker = MovingObstacle(3.6, 2.0, speed=0.5, waypoints=[(0.5, 2.0)], stop_distance=1.0)
    world = room([walker])
    body = Body(RobotState(2.5, 2.0, 0.0, v=0.5), LIMITS, (0.5, 0.0))
    core.step(world, {"r1": body}, 0.2)
    assert body.state.x == pytest.approx(2.6)
    assert walker.x == pytest.approx(3.6 - 3 * 0.5 * 0.05)  # a robot seen at 2.5 all along: 3.5


def test_a_margin_counts_as_contact_earlier():
    near = Body(RobotState(0.1 + 0.21 + 0.05, 2.0, 0.0), LIMITS, (0.0, 0.0), margin=0.08)
    far = Body(RobotState(3.0, 2.0, 0.0), LIMITS, (0.0, 0.0), margin=0.08)
    world = room()
    assert core.step(world, {"near": near}, 0.2)["near"].kind == "static"
    assert core.step(world, {"far": far}, 0.2) == {}


def test_a_scan_sees_the_other_robots_but_not_itself():
    world = room()
    world.robots["other"] = (3.0, 2.0, 0.0)
    lidar = Lidar(LidarParams(beams=360))
    ranges = core.scan(world, lidar, "me", (2.0, 2.0, 0.0))
    ahead = ranges[np.argmin(np.abs(lidar.angles))]
    assert abs(ahead - (1.0 - 0.21)) <= 0.05 + 1e-6  # its back (to a cell), not the wall
    world.robots["me"] = (2.0, 2.0, 0.0)
    assert np.array_equal(core.scan(world, lidar, "me", (2.0, 2.0, 0.0)), ranges)
