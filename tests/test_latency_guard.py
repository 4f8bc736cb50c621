"""What robot and edge do about a slow link: the agent's latency guard (older commands
followed, slower), the round trip it reports, and the edge's pose prediction by it (the
split costmap service on a real Zenoh session)."""

from __future__ import annotations

import math
import queue
import time

import numpy as np
import pytest
from edgeutil import edge_in_thread, worker_in_thread
from netutil import loopback_endpoint

from common import keys
from common.codec import decode, encode
from common.config import ZenohSettings
from common.keys import Topic
from common.messages import Costmap, Goal, LaserScan, Odometry, VelocityCommand
from common.robot import DriveLimits, LidarParams
from common.transport import open_session_retrying
from robot_agent.agent import AgentSettings
from robot_agent.latency_guard import LatencyGuard, LatencyGuardSettings
from robot_agent.watchdog import LatencyWatchdog
from services.costmap.stage import CostmapStage
from services.edge import EdgeSettings
from services.inference.stage import STOP_GOAL_REACHED, STOP_PLANNING
from services.latency_compensation import MAX_HORIZON_S, compensate, predict_pose

LIMITS = DriveLimits()
TIMEOUT, AGE = AgentSettings().command_timeout, AgentSettings().max_command_age


def _guard(enabled: bool = True, max_age: float = 0.5) -> LatencyGuard:
    settings = LatencyGuardSettings(enabled=enabled, max_command_age=max_age)
    return LatencyGuard(settings, TIMEOUT, AGE, LIMITS)


def _command(v: float, w: float, stamp: float = 0.0) -> VelocityCommand:
    return VelocityCommand(robot_id="r1", seq=1, stamp=stamp, v=v, w=w, planner="sp")


def test_the_guard_keeps_full_speed_up_to_the_watchdog_age_then_bounds_the_blind_distance():
    guard = _guard()
    assert guard.speed_limit(0.0) == guard.speed_limit(AGE) == LIMITS.v_max
    blind = LIMITS.v_max * (AGE + TIMEOUT)  # what a fresh command may travel on its world
    ages = np.linspace(AGE + 0.01, 0.5, 20)
    limits = np.array([guard.speed_limit(a) for a in ages])
    assert np.all(np.diff(limits) < 0) and limits[0] < LIMITS.v_max
    assert limits * (ages + TIMEOUT) == pytest.approx(np.full(20, blind))
    assert guard.speed_limit(0.5) == pytest.approx(0.5 * 0.39 / 0.74)


def test_a_late_command_is_slowed_along_the_same_arc_and_a_fresh_one_is_untouched():
    guard = _guard()
    fresh = _command(0.5, 0.4, stamp=10.0)
    assert guard.limit(fresh, now=10.1) is fresh
    late = guard.limit(_command(0.5, 0.4, stamp=10.0), now=10.3)
    limit = guard.speed_limit(0.3)
    assert late.v == pytest.approx(limit)
    assert late.w / late.v == pytest.approx(0.4 / 0.5)  # the planner's arc
    spin = guard.limit(_command(0.0, LIMITS.w_max, stamp=10.0), now=10.3)  # turning in place
    assert spin.w == pytest.approx(LIMITS.w_max * limit / LIMITS.v_max) and spin.v == 0.0
    assert guard.slowed == 2


def test_off_the_guard_changes_nothing_and_the_watchdog_keeps_its_own_age_limit():
    guard = _guard(enabled=False)
    late = _command(0.5, 0.4, stamp=10.0)
    assert guard.limit(late, now=10.3) is late and guard.max_command_age == AGE
    assert _guard(enabled=True).max_command_age == 0.5


def test_with_the_guard_the_watchdog_follows_older_commands_but_not_past_the_guards_limit():
    guard = _guard(max_age=0.5)
    watchdog = LatencyWatchdog(TIMEOUT, guard.max_command_age, LIMITS)
    ok = _command(0.5, 0.0, stamp=10.0)
    assert watchdog.on_command(guard.limit(ok, 10.4), 10.4)
    v, _, state = watchdog.output(10.4, 0.0, 0.0, 0.05)
    assert state == "driving" and v == pytest.approx(guard.speed_limit(0.4))
    too_old = ok.model_copy(update={"seq": 2, "stamp": 11.0})
    assert not watchdog.on_command(guard.limit(too_old, 11.6), 11.6)
    assert str(watchdog.last_drop) == "stale"


def test_guard_settings_refuse_an_age_no_robot_should_steer_by():
    with pytest.raises(ValueError, match="too old"):
        LatencyGuardSettings(enabled=True, max_command_age=5.0)
    with pytest.raises(ValueError):
        LatencyGuardSettings(max_command_age=0.0)


def test_the_reported_round_trip_is_the_median_of_the_latest_ages():
    guard = _guard(enabled=False)
    assert guard.round_trip() is None
    for age in (0.1, 0.3, 0.12, 5.0, 0.11):  # one outlier does not move a median
        guard.observe(age)
    assert guard.round_trip() == pytest.approx(0.12)
    for _ in range(20):  # only the latest window counts
        guard.observe(0.2)
    assert guard.round_trip() == pytest.approx(0.2)


