"""Global plans made in a planner process (services.waypoint.background): the stage holds a
robot with a new goal still until its plan comes, keeps a replanned robot on its plan, gets
the plans the synchronous planner makes, survives the process's death; a worker's other
robots are served while one robot's plan is held up."""

from __future__ import annotations

import os
import queue
import signal
import time

import numpy as np
import pytest
from edgeutil import worker_in_thread
from netutil import loopback_endpoint
from test_waypoint import _costmap_msg, _goal, _local, _room

from common import keys
from common.codec import decode, encode
from common.config import ZenohSettings
from common.keys import Topic
from common.messages import Goal, Odometry, VelocityCommand
from common.robot import LidarParams
from common.transport import open_session_retrying, wait_until
from sacplanner.commands.health import query_health
from services.edge import EdgeSettings
from services.inference.stage import STOP_PLANNING, stop_reason
from services.sharding import WORKER_SERVICE
from services.waypoint.background import BackgroundPlanner
from services.waypoint.stage import WaypointStage, WaypointStageParams

pytestmark = pytest.mark.timeout(60)

ANSWER_S = 10.0  # a planner process starting on a busy machine


@pytest.fixture
def background_stage():
    room = _room(wall_top=None)
    stage = WaypointStage(room, WaypointStageParams(replan_after_ticks=0))
    planner = BackgroundPlanner(room, stage.planner.params)
    stage.plan_in_background(planner)
    yield stage, planner
    planner.close()


def _until_planned(stage: WaypointStage, msg, goal=None):
    """Update the stage until its waypoint is no longer `planning`; that waypoint."""
    deadline = time.monotonic() + ANSWER_S
    while time.monotonic() < deadline:
        waypoint = stage.update(msg, goal)
        if not waypoint.planning:
            return waypoint
        time.sleep(0.01)
    raise AssertionError("the plan did not come")


def test_a_new_goal_holds_the_robot_still_until_the_plan_made_elsewhere_comes(background_stage):
    stage, _ = background_stage
    msg = _costmap_msg(_local(4.0, 10.0), 4.0, 10.0)
    first = stage.update(msg, _goal(16.0, 10.0))
    assert first.planning and not first.plan_ok
    assert (first.x, first.y) == (4.0, 10.0)  # the robot's own position: hold still
    assert stop_reason(first) == STOP_PLANNING
    planned = _until_planned(stage, msg)
    expected = WaypointStage(_room(wall_top=None)).update(msg, _goal(16.0, 10.0))
    assert planned.plan_ok and np.array_equal(planned.path, expected.path)
    assert (planned.x, planned.y) == (expected.x, expected.y)


def test_a_replanned_robot_keeps_its_plan_until_the_new_one_replaces_it(background_stage):
    stage, planner = background_stage
    before = _until_planned(stage, _costmap_msg(_local(4.0, 10.0), 4.0, 10.0), _goal(16.0, 10.0))
    seen = _costmap_msg(_local(4.0, 10.0, boxes=[(6.0, 10.0, 0.4, 1.0)]), 4.0, 10.0)
    os.kill(planner.pid, signal.SIGSTOP)  # the new plan cannot come before we look
    try:
        stage.request_replan("r1")
        while_replanning = [stage.update(seen, None) for _ in range(3)]
    finally:
        os.kill(planner.pid, signal.SIGCONT)
    assert all(w.plan_ok and not w.planning for w in while_replanning)
    assert all(np.array_equal(w.path, before.path) for w in while_replanning)
    deadline = time.monotonic() + ANSWER_S
    while np.array_equal(after := stage.update(seen, None).path, before.path):
        assert time.monotonic() < deadline, "the new plan did not come"
        time.sleep(0.01)
    expected = WaypointStage(_room(wall_top=None), WaypointStageParams(replan_after_ticks=0))
    assert np.array_equal(after, expected.update(seen, _goal(16.0, 10.0)).path)


def test_a_new_goal_supersedes_the_plan_asked_for_before(background_stage):
    stage, planner = background_stage
    msg = _costmap_msg(_local(4.0, 10.0), 4.0, 10.0)
    os.kill(planner.pid, signal.SIGSTOP)
    try:
        stage.update(msg, _goal(16.0, 10.0, goal_id=1))
        stage.update(msg, _goal(4.0, 16.0, goal_id=2))
    finally:
        os.kill(planner.pid, signal.SIGCONT)
    planned = _until_planned(stage, msg)
    assert planned.goal_id == 2 and np.allclose(planned.path[-1], (4.0, 16.0))
    for _ in range(20):  # the first goal's plan, if made, never replaces it
        assert np.allclose(stage.update(msg, None).path[-1], (4.0, 16.0))
        time.sleep(0.01)


