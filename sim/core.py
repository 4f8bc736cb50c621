"""The simulator core: robots driven through the world in substeps, with contacts and LiDAR.

Every simulation in the project advances time through `step`: the closed loop of the
paper's test cases (`sim.runner`), the real-time driver the robot agent runs against
(`sim.driver`) and the training environment (`training.env`). What happens at a
contact differs between them (the paper removes an unexpected obstacle the robot hit,
training ends the episode, the real-time driver parks the robot), so `step` reports
contacts and each caller applies its own rule.

Within one step of `dt`, each of `substeps` substeps places every robot in the world
where it is (moving obstacles react to it), moves the obstacles, then moves each robot
one substep along its command within its drive limits. A robot whose next pose would
touch something stays where it was, stopped, and moves no further in this step; once
every robot has made contact the step ends there.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from common.robot import DriveLimits
from sim.kinematics import RobotState
from sim.kinematics import step as drive
from sim.lidar import Lidar
from sim.world import Contact, World

SUBSTEPS = 4  # kinematics and contacts checked 4 times per 0.2-s tick: 2.5 cm at 0.5 m/s


@dataclass
class Body:
    """A simulated robot: its state, the (v, w) command it tracks and its limits.

    `margin`: the footprint grown by this much on every side counts as a contact
    (training only; contact itself is 0)."""

    state: RobotState
    limits: DriveLimits
    command: tuple[float, float] = (0.0, 0.0)
    margin: float = 0.0

    @property
    def pose(self) -> tuple[float, float, float]:
        return (self.state.x, self.state.y, self.state.yaw)


def step(
    world: World, bodies: Mapping[str, Body], dt: float, substeps: int = SUBSTEPS
) -> dict[str, Contact]:
    """Advance the world and every body by `dt`; the contacts made, by robot id."""
    h = dt / substeps
    contacts: dict[str, Contact] = {}
    for _ in range(substeps):
        for robot_id, body in bodies.items():
            world.robots[robot_id] = body.pose
        world.step(h)
        for robot_id, body in bodies.items():
            if robot_id in contacts:
                continue
            moved = drive(body.state, *body.command, h, body.limits, substeps=1)[-1]
            contact = world.contact(moved.x, moved.y, moved.yaw, body.margin, robot_id)
            if contact is None:
                body.state = moved
                continue
            contacts[robot_id] = contact
            body.state = RobotState(*body.pose)  # stopped where it was
        if len(contacts) == len(bodies):
            break
    for robot_id, body in bodies.items():
        world.robots[robot_id] = body.pose
    return contacts


def scan(
    world: World,
    lidar: Lidar,
    robot_id: str,
    pose: tuple[float, float, float],
    rng: np.random.Generator | None = None,
    occupied: np.ndarray | None = None,
) -> np.ndarray:
    """The ranges `robot_id`'s LiDAR reads at `pose`: walls, moving obstacles and the other
    robots (`occupied`: that grid, if the caller has made it already)."""
    if occupied is None:
        occupied = world.occupancy(exclude_robot=robot_id)
    return lidar.cast(occupied, world.resolution, world.origin, *pose, rng)
