"""Recovery motions on the robot (robot_agent.recovery), and goal outcomes end to end: a
simulated robot and its agent, a pipeline worker and a router on real Zenoh over loopback."""

from __future__ import annotations

import math
import queue
import threading
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field

import numpy as np
import pytest
from edgeutil import edge_in_thread, router_in_thread, worker_in_thread
from netutil import loopback_endpoint
from waiting import wait_for

from common import keys
from common.codec import decode
from common.config import AgentZenohSettings, ZenohSettings
from common.geometry import to_robot_frame
from common.grid import OccupancyGrid, empty_grid, save_map
from common.gridpath import plan_bearing
from common.messages import GoalResult, Odometry, Status, VelocityCommand
from common.robot import DriveLimits, LidarParams
from common.transport import open_session_retrying
from robot_agent.agent import AgentSettings, RobotAgent
from robot_agent.drivers.base import GoalPose
from robot_agent.recovery import RecoveryMotion, RecoveryMotionParams
from robot_agent.shield import HELD_FRACTION, SafetyShield, planner_verdict
from sacplanner.cli import main
from sacplanner.commands.health import query_health
from services.edge import EdgeSettings
from services.goal_outcome import GoalParams
from services.progress import ProgressParams
from sim.driver import SimWorld
from sim.shapes import border_walls, fill_box
from sim.world import World

WAIT_S = 8.0
DT = 0.05  # the agent's control period


def drive(motion: RecoveryMotion, name: str, pose, seconds: float):
    """Integrate the motion's commands (unicycle, no slip) from `pose`; the poses and the
    commands, one per control period."""
    x, y, yaw = pose
    poses, commands = [pose], []
    for _ in range(round(seconds / DT)):
        v, w = motion.command(name, (x, y, yaw))
        commands.append((v, w))
        x, y, yaw = x + v * math.cos(yaw) * DT, y + v * math.sin(yaw) * DT, yaw + w * DT
        poses.append((x, y, yaw))
    return poses, commands


def test_back_off_reverses_along_the_robots_own_recent_path():
    motion = RecoveryMotion()
    # It came along y = 0 up to x = 1, then turned left and drove 0.15 m up to (1, 0.15).
    for k in range(21):
        motion.record((0.05 * k, 0.0, 0.0))
    for k in range(1, 4):
        motion.record((1.0, 0.05 * k, math.pi / 2))
    poses, commands = drive(motion, "back_off", (1.0, 0.15, math.pi / 2), 4.0)
    assert all(v <= 0.0 for v, _ in commands)  # only backwards
    assert commands[-1] == (0.0, 0.0)  # and it ends
    x, y, _ = poses[-1]
    # 0.3 m back along the path is (0.85, 0): it left the straight line behind it.
    assert math.hypot(x - 0.85, y - 0.0) < 0.08
    travelled = sum(math.dist(a[:2], b[:2]) for a, b in zip(poses, poses[1:], strict=False))
    assert travelled <= RecoveryMotionParams().back_off_m + 0.01


def test_back_off_without_a_path_goes_straight_back():
    motion = RecoveryMotion()
    poses, commands = drive(motion, "back_off", (2.0, 1.0, math.pi), 4.0)
    x, y, yaw = poses[-1]
    assert (x, y, yaw) == pytest.approx((2.3, 1.0, math.pi), abs=0.04)  # within ARRIVED_M
    assert commands[-1] == (0.0, 0.0)


def free_only_to_the_right(motion: RecoveryMotion, pose) -> None:
    """Give `motion` a scan boxed in at 0.4 m but for a gap on the robot's right."""
    params = LidarParams()
    angles = params.angle_min + params.angle_increment * np.arange(params.beams)
    ranges = np.full(params.beams, 0.4, np.float32)
    ranges[np.abs(angles + math.pi / 2) < math.radians(14)] = np.inf
    motion.set_scan(params.geometry.to_laserscan("r1", 0, 0.0, ranges), pose)


def test_turn_to_free_turns_towards_the_sector_with_the_farthest_return():
    motion = RecoveryMotion()
    pose = (0.0, 0.0, 0.3)
    free_only_to_the_right(motion, pose)
    assert motion.freest_direction(pose) == pytest.approx(-math.pi / 2)
    poses, commands = drive(motion, "turn_to_free", pose, 4.0)
    assert all(v == 0.0 and w <= 0.0 for v, w in commands)  # in place, to the right
    assert poses[-1][2] == pytest.approx(0.3 - math.pi / 2, abs=0.1)
    assert commands[-1] == (0.0, 0.0)


