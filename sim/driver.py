"""Simulated robots in real time on one shared world: a fleet in one process.

`SimWorld` owns a `sim.world.World` and a physics thread that, every
1/physics_hz s of wall time, advances the moving obstacles and every robot
through the simulator core (`sim.core.step`: diff-drive kinematics under the
robot's `DriveLimits`, contacts) and, at the LiDAR rate, casts every robot's
scan. Robots are in `World.robots`, so each sees the others in its scans. Each
robot is a `SimRobot`, a `Driver`.

Odometry is ground truth (the simulated odom frame is the map frame, no drift).
A robot that collides is stopped where it was just before the contact and
ignores commands from then on; the collision is recorded.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from common.grid import OccupancyGrid, empty_grid
from common.robot import DriveLimits, LidarParams, ScanGeometry
from robot_agent.drivers.base import Driver, GoalPose, OdomReading, SensorFrame
from sim import core as sim_core
from sim.core import Body
from sim.kinematics import RobotState
from sim.lidar import Lidar
from sim.scenarios.crossing import crossing_world
from sim.scenarios.unix_maze import CASES, add_unexpected, make_scenario, plan_path
from sim.shapes import border_walls
from sim.world import Contact, World

log = logging.getLogger(__name__)

Pose = tuple[float, float, float]
CROSSING = "crossing"  # robots crossing one another's paths in one room (sim.scenarios.crossing)

SCENARIOS = (*CASES, "open", CROSSING)
OPEN_ROOM_M = (12.0, 8.0)  # "open": an empty walled room, start and goal 8 m apart
OPEN_START: Pose = (2.0, 4.0, 0.0)
OPEN_GOAL: Pose = (10.0, 4.0, 0.0)
PHYSICS_HZ = 50.0
MAX_PHYSICS_DT = 0.1  # a stalled process must not teleport robots through walls
FLEET_SPACING = 0.6  # m between robot centres, more than the Jackal's 0.54 m diagonal
# Fleet placement: lateral slots 0, +1, -1, +2, ... then rows further behind the start.
LATERAL_SLOTS = (0, 1, -1, 2, -2, 3, -3)
ROWS = 4


@dataclass(frozen=True)
class TrajectoryPoint:
    """One physics tick of a robot: robot clock, pose, velocities and the agent's state."""

    t: float
    x: float
    y: float
    yaw: float
    v: float
    w: float
    state: str


@dataclass(frozen=True)
class Collision:
    t: float
    x: float
    y: float
    yaw: float


