"""The closed loop, in-process: world -> LiDAR scan + odometry -> costmap stage ->
waypoint stage -> planner (inference stage) -> kinematics, one tick every 0.2 s.

The stages are the deployment's own objects and exchange the deployment's own
messages, so what this loop measures is what the distributed system would do
with zero network latency. As in the paper, a collision with an obstacle that is
not in the map (the C2 box, a pedestrian) removes that obstacle so the run can
still reach its goal; a collision with the map itself aborts the run.

With a ``shield`` the robot agent's on-board safety shield filters every command
against the tick's raw scan before it is driven, as on the deployed robot; without
one the planner drives alone (the paper's experiment).

With ``recoveries`` the edge's goal supervisor follows the goal as deployed
(services.goal_outcome): progress checked against the shield's verdicts, recoveries in
order while stuck (the robot-side motions run by the robot agent's own
``robot_agent.recovery.RecoveryMotion``, through the shield), and a goal it aborts ends
the run (``aborted = "goal_aborted"``, the reason in ``goal_reason``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from common.costmap import CostmapParams
from common.grid import OCCUPIED_THRESHOLD
from common.gridpath import path_length
from common.messages import (
    RECOVERY_PLANNER_PREFIX,
    Goal,
    LaserScan,
    Odometry,
    ShieldVerdict,
    VelocityCommand,
)
from common.robot import CONTROL_PERIOD_S, DriveLimits, LidarParams
from robot_agent.recovery import RecoveryMotion, RecoveryMotionParams
from robot_agent.shield import planner_verdict
from services.costmap.stage import CostmapStage
from services.goal_outcome import GoalParams, GoalSupervisor, review_goal
from services.inference.planners.base import LocalPlanner
from services.inference.registry import make_planner
from services.inference.stage import InferenceStage
from services.waypoint.stage import WaypointStage
from sim import core as sim_core
from sim.core import Body
from sim.kinematics import RobotState
from sim.lidar import Lidar
from sim.scenarios.unix_maze import Scenario, add_unexpected
from sim.world import Contact, World

ROBOT_ID = "r1"


class CommandFilter(Protocol):
    """The robot's on-board last check of a command against the newest scan (the agent's
    `robot_agent.shield.SafetyShield` is one): returns the command to drive and a state,
    "clear" when it left the command alone; `recovering`: a recovery motion's command."""

    def set_scan(self, scan: LaserScan) -> None: ...

    def filter(self, v: float, w: float, recovering: bool = False) -> tuple[float, float, str]: ...


@dataclass
class Tick:
    t: float
    x: float
    y: float
    yaw: float
    v: float
    w: float
    v_cmd: float
    w_cmd: float
    front: float  # nearest obstacle within +-pi/4 of the yaw, m
    waypoint: tuple[float, float]


@dataclass
class RunResult:
    scenario: str
    planner: str
    swapped: bool
    seed: int
    ticks: list[Tick] = field(default_factory=list)
    collisions: list[tuple[float, float, str]] = field(default_factory=list)  # x, y, what
    reached: bool = False
    aborted: str | None = None  # "map_collision" | "timeout" | "goal_aborted" | None
    plan_length: float = 0.0
    obstacle_trace: list[tuple[float, float, float]] = field(default_factory=list)  # x, y, r
    unexpected: list[tuple[float, float, float]] = field(default_factory=list)
    shield_ticks: int = 0  # ticks where the shield slowed or stopped the planner's command
    recoveries: list[str] = field(default_factory=list)  # recoveries run, in order
    goal_reason: str = ""  # why the goal supervisor aborted the goal

    @property
    def time(self) -> float:
        return self.ticks[-1].t if self.ticks else 0.0

    @property
    def distance(self) -> float:
        return path_length(np.array([(k.x, k.y) for k in self.ticks]))

    def metrics(self, dt: float) -> dict:
        v = np.array([k.v for k in self.ticks])
        w = np.array([k.w for k in self.ticks])
        acc = np.diff(v) / dt if len(v) > 1 else np.zeros(0)
        jerk = np.diff(acc) / dt if len(acc) > 1 else np.zeros(0)
        success = self.reached and self.aborted is None
        spl = (self.plan_length / max(self.distance, self.plan_length)) if success else 0.0
        return {
            "time": self.time,
            "distance": self.distance,
            "speed": self.distance / self.time if self.time > 0 else 0.0,
            "collisions": len(self.collisions),
            "collided": bool(self.collisions),
            "reached": self.reached,
            "aborted": self.aborted,
            "rms_jerk": float(np.sqrt(np.mean(jerk**2))) if len(jerk) else 0.0,
            "mean_abs_dw": float(np.mean(np.abs(np.diff(w)))) if len(w) > 1 else 0.0,
            "reversing_s": float(np.sum(v < -0.01) * dt),
            "spl": spl,
            "shield_s": self.shield_ticks * dt,
        }