def test_turn_to_free_turns_the_other_way_round_once_the_shield_refuses_the_shorter():
    motion = RecoveryMotion()
    pose = (0.0, 0.0, 0.0)
    free_only_to_the_right(motion, pose)
    assert motion.command("turn_to_free", pose)[1] < 0.0
    assert motion.command("turn_to_free", pose, refused=True)[1] > 0.0  # the long way
    assert motion.command("turn_to_free", pose, refused=True)[1] > 0.0  # and it keeps to it
    poses, _ = drive(motion, "turn_to_free", pose, 10.0)
    assert poses[-1][2] == pytest.approx(3 * math.pi / 2, abs=0.1)  # 270 degrees left


def test_wedged_in_a_corridor_turn_to_free_creeps_through_the_turn_the_shield_refuses_on_the_spot():
    # A 0.6-m corridor along x, the robot 51 degrees across it and 3 cm off its middle: its
    # corners are so near both walls (5 mm) that the shield holds a turn on the spot either
    # way, even with the margin it keeps for recovery motions.
    xs = np.arange(-2.0, 2.0, 0.01)
    walls = np.concatenate([np.stack([xs, np.full_like(xs, sy)], axis=1) for sy in (0.3, -0.3)])
    shield, motion = SafetyShield(), RecoveryMotion()
    pose = (0.0, 0.03, 0.89)
    shield.set_points(to_robot_frame(walls, *pose))
    for w in (0.8, -0.8):
        v_out, w_out, state = shield.filter(0.0, w, recovering=True)
        assert state == "shield_stop" or abs(w_out) < HELD_FRACTION * DriveLimits().w_max
    motion.set_points(to_robot_frame(walls, *pose), pose)
    target = pose[2] + motion.freest_direction(pose)
    first = motion.command("turn_to_free", pose)
    assert first[0] != 0.0 and first[1] != 0.0  # a turn while creeping, not on the spot
    refused = 0
    for _ in range(round(4.0 / DT)):  # the agent's loop: the motion, then the real shield
        points = to_robot_frame(walls, *pose)
        motion.set_points(points, pose)
        shield.set_points(points)
        v, w, state = shield.filter(*motion.command("turn_to_free", pose), recovering=True)
        refused += state == "shield_stop"
        x, y, yaw = pose
        pose = (x + v * math.cos(yaw) * DT, y + v * math.sin(yaw) * DT, yaw + w * DT)
    assert refused == 0
    # It turned to its freest direction, staying where it was in the corridor.
    assert abs(math.remainder(pose[2] - target, 2 * math.pi)) < 0.15
    assert math.dist(pose[:2], (0.0, 0.03)) < 0.05


def test_wedged_across_a_corridor_turn_to_path_turns_towards_the_plan_and_drives_on_along_it():
    # The same wedge; the plan runs along the corridor (+x), 51 degrees to the robot's right,
    # the way the edge's command says (plan_bearing). Turning on the spot is refused either
    # way; the motion turns towards the plan, creeping or shunting a few cm, then follows it.
    xs = np.arange(-2.0, 2.0, 0.01)
    walls = np.concatenate([np.stack([xs, np.full_like(xs, sy)], axis=1) for sy in (0.3, -0.3)])
    path = np.stack([np.linspace(-1.0, 2.0, 61), np.zeros(61)], axis=1)
    shield, motion = SafetyShield(), RecoveryMotion()
    start = (0.0, 0.03, 0.89)
    shield.set_points(to_robot_frame(walls, *start))
    for w in (0.8, -0.8):
        v_out, w_out, state = shield.filter(0.0, w, recovering=True)
        assert state == "shield_stop" or abs(w_out) < HELD_FRACTION * DriveLimits().w_max
    pose, refused, faced_at = start, 0, None
    for k in range(round(6.0 / DT)):  # the agent's loop: the motion, then the real shield
        points = to_robot_frame(walls, *pose)
        motion.set_points(points, pose)
        shield.set_points(points)
        bearing = plan_bearing(path, *pose)
        command = motion.command("turn_to_path", pose, False, bearing)
        v, w, state = shield.filter(*command, recovering=True)
        refused += state == "shield_stop"
        x, y, yaw = pose
        pose = (x + v * math.cos(yaw) * DT, y + v * math.sin(yaw) * DT, yaw + w * DT)
        if faced_at is None and abs(pose[2]) < 0.1:
            faced_at = k * DT
    assert refused == 0
    assert faced_at is not None and faced_at < 5.0  # it faces the plan
    assert abs(pose[2]) < 0.1 and abs(pose[1]) < 0.05  # and keeps facing it, mid-corridor
    assert pose[0] > 0.2  # on along it: the edge's turn_done_m ends the recovery there