class SimRobot(Driver):
    """One simulated robot. Its state is guarded by the world's lock."""

    def __init__(
        self,
        robot_id: str,
        start: Pose,
        goal: GoalPose | None,
        sim: SimWorld,
        limits: DriveLimits,
        rng: np.random.Generator,
    ) -> None:
        self.robot_id = robot_id
        self.limits = limits
        self._sim = sim
        self._goal = goal
        self._body = Body(RobotState(*start), limits)
        self._agent_state = "idle"
        self._frame: SensorFrame | None = None
        self._frames_made = 0
        self._frames_read = 0
        self._collision: Collision | None = None
        self._trajectory: list[TrajectoryPoint] = []
        self._rng = rng  # LiDAR noise, when LidarParams.range_noise_std > 0

    # -- Driver ----------------------------------------------------------------------------
    def read_scan(self, timeout: float) -> SensorFrame | None:
        with self._sim.changed:
            fresh = self._sim.changed.wait_for(
                lambda: self._frames_made > self._frames_read or self._sim.closed, timeout
            )
            if not fresh or self._frames_made == self._frames_read:
                return None
            self._frames_read = self._frames_made
            return self._frame

    def read_odom(self) -> OdomReading:
        with self._sim.changed:
            return self._odom(self._sim.clock())

    def apply(self, v: float, w: float, state: str) -> None:
        with self._sim.changed:
            self._body.command = (float(v), float(w))
            self._agent_state = state

    def goal(self) -> GoalPose | None:
        return self._goal

    # -- inspection ------------------------------------------------------------------------
    @property
    def pose(self) -> Pose:
        with self._sim.changed:
            return self._body.pose

    @property
    def velocity(self) -> tuple[float, float]:
        with self._sim.changed:
            return (self._body.state.v, self._body.state.w)

    @property
    def collision(self) -> Collision | None:
        with self._sim.changed:
            return self._collision

    def trajectory(self) -> list[TrajectoryPoint]:
        with self._sim.changed:
            return list(self._trajectory)

    # -- physics (called by SimWorld with its lock held) -----------------------------------
    def _collide(self, contact: Contact, now: float) -> None:
        """Park the robot where it touched: it ignores commands from now on."""
        self._collision = Collision(now, contact.x, contact.y, contact.yaw)
        log.warning("robot %s collided at (%.2f, %.2f)", self.robot_id, contact.x, contact.y)

    def _record(self, now: float) -> None:
        s = self._body.state
        self._trajectory.append(TrajectoryPoint(now, s.x, s.y, s.yaw, s.v, s.w, self._agent_state))

    def _sense(self, now: float, lidar: Lidar, geometry: ScanGeometry) -> None:
        ranges = sim_core.scan(self._sim.world, lidar, self.robot_id, self._body.pose, self._rng)
        self._frame = SensorFrame(now, ranges, geometry, self._odom(now))
        self._frames_made += 1

    def _odom(self, now: float) -> OdomReading:
        s = self._body.state
        return OdomReading(now, s.x, s.y, s.yaw, s.v, s.w)


class SimWorld:
    """A world shared by simulated robots, stepped in real time by its own thread."""

    def __init__(
        self,
        world: World,
        placements: dict[str, tuple[Pose, GoalPose | None]],
        known_map: OccupancyGrid | None = None,
        limits: DriveLimits | None = None,
        lidar: LidarParams | None = None,
        physics_hz: float = PHYSICS_HZ,
        seed: int = 0,
    ) -> None:
        if physics_hz <= 0:
            raise ValueError(f"physics_hz must be positive, got {physics_hz}")
        self.world = world
        self.known_map = known_map if known_map is not None else world.grid
        self.physics_hz = physics_hz
        self.clock = time.monotonic  # the robot clock: stamps are compared with it
        self.changed = threading.Condition()  # guards every robot; notified on each scan
        self.closed = False
        self._lidar = Lidar(lidar)
        self._geometry = self._lidar.params.geometry
        self._scan_period = 1.0 / self._lidar.params.rate_hz
        self._since_scan = self._scan_period  # the first step takes a scan
        limits = limits or DriveLimits()
        self.robots: dict[str, SimRobot] = {}
        for index, (robot_id, (start, goal)) in enumerate(placements.items()):
            rng = np.random.default_rng([seed, index])
            self.robots[robot_id] = SimRobot(robot_id, start, goal, self, limits, rng)
            world.robots[robot_id] = start
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @classmethod
    def from_scenario(
        cls,
        name: str,
        robots: int = 1,
        robot_ids: Sequence[str] | None = None,
        *,
        spacing: float = FLEET_SPACING,
        **kwargs,
    ) -> SimWorld:
        """Case "c1".."c4" of the UNIX maze, "open" (an empty 12 x 8 m room), or "crossing"
        (up to 4 robots crossing one another's paths in that room, a pedestrian walking
        across: each robot has its own start and goal there).

        Robots are named `robot_ids` (default r1..rN). The first starts at the
        scenario's start; the others beside it, then in rows behind, `spacing`
        apart and clear of every obstacle. Each goal is the scenario's goal
        moved by the same offset when that spot is free, else the goal itself.
        Keyword arguments go to the constructor (limits, lidar, physics_hz, seed).
        """
        ids = list(robot_ids) if robot_ids is not None else [f"r{k + 1}" for k in range(robots)]
        if not ids or len(set(ids)) != len(ids):
            raise ValueError(f"need at least one robot and unique ids, got {ids}")
        if name.lower() == CROSSING:
            world, known_map, paths = crossing_world(len(ids))
            placements = {
                rid: (start, GoalPose(*goal)) for rid, (start, goal) in zip(ids, paths, strict=True)
            }
            return cls(world, placements, known_map, **kwargs)
        world, known_map, start, goal = _scenario_world(name)
        placements = _place_fleet(world, start, goal, ids, spacing)
        return cls(world, placements, known_map, **kwargs)

    def robot(self, robot_id: str) -> SimRobot:
        return self.robots[robot_id]

    def step(self, dt: float, now: float | None = None) -> None:
        """Advance everything by `dt` s, ending at robot time `now`; takes the scans due."""
        now = self.clock() if now is None else now
        with self.changed:
            moving = {rid: r._body for rid, r in self.robots.items() if r._collision is None}
            for robot_id, contact in sim_core.step(self.world, moving, dt).items():
                self.robots[robot_id]._collide(contact, now)
            for robot in self.robots.values():
                robot._record(now)
            self._since_scan += dt
            if self._since_scan >= self._scan_period:
                # Keep the phase, but never owe more than one scan after a stall.
                self._since_scan = min(self._since_scan - self._scan_period, self._scan_period)
                for robot in self.robots.values():
                    robot._sense(now, self._lidar, self._geometry)
                self.changed.notify_all()

    def start(self) -> SimWorld:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="sim-physics", daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        with self.changed:
            self.closed = True
            self.changed.notify_all()  # release readers blocked in read_scan

    def __enter__(self) -> SimWorld:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _run(self) -> None:
        period = 1.0 / self.physics_hz
        last = self.clock()
        next_tick = last + period
        while not self._stop.wait(max(0.0, next_tick - self.clock())):
            now = self.clock()
            self.step(min(now - last, MAX_PHYSICS_DT), now)
            last = now
            next_tick += period
            if next_tick <= now:  # behind schedule: skip ticks rather than rush them
                next_tick = now + period