class ClosedLoop:
    def __init__(
        self,
        scenario: Scenario,
        planner: LocalPlanner,
        seed: int = 0,
        dt: float = CONTROL_PERIOD_S,
        max_time: float = 120.0,
        limits: DriveLimits | None = None,
        lidar: LidarParams | None = None,
        costmap: CostmapParams | None = None,
        pose_jitter: float = 0.05,
        range_noise: float = 0.01,
        shield: CommandFilter | None = None,
        recoveries: GoalParams | None = None,
        recovery_motion: RecoveryMotionParams | None = None,
    ):
        self.scenario, self.planner, self.seed = scenario, planner, seed
        self.shield = shield
        self.dt, self.max_time = dt, max_time
        self.limits = limits or DriveLimits()
        self.rng = np.random.default_rng(seed)
        lp = (lidar or LidarParams()).model_copy(update={"range_noise_std": range_noise})
        self.lidar = Lidar(lp)
        self.costmap_stage = CostmapStage(costmap, scenario.map)
        self.waypoint_stage = WaypointStage(scenario.map)
        planners = {planner.name: planner}
        self.goals: GoalSupervisor | None = None
        if recoveries is not None:
            planners.setdefault("sp", make_planner("sp"))  # for the sp_handoff recovery
            self.goals = GoalSupervisor(
                recoveries,
                clear_obstacles=self.costmap_stage.forget,
                request_replan=self.waypoint_stage.request_replan,
            )
        self.inference = InferenceStage(planners, planner.name)
        self._verdict: ShieldVerdict = "clear"  # the shield's on the last tick's command
        self.world: World = scenario.world_factory()
        self.motion = RecoveryMotion(recovery_motion, self.limits, self.world.footprint)
        sx, sy, syaw = scenario.start
        j = pose_jitter
        self.robot = RobotState(
            sx + self.rng.uniform(-j, j),
            sy + self.rng.uniform(-j, j),
            syaw + self.rng.uniform(-j, j),
        )
        self._pristine = self.world.grid.data.copy()  # to remove a hit unexpected obstacle

    def _messages(self, seq: int, t: float, occ: np.ndarray) -> tuple[LaserScan, Odometry]:
        r = self.robot
        ranges = sim_core.scan(self.world, self.lidar, ROBOT_ID, (r.x, r.y, r.yaw), self.rng, occ)
        scan = self.lidar.params.to_laserscan(ROBOT_ID, seq, t, ranges)
        odom = Odometry(
            robot_id=ROBOT_ID,
            seq=seq,
            stamp=t,
            x=r.x,
            y=r.y,
            yaw=r.yaw,
            v=r.v,
            w=r.w,
            shield=self._verdict,
        )
        return scan, odom

    def run(self) -> RunResult:
        sc = self.scenario
        res = RunResult(sc.name, self.planner.name, sc.swapped, self.seed)
        goal = Goal(
            robot_id=ROBOT_ID, stamp=0.0, x=sc.goal[0], y=sc.goal[1], yaw=sc.goal[2], goal_id=1
        )
        t, seq = 0.0, 0
        while t <= self.max_time:
            self.world.robots[ROBOT_ID] = (self.robot.x, self.robot.y, self.robot.yaw)
            occ = self.world.occupancy(exclude_robot=ROBOT_ID)  # what the LiDAR sees now
            scan, odom = self._messages(seq, t, occ)
            costmap = self.costmap_stage.update(scan, odom)
            waypoint = self.waypoint_stage.update(costmap, goal)
            if seq == 0:
                res.plan_length = path_length(np.asarray(waypoint.path, dtype=np.float64))
                if sc.unexpected_static:
                    res.unexpected = add_unexpected(self.world, sc, np.asarray(waypoint.path))
                    occ = self.world.occupancy(exclude_robot=ROBOT_ID)  # the box is there now
            if self.goals is not None:
                waypoint, _ = review_goal(
                    self.goals,
                    self.waypoint_stage,
                    waypoint,
                    (odom.x, odom.y),
                    odom.shield,
                    self.planner.name,
                )
                res.recoveries = self.goals.history(ROBOT_ID)
                if waypoint.goal_outcome == "aborted":
                    res.aborted = "goal_aborted"
                    res.goal_reason = self.goals.snapshot()[ROBOT_ID]["reason"]
                    break
            if waypoint.goal_reached:
                res.reached = True
                break
            cmd = self.inference.plan(costmap, waypoint)
            v_cmd, w_cmd = self._robot_side(cmd, scan)
            if self.shield is not None:
                # The scan is this tick's, taken where the robot stands: no motion to undo.
                self.shield.set_scan(scan)
                asked = (v_cmd, w_cmd)
                recovering = self.motion.running is not None
                v_cmd, w_cmd, state = self.shield.filter(v_cmd, w_cmd, recovering=recovering)
                res.shield_ticks += state != "clear"
                self._verdict = planner_verdict(asked, (v_cmd, w_cmd), state, self.limits)
            front = self.world.nearest_front_obstacle(
                self.robot.x,
                self.robot.y,
                self.robot.yaw,
                occ,
            )
            res.ticks.append(self._tick(t, v_cmd, w_cmd, front, (waypoint.x, waypoint.y)))
            for ob in self.world.obstacles:
                res.obstacle_trace.append((ob.x, ob.y, ob.radius))
            if self._drive(v_cmd, w_cmd, res):
                break
            t += self.dt
            seq += 1
        else:
            res.aborted = "timeout"
        if not res.ticks or res.ticks[-1].t < t:
            res.ticks.append(self._tick(t, 0.0, 0.0, math.inf, (math.nan, math.nan)))
        return res

    def _robot_side(self, cmd: VelocityCommand, scan: LaserScan) -> tuple[float, float]:
        """The command as the robot agent makes it: a recovery motion when the edge asks for
        one (robot_agent.recovery), else the edge's own."""
        pose = (self.robot.x, self.robot.y, self.robot.yaw)
        if cmd.planner.startswith(RECOVERY_PLANNER_PREFIX):
            self.motion.set_scan(scan, pose)
            name = cmd.planner.removeprefix(RECOVERY_PLANNER_PREFIX)
            refused = self._verdict == "shield_stop"
            return self.motion.command(name, pose, refused, cmd.plan_bearing)
        self.motion.stop()
        self.motion.record(pose)
        return cmd.v, cmd.w

    def _tick(self, t: float, v_cmd: float, w_cmd: float, front: float, waypoint) -> Tick:
        r = self.robot
        return Tick(t, r.x, r.y, r.yaw, r.v, r.w, v_cmd, w_cmd, front, waypoint)

    def _drive(self, v_cmd: float, w_cmd: float, res: RunResult) -> bool:
        """Advance one tick; True when the run must stop (a collision with the map)."""
        body = Body(self.robot, self.limits, (v_cmd, w_cmd))
        contact = sim_core.step(self.world, {ROBOT_ID: body}, self.dt).get(ROBOT_ID)
        self.robot = body.state
        if contact is None:
            return False
        hit = self._take_away_unexpected(contact)
        res.collisions.append((contact.x, contact.y, hit))
        if hit == "map":
            res.aborted = "map_collision"
            return True
        return False

    def _take_away_unexpected(self, contact: Contact) -> str:
        """What was hit; an obstacle that is not in the map is removed (the paper's rule)."""
        world = self.world
        if contact.kind == "obstacle":
            world.obstacles.remove(contact.obstacle)
            return "pedestrian"
        pristine = self._pristine >= OCCUPIED_THRESHOLD
        if world.collides(contact.x, contact.y, contact.yaw, occupied=pristine, discs=False):
            return "map"
        world.grid.data[:] = self._pristine  # the unexpected static box: take it away
        world.static = world.grid.occupied()
        return "unexpected_static"