def test_turn_to_path_turns_the_way_the_plan_leads_not_to_the_freest_side():
    motion = RecoveryMotion()
    pose = (0.0, 0.0, 0.0)
    free_only_to_the_right(motion, pose)  # boxed in at 0.4 m: room to turn, not to drive
    assert motion.freest_direction(pose) == pytest.approx(-math.pi / 2)
    poses, commands = drive_towards(motion, pose, bearing_to=(0.0, 1.0), seconds=4.0)
    assert all(w >= 0.0 for _, w in commands)  # to the left, where the plan leads
    assert poses[-1][2] == pytest.approx(math.pi / 2, abs=0.1)
    assert commands[-1] == (0.0, 0.0)  # facing it; the box leaves no room to drive on


def drive_towards(motion: RecoveryMotion, pose, bearing_to, seconds: float):
    """`drive` of turn_to_path, each command with the bearing of the point `bearing_to` as
    the edge's plan_bearing."""
    x, y, yaw = pose
    poses, commands = [pose], []
    for _ in range(round(seconds / DT)):
        bearing = math.remainder(math.atan2(bearing_to[1] - y, bearing_to[0] - x) - yaw, math.tau)
        v, w = motion.command("turn_to_path", (x, y, yaw), False, bearing)
        commands.append((v, w))
        x, y, yaw = x + v * math.cos(yaw) * DT, y + v * math.sin(yaw) * DT, yaw + w * DT
        poses.append((x, y, yaw))
    return poses, commands


def test_wait_stands_still():
    _, commands = drive(RecoveryMotion(), "wait", (0.0, 0.0, 0.0), 1.0)
    assert set(commands) == {(0.0, 0.0)}


def test_a_command_the_shield_slows_to_a_stand_is_reported_to_the_edge_as_refused():
    limits = DriveLimits()
    turn = (0.0, -1.18)  # a turn on the spot the shield lets through at 0.05 rad/s
    assert planner_verdict(turn, (0.0, -0.05), "shield_slow", limits) == "shield_stop"
    assert planner_verdict(turn, (0.0, -0.3), "shield_slow", limits) == "shield_slow"
    assert planner_verdict((0.5, 0.0), (0.125, 0.0), "shield_slow", limits) == "shield_slow"
    assert planner_verdict((0.5, 0.0), (0.5, 0.0), "clear", limits) == "clear"
    assert planner_verdict((0.0, 0.0), (0.0, 0.0), "clear", limits) == "clear"
    assert planner_verdict((0.5, 0.0), (0.0, 0.0), "shield_stop", limits) == "shield_stop"


# --- end to end -------------------------------------------------------------------------------


@dataclass
class Watched:
    """What a watcher session saw of robot r1 on the router."""

    results: list[GoalResult] = field(default_factory=list)
    odometry: list[Odometry] = field(default_factory=list)
    commands: list[VelocityCommand] = field(default_factory=list)
    statuses: queue.Queue = field(default_factory=queue.Queue)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def outcomes(self) -> list[str]:
        with self.lock:
            return [r.outcome for r in self.results]

    def recoveries(self) -> list[str]:
        with self.lock:
            names = [r.recovery for r in self.results if r.recovery is not None]
        return [n for k, n in enumerate(names) if k == 0 or names[k - 1] != n]

    def status_where(self, condition, timeout_s: float = WAIT_S) -> Status | None:
        end = threading.Event()
        timer = threading.Timer(timeout_s, end.set)
        timer.start()
        try:
            while not end.is_set():
                try:
                    status = self.statuses.get(timeout=0.1)
                except queue.Empty:
                    continue
                if condition(status):
                    return status
            return None
        finally:
            timer.cancel()