def _scenario_world(name: str) -> tuple[World, OccupancyGrid, Pose, Pose]:
    """The true world, the known map, start and goal of a scenario."""
    key = name.lower()
    if key == "open":
        grid = empty_grid(*OPEN_ROOM_M, 0.05)
        border_walls(grid, 0.15)
        return World(grid.copy()), grid, OPEN_START, OPEN_GOAL
    if key not in CASES:
        raise ValueError(f"unknown scenario {name!r}; expected one of {', '.join(SCENARIOS)}")
    scenario = make_scenario(key)
    world = scenario.world_factory()
    if scenario.unexpected_static:
        # C2's box goes on the plan the edge will make; the known map never has it.
        add_unexpected(world, scenario, plan_path(scenario.map, scenario.start, scenario.goal))
    return world, scenario.map, scenario.start, scenario.goal


def _place_fleet(
    world: World, start: Pose, goal: Pose, ids: list[str], spacing: float
) -> dict[str, tuple[Pose, GoalPose]]:
    x, y, yaw = start
    forward = (math.cos(yaw), math.sin(yaw))
    left = (-forward[1], forward[0])
    placements: dict[str, tuple[Pose, GoalPose]] = {}
    slots = iter([(lat, row) for row in range(ROWS) for lat in LATERAL_SLOTS])
    for robot_id in ids:
        for lateral, row in slots:
            dx = spacing * (lateral * left[0] - row * forward[0])
            dy = spacing * (lateral * left[1] - row * forward[1])
            pose = (x + dx, y + dy, yaw)
            if not world.collides(*pose, world.occupancy()):
                break
        else:
            raise ValueError(f"no free start for robot {robot_id!r} near {start[:2]}")
        world.robots[robot_id] = pose  # later robots must stay clear of this one
        shifted = (goal[0] + dx, goal[1] + dy, goal[2])
        goal_pose = shifted if not world.collides(*shifted) else goal
        placements[robot_id] = (pose, GoalPose(*goal_pose))
    world.robots.clear()  # SimWorld puts them back as it creates the robots
    return placements