# -- the edge's prediction ----------------------------------------------------------------------


def test_the_pose_is_predicted_along_the_unicycle_arc():
    assert predict_pose(1.0, 2.0, 0.0, 0.5, 0.0, 0.2) == pytest.approx((1.1, 2.0, 0.0))
    # A quarter circle of radius 1 m: v = 1, w = 1, pi/2 s.
    x, y, yaw = predict_pose(0.0, 0.0, 0.0, 1.0, 1.0, math.pi / 2)
    assert (x, y, yaw) == pytest.approx((1.0, 1.0, math.pi / 2))
    assert predict_pose(0.0, 0.0, 3.0, 0.0, 1.0, 1.0)[2] == pytest.approx(4.0 - 2 * math.pi)


def _scan(seq: int, stamp: float) -> LaserScan:
    lidar = LidarParams()
    return lidar.to_laserscan("r1", seq, stamp, np.full(lidar.beams, np.inf, np.float32))


def _odometry(round_trip_s: float | None, seq: int = 1, stamp: float = 0.0) -> Odometry:
    return Odometry(
        robot_id="r1",
        seq=seq,
        stamp=stamp,
        x=0.0,
        y=0.0,
        yaw=0.0,
        v=0.5,
        w=0.0,
        round_trip_s=round_trip_s,
    )


def test_compensation_moves_only_the_robots_pose_and_never_beyond_its_horizon():
    costmap = CostmapStage().update(_scan(1, 0.0), _odometry(None))  # at (0, 0), 0.5 m/s
    moved = compensate(costmap, _odometry(0.2))
    assert moved.robot_x == pytest.approx(0.1) and moved.robot_y == 0.0
    assert np.array_equal(moved.data, costmap.data) and moved.origin_x == costmap.origin_x
    assert compensate(costmap, _odometry(None)) is costmap  # nothing reported: as scanned
    far = compensate(costmap, _odometry(30.0))
    assert far.robot_x == pytest.approx(0.5 * MAX_HORIZON_S)


def _first_answer(endpoint: str, topic: Topic, kind: type, goal: Goal | None = None):
    """Robot r1 (alive, 0.5 m/s at the origin, reporting a 0.3 s round trip) ticks at the
    edge on `endpoint` until it answers on `topic`; the first answer (once planned: not a
    `stop:planning` command, while the worker's planner process makes the goal's plan)."""
    answers: queue.Queue = queue.Queue()
    with open_session_retrying(ZenohSettings(listen=[], connect=[endpoint]), timeout_s=5) as s:
        token = s.liveliness().declare_token(keys.robot_alive_key("r1"))  # kept: r1 is alive
        s.declare_subscriber(
            keys.robot_key("r1", topic), lambda sample: answers.put(decode(sample.payload, kind))
        )
        deadline = time.monotonic() + 10
        seq = 0
        while time.monotonic() < deadline:
            seq += 1
            if goal is not None:
                s.put(keys.robot_key("r1", Topic.GOAL), encode(goal))
            s.put(keys.robot_key("r1", Topic.ODOM), encode(_odometry(0.3, seq, 0.2 * seq)))
            s.put(keys.robot_key("r1", Topic.SCAN), encode(_scan(seq, 0.2 * seq)))
            try:
                answer = answers.get(timeout=0.2)
            except queue.Empty:
                continue
            if getattr(answer, "planner", None) != STOP_PLANNING:  # the plan is being made
                break
        else:
            answer = None
        token.undeclare()
    assert answer is not None, f"no {topic} came back"
    return answer


@pytest.mark.timeout(30)
@pytest.mark.parametrize("compensation", [True, False])
def test_the_costmap_service_publishes_the_predicted_pose_when_compensating(compensation):
    endpoint = loopback_endpoint()
    settings = EdgeSettings(
        zenoh=ZenohSettings(listen=[endpoint]),
        instance="compensation",
        latency_compensation=compensation,
    )
    with edge_in_thread(settings, only=["costmap"]):
        got = _first_answer(endpoint, Topic.COSTMAP, Costmap)
    assert got.robot_x == pytest.approx(0.15 if compensation else 0.0)


@pytest.mark.timeout(30)
@pytest.mark.parametrize("compensation", [True, False])
def test_a_compensating_worker_plans_from_the_predicted_pose(compensation):
    # 0.4 m short of the goal at 0.5 m/s with a 0.3 s round trip: predicted 0.15 m on, within
    # the 0.3 m goal tolerance, so a compensating worker answers "goal reached".
    endpoint = loopback_endpoint()
    settings = EdgeSettings(
        zenoh=ZenohSettings(listen=[endpoint]),
        instance="compensation",
        planner="sp",
        extra_planners=[],
        latency_compensation=compensation,
    )
    goal = Goal(robot_id="r1", stamp=0.0, x=0.4, y=0.0, goal_id=1)
    with worker_in_thread(settings):
        command = _first_answer(endpoint, Topic.CMD_VEL, VelocityCommand, goal)
    assert command.planner == (STOP_GOAL_REACHED if compensation else "sp")