@dataclass
class Rig:
    endpoint: str
    robot: object
    agent: RobotAgent
    watched: Watched
    session: object  # the watcher's

    def goal_health(self, service: str) -> dict:
        """The edge's `goals` entry of r1 in the health of `service` (worker or waypoint)."""
        answers = query_health(self.session, [service], WAIT_S)
        return next(h for h in answers.values() if h["service"] == service)["goals"]["r1"]


@contextmanager
def rig(
    tmp_path,
    grid: OccupancyGrid | None,
    start,
    goal,
    goals: GoalParams | None = None,
    edge: str = "worker",
) -> Iterator[Rig]:
    """A router, the edge (SP planner; `grid` its static map): one pipeline worker, or
    with `edge="services"` the costmap, waypoint and inference services apart; a simulated
    robot in `grid` (or the open room) with its agent, and a watcher."""
    endpoint = loopback_endpoint()
    settings = EdgeSettings(
        zenoh=ZenohSettings(mode="client", listen=[], connect=[endpoint]),
        instance="w1",
        planner="sp",
        extra_planners=[],
        map_path=save_map(grid, tmp_path / "room.yaml") if grid is not None else None,
        goals=goals or GoalParams(),
    )
    watched = Watched()
    with ExitStack() as stack:
        stack.enter_context(router_in_thread(endpoint))
        serving = worker_in_thread(settings) if edge == "worker" else edge_in_thread(settings)
        stack.enter_context(serving)
        if grid is not None:
            world = SimWorld(World(grid.copy()), {"r1": (start, GoalPose(*goal))}, grid)
        else:
            world = SimWorld.from_scenario("open", robots=1)
        sim = stack.enter_context(world)
        session = stack.enter_context(
            open_session_retrying(
                ZenohSettings(mode="client", listen=[], connect=[endpoint]), timeout_s=WAIT_S
            )
        )
        for topic, model, sink in (
            (keys.Topic.GOAL_RESULT, GoalResult, watched.results),
            (keys.Topic.ODOM, Odometry, watched.odometry),
            (keys.Topic.CMD_VEL, VelocityCommand, watched.commands),
        ):
            session.declare_subscriber(keys.robot_key("r1", topic), _collect(model, sink, watched))
        session.declare_subscriber(
            keys.robot_key("r1", keys.Topic.STATUS),
            lambda s: watched.statuses.put(decode(s.payload, Status)),
        )
        agent_settings = AgentSettings(
            zenoh=AgentZenohSettings(mode="client", connect=[endpoint]),
            connect_timeout_s=WAIT_S,
            status_hz=5.0,
        )
        agent = stack.enter_context(RobotAgent("r1", sim.robot("r1"), agent_settings))
        yield Rig(endpoint, sim.robot("r1"), agent, watched, session)


def _collect(model, sink: list, watched: Watched):
    def on_sample(sample) -> None:
        message = decode(sample.payload, model)
        with watched.lock:
            sink.append(message)

    return on_sample


def room_with_a_wall() -> OccupancyGrid:
    grid = empty_grid(6.0, 4.0, 0.05)
    border_walls(grid, 0.15)
    fill_box(grid, 4.0, 2.0, 0.2, 2.0)  # a wall, x 3.9 .. 4.1
    return grid


@pytest.mark.timeout(90)
@pytest.mark.parametrize("edge", ["worker", "services"])
def test_facing_a_wall_the_shields_refusals_reach_the_edge_are_no_progress_and_it_recovers(
    tmp_path, edge
):
    # A progress timeout far beyond the test: only the refusals counted can make it stuck.
    goals = GoalParams(progress=ProgressParams(progress_timeout_s=600.0))
    start, goal = (3.66, 2.0, 0.0), (1.5, 2.0, math.pi)  # 3 cm from the wall, goal behind
    with rig(tmp_path, room_with_a_wall(), start, goal, goals, edge) as r:
        w = r.watched
        assert wait_for(lambda: "reached" in w.outcomes(), 60, 0.2), (w.outcomes(), r.agent.state)
        with w.lock:
            refused = [o for o in w.odometry if o.shield == "shield_stop"]
        assert refused, "no refusal reached the edge"
        first_recovery = next(res for res in w.results if res.recovery is not None)
        # The split deployment's waypoint service does not know the robot's planner, so it
        # gives every robot SAC's order (the turn towards the plan first); the worker knows
        # the robot is on SP.
        expected = ["back_off"] if edge == "worker" else ["turn_to_path"]
        assert first_recovery.recovery == expected[0]
        assert first_recovery.stamp >= refused[0].stamp  # declared after the refusals came
        assert w.recoveries()[: len(expected)] == expected
        with w.lock:
            recovering = [c for c in w.commands if c.planner.startswith("recovery:")]
        # Each robot-side recovery's command carries the plan's direction: behind the robot.
        assert recovering and all(c.plan_bearing is not None for c in recovering)
        first = next(c for c in recovering if c.planner == f"recovery:{expected[0]}")
        assert abs(first.plan_bearing) > math.pi / 2
        status = w.status_where(lambda s: s.goal_outcome == "reached")
        assert status is not None and status.recoveries >= 1
        assert r.robot.collision is None
        health = r.goal_health("worker" if edge == "worker" else "waypoint")
        assert health["outcome"] == "reached" and health["recoveries"] == status.recoveries