def test_a_plan_asked_of_a_planner_process_that_died_comes_from_the_next(background_stage):
    stage, planner = background_stage
    msg = _costmap_msg(_local(4.0, 10.0), 4.0, 10.0)
    dead = planner.pid
    os.kill(dead, signal.SIGSTOP)
    stage.update(msg, _goal(16.0, 10.0))  # asked of the stopped process
    os.kill(dead, signal.SIGKILL)
    planned = _until_planned(stage, msg)
    assert planned.plan_ok and np.allclose(planned.path[-1], (16.0, 10.0))
    assert planner.restarts == 1 and planner.pid != dead


def test_a_forgotten_robot_leaves_nothing_outstanding(background_stage):
    stage, planner = background_stage
    os.kill(planner.pid, signal.SIGSTOP)
    try:
        stage.update(_costmap_msg(_local(4.0, 10.0), 4.0, 10.0), _goal(16.0, 10.0))
        assert planner.health()["outstanding"] == 1
        stage.forget("r1")
        assert planner.health()["outstanding"] == 0
    finally:
        os.kill(planner.pid, signal.SIGCONT)


# --- a worker: one robot's plan held up, the other robot served --------------------------


def _tick(session, robot_id: str, seq: int) -> None:
    """One tick of a robot in the open, a metre either side of the origin."""
    stamp = time.time()
    x = 1.0 if robot_id == "a" else -1.0
    odom = Odometry(robot_id=robot_id, seq=seq, stamp=stamp, x=x, y=0.0, yaw=0.0, v=0.0, w=0.0)
    lidar = LidarParams()
    scan = lidar.to_laserscan(robot_id, seq, stamp, np.full(lidar.beams, np.inf, np.float32))
    session.put(keys.robot_key(robot_id, Topic.ODOM), encode(odom))
    session.put(keys.robot_key(robot_id, Topic.SCAN), encode(scan))


def test_a_worker_serves_its_other_robots_while_one_robots_plan_is_held_up():
    endpoint = loopback_endpoint()
    settings = EdgeSettings(
        zenoh=ZenohSettings(listen=[endpoint]), instance="bgplan", planner="sp", extra_planners=[]
    )
    answers: queue.Queue[VelocityCommand] = queue.Queue()
    with worker_in_thread(settings):
        client = ZenohSettings(listen=[], connect=[endpoint])
        with open_session_retrying(client, timeout_s=5) as session:
            tokens = [session.liveliness().declare_token(keys.robot_alive_key(r)) for r in "ab"]
            for robot_id in "ab":
                session.declare_subscriber(
                    keys.robot_key(robot_id, Topic.CMD_VEL),
                    lambda sample: answers.put(decode(sample.payload, VelocityCommand)),
                )
            seq = 0

            def planners_answered(goal_ids: dict[str, int]) -> dict[str, str]:
                """Tick both robots once; each one's answer's planner."""
                nonlocal seq
                seq += 1
                for robot_id, goal_id in goal_ids.items():
                    goal = Goal(robot_id=robot_id, stamp=0.0, x=3.0, y=0.0, goal_id=goal_id)
                    session.put(keys.robot_key(robot_id, Topic.GOAL), encode(goal))
                    _tick(session, robot_id, seq)
                got: dict[str, str] = {}
                deadline = time.monotonic() + 2.0
                while len(got) < 2 and time.monotonic() < deadline:
                    try:
                        command = answers.get(timeout=0.1)
                    except queue.Empty:
                        continue
                    if command.seq == seq:
                        got[command.robot_id] = command.planner
                return got

            assert wait_until(
                lambda: planners_answered({"a": 1, "b": 1}) == {"a": "sp", "b": "sp"},
                time.monotonic() + ANSWER_S,
            ), "both robots were never planned"
            health = query_health(session, [WORKER_SERVICE], timeout_s=3.0)
            (worker,) = health.values()
            pid = worker["planner"]["pid"]
            os.kill(pid, signal.SIGSTOP)  # robot a's next plan waits; b's ticks must not
            try:
                held = [planners_answered({"a": 2, "b": 1}) for _ in range(5)]
            finally:
                os.kill(pid, signal.SIGCONT)
            assert held == [{"a": STOP_PLANNING, "b": "sp"}] * 5
            assert wait_until(
                lambda: planners_answered({"a": 2, "b": 1}) == {"a": "sp", "b": "sp"},
                time.monotonic() + ANSWER_S,
            ), "robot a's plan never came"
            for token in tokens:
                token.undeclare()