@pytest.mark.timeout(90)
def test_a_goal_inside_an_obstacle_is_aborted_at_once_and_the_cli_then_sends_one_it_reaches(
    tmp_path, capsys
):
    grid = empty_grid(6.0, 4.0, 0.05)
    border_walls(grid, 0.15)
    fill_box(grid, 4.0, 2.0, 1.6, 1.6)  # a block; its centre is 0.8 m from free floor
    with rig(tmp_path, grid, (1.0, 2.0, 0.0), (4.0, 2.0, 0.0)) as r:
        status = r.watched.status_where(lambda s: (s.goal_outcome, s.state) == ("aborted", "idle"))
        assert status is not None, r.watched.outcomes()
        assert status.goal_reason == "goal in an obstacle" and status.recoveries == 0
        assert r.watched.outcomes()[0] == "aborted"  # its first verdict
        assert math.dist(r.robot.pose[:2], (1.0, 2.0)) < 0.05  # it never moved
        # The aborted goal is not re-sent by the agent, so an operator's goal holds.
        code = main(["goal", "r1", "2.5", "0.8", "--wait", "40", "--connect", r.endpoint])
        assert code == 0, capsys.readouterr()
        assert ": reached" in capsys.readouterr().out
        assert math.dist(r.robot.pose[:2], (2.5, 0.8)) < 0.35


def _moving(robot) -> bool:
    return robot.velocity[0] > 0.1


@pytest.mark.timeout(90)
def test_cancelling_a_goal_stops_the_robot_and_ends_the_goal_cancelled(tmp_path):
    with rig(tmp_path, None, None, None) as r:
        assert wait_for(lambda: _moving(r.robot), 20, 0.05), r.agent.state
        goal_id = r.agent.cancel_goal()
        assert goal_id is not None
        assert wait_for(lambda: r.robot.velocity == (0.0, 0.0), 5, 0.05)
        assert wait_for(lambda: "cancelled" in r.watched.outcomes(), WAIT_S, 0.1)
        stopped_at = r.robot.pose
        status = r.watched.status_where(
            lambda s: (s.goal_outcome, s.state) == ("cancelled", "idle")
        )
        assert status is not None and status.goal_id == goal_id
        # The edge answers its ticks with stops, and the robot stays where it stopped.
        with r.watched.lock:
            n = len(r.watched.commands)
        assert wait_for(lambda: len(r.watched.commands) >= n + 5, WAIT_S, 0.1)
        with r.watched.lock:
            assert {c.planner for c in r.watched.commands[n:]} == {"stop:cancelled"}
        assert math.dist(r.robot.pose[:2], stopped_at[:2]) < 0.01


@pytest.mark.timeout(90)
def test_the_cli_cancels_the_goal_a_robot_reports(tmp_path, capsys):
    with rig(tmp_path, None, None, None) as r:
        assert wait_for(lambda: _moving(r.robot), 20, 0.05), r.agent.state
        code = main(["goal", "--cancel", "--robot", "r1", "--connect", r.endpoint])
        assert code == 0, capsys.readouterr()
        assert ": cancelled" in capsys.readouterr().out
        assert wait_for(lambda: r.robot.velocity == (0.0, 0.0), 5, 0.05)
        assert wait_for(lambda: "cancelled" in r.watched.outcomes(), WAIT_S, 0.1)
