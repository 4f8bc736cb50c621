"""The robot agent over real Zenoh on loopback, driving a simulated robot.

The edge is a Zenoh router holding an inference service's liveliness token;
commands come from a tiny echo responder: a real Zenoh peer that answers each
scan with a VelocityCommand echoing its seq and stamp.
"""

from __future__ import annotations

import argparse
import math
import queue
import sys
import time
from collections import deque
from contextlib import ExitStack

import msgpack
import numpy as np
import pytest
import zenoh
from netutil import loopback_endpoint

from common import keys
from common.codec import decode, encode
from common.config import AgentZenohSettings, ZenohSettings
from common.messages import LaserScan, Status, VelocityCommand
from common.robot import DriveLimits
from common.transport import open_session, open_session_retrying, wait_until
from robot_agent.agent import UNKNOWN_SCAN, AgentSettings, RobotAgent
from sacplanner.commands import agent as agent_command
from sim.driver import FLEET_SPACING, SimWorld

WAIT_S = 5.0
SPEED = 0.2
LIMITS = DriveLimits()
CONTROL_PERIOD = 1.0 / 20.0
# How late the threads of this test, the agent and the simulator may wake on a loaded 2-core
# machine running three test workers (make test). A stop bound here only has to tell the
# watchdog's stop from none; its exact timing is asserted on an injected clock in
# test_watchdog.py. Stop times are read from the robot's own record, not when a test looked.
SCHEDULING_SLACK = 0.5


def deadline(seconds: float = WAIT_S) -> float:
    return time.monotonic() + seconds


class Edge:
    """A Zenoh router standing in for the edge, with an inference service alive on it
    (from the start, or once `start_serving` is called)."""

    def __init__(self, endpoint: str, serving: bool = True):
        self.endpoint = endpoint
        self._exit = ExitStack()
        self.session = self._exit.enter_context(
            open_session(ZenohSettings(mode="router", listen=[endpoint]))
        )
        self.token = None
        if serving:
            self.start_serving()
        self.statuses: queue.Queue[Status] = queue.Queue()
        self.session.declare_subscriber(
            keys.robot_key("r1", keys.Topic.STATUS),
            lambda sample: self.statuses.put(decode(sample.payload, Status)),
        )

    def start_serving(self) -> None:
        # Kept: a liveliness token is undeclared when its Python object goes.
        self.token = self.session.liveliness().declare_token(
            keys.service_alive_key("inference", "test")
        )

    def wait_status(self, state: str) -> bool:
        end = deadline()
        while time.monotonic() < end:
            try:
                if self.statuses.get(timeout=0.1).state == state:
                    return True
            except queue.Empty:
                pass
        return False

    def close(self) -> None:
        self._exit.close()


class EchoResponder:
    """Answers every scan with a constant VelocityCommand echoing the scan's seq and stamp.

    `answer_as` sends the answers for another robot; `delay_scans` answers the
    scan that many scans back (an edge that lags behind by that much).
    """

    def __init__(
        self, endpoint: str, v: float = SPEED, answer_as: str | None = None, delay_scans: int = 0
    ):
        self.v, self.answer_as, self.delay_scans = v, answer_as, delay_scans
        self.answered = 0
        self._scans: deque[LaserScan] = deque(maxlen=delay_scans + 1)
        self._exit = ExitStack()
        # A client of the router: two peers behind a router do not reach each other.
        settings = ZenohSettings(mode="client", listen=[], connect=[endpoint])
        self._session = self._exit.enter_context(
            open_session_retrying(settings, timeout_s=WAIT_S, interval_s=0.1)
        )
        self._session.declare_subscriber(keys.robot_wildcard(keys.Topic.SCAN), self._on_scan)

    def _on_scan(self, sample: zenoh.Sample) -> None:
        self._scans.append(decode(sample.payload, LaserScan))
        if len(self._scans) <= self.delay_scans:
            return
        scan = self._scans[0]
        robot_id = self.answer_as or scan.robot_id
        header = scan.derived_header() | {"robot_id": robot_id}
        command = VelocityCommand(**header, v=self.v, w=0.0, planner="echo")
        self._session.put(keys.robot_key(robot_id, keys.Topic.CMD_VEL), encode(command))
        self.answered += 1

    def close(self) -> None:
        self._exit.close()


def agent_settings(endpoint: str) -> AgentSettings:
    return AgentSettings(zenoh=AgentZenohSettings(connect=[endpoint]), connect_timeout_s=WAIT_S)


@pytest.fixture
def rig():
    """Edge router, a one-robot open room in real time, and the agent of robot r1."""
    endpoint = loopback_endpoint()
    with ExitStack() as stack:
        edge = Edge(endpoint)
        stack.callback(edge.close)
        sim = stack.enter_context(SimWorld.from_scenario("open", robots=1))
        agent = stack.enter_context(RobotAgent("r1", sim.robot("r1"), agent_settings(endpoint)))
        yield edge, sim.robot("r1"), agent
        # Responders opened by a test close before the edge (ExitStack order).


def moving(robot) -> bool:
    return robot.velocity[0] > 0.9 * SPEED


def stopped(robot) -> bool:
    return robot.velocity == (0.0, 0.0)


def came_to_rest(robot, since: float) -> float:
    """When the robot was first at rest after `since`, on the simulator's clock."""
    return next(p.t for p in robot.trajectory() if p.t >= since and p.v == 0.0 and p.w == 0.0)


def never_moves(robot, seconds: float) -> bool:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        if robot.velocity[0] != 0.0:
            return False
        time.sleep(0.01)
    return True


def test_robot_follows_echoed_commands_and_records_their_latency(rig):
    edge, robot, agent = rig
    x0 = robot.pose[0]
    responder = EchoResponder(edge.endpoint)
    try:
        assert wait_until(lambda: moving(robot) and agent.metrics.accepted >= 5, deadline())
        assert robot.pose[0] > x0
        assert agent.state == "driving"
        assert edge.wait_status("driving")
    finally:
        responder.close()
    m = agent.metrics
    assert m.rejected == 0 and m.dropped[UNKNOWN_SCAN] == 0  # every echo matched a sent scan
    assert m.dropped_stale <= m.accepted // 10
    assert len(m.latencies) >= m.accepted
    assert min(m.latencies) >= 0.0
    assert float(np.median(m.latencies)) < agent.watchdog.max_command_age
    assert m.scans_sent >= m.accepted


def test_robot_stops_when_the_responder_dies_and_moves_again_when_it_is_back(rig):
    edge, robot, agent = rig
    responder = EchoResponder(edge.endpoint)
    assert wait_until(lambda: moving(robot), deadline())
    killed_at = time.monotonic()
    responder.close()
    assert wait_until(lambda: stopped(robot), deadline())
    stop_time = came_to_rest(robot, killed_at) - killed_at
    allowed = agent.watchdog.command_timeout + SPEED / LIMITS.dec_v + CONTROL_PERIOD
    assert stop_time <= allowed + SCHEDULING_SLACK
    assert agent.state == "stopped_timeout"
    assert edge.wait_status("stopped_timeout")
    # Braking stays within the deceleration limit all the way down.
    after = [p for p in robot.trajectory() if p.t >= killed_at]
    for before, now in zip(after, after[1:], strict=False):
        assert before.v - now.v <= LIMITS.dec_v * (now.t - before.t) + 1e-6
    responder = EchoResponder(edge.endpoint)
    try:
        assert wait_until(lambda: moving(robot), deadline())
        assert wait_until(lambda: agent.state == "driving", deadline())
    finally:
        responder.close()


def test_commands_for_another_robot_do_not_move_this_one(rig):
    edge, robot, agent = rig
    responder = EchoResponder(edge.endpoint, answer_as="r2")  # answers r1's scans on r2's key
    try:
        assert wait_until(lambda: responder.answered >= 3, deadline())
        assert never_moves(robot, 1.0)
    finally:
        responder.close()
    # The same commands on r1's own key, but naming r2: rejected as not for this robot.
    forged = VelocityCommand(
        robot_id="r2", seq=0, stamp=time.monotonic(), v=SPEED, w=0.0, planner="x"
    )
    publisher = edge.session.declare_publisher(keys.robot_key("r1", keys.Topic.CMD_VEL))
    assert wait_until(lambda: publisher.matching_status.matching, deadline())
    publisher.put(encode(forged))
    assert wait_until(lambda: agent.metrics.rejected == 1, deadline())
    assert agent.metrics.accepted == 0 and stopped(robot)


def test_malformed_commands_are_counted_and_ignored(rig):
    edge, robot, agent = rig
    publisher = edge.session.declare_publisher(keys.robot_key("r1", keys.Topic.CMD_VEL))
    assert wait_until(lambda: publisher.matching_status.matching, deadline())
    fields = {"robot_id": "r1", "seq": 0, "stamp": time.monotonic(), "trace": [], "planner": "x"}
    for payload in (
        b"\xc1 not msgpack",
        msgpack.packb(fields | {"v": SPEED}),  # no w
        msgpack.packb(fields | {"v": math.nan, "w": 0.0}),
        msgpack.packb(fields | {"v": "0.2", "w": 0.0}),
    ):
        publisher.put(payload)
    assert wait_until(lambda: agent.metrics.rejected == 4, deadline())
    assert agent.metrics.accepted == 0 and never_moves(robot, 0.3)
    responder = EchoResponder(edge.endpoint)  # the agent kept serving
    try:
        assert wait_until(lambda: moving(robot), deadline())
    finally:
        responder.close()


def test_commands_answering_old_scans_never_move_the_robot(rig):
    edge, robot, agent = rig
    responder = EchoResponder(edge.endpoint, delay_scans=3)  # 0.6 s late at 5 Hz
    try:
        assert wait_until(lambda: agent.metrics.dropped_stale >= 4, deadline())
        assert never_moves(robot, 0.5)
        assert agent.metrics.accepted == 0
        assert min(agent.metrics.latencies) >= 0.5
        assert agent.state == "stopped_stale"
        assert edge.wait_status("stopped_stale")
    finally:
        responder.close()


def test_losing_the_edge_stops_the_robot_until_it_is_back_and_commands_flow(rig):
    edge, robot, agent = rig
    with ExitStack() as stack:
        responder = EchoResponder(edge.endpoint)
        stack.callback(responder.close)
        assert wait_until(lambda: moving(robot), deadline())
        lost_at = time.monotonic()
        edge.close()  # the router and the inference token go; so does the responder's link
        assert wait_until(lambda: stopped(robot), deadline())
        allowed = agent.watchdog.command_timeout + SPEED / LIMITS.dec_v + CONTROL_PERIOD
        assert came_to_rest(robot, lost_at) - lost_at <= allowed + SCHEDULING_SLACK
        assert wait_until(lambda: agent.state == "stopped_session", deadline())
        assert never_moves(robot, 0.3)
        back = Edge(edge.endpoint)  # the same endpoint: agent and responder reconnect
        stack.callback(back.close)
        assert wait_until(lambda: moving(robot), deadline())
        assert agent.state == "driving"


def test_the_inference_service_coming_and_going_is_heard_between_control_ticks():
    # A control loop that ticks once in 100 s: only events wake it. The agent starts
    # before the edge serves (as a robot whose scans race the service's token).
    endpoint = loopback_endpoint()
    slow = {"control_hz": 0.01, "status_hz": 0.01, "goal_period_s": 3600.0, "command_timeout": 60.0}
    with ExitStack() as stack:
        edge = Edge(endpoint, serving=False)
        stack.callback(edge.close)
        sim = stack.enter_context(SimWorld.from_scenario("open", robots=1))
        robot = sim.robot("r1")
        settings = agent_settings(endpoint).model_copy(update=slow)
        agent = stack.enter_context(RobotAgent("r1", robot, settings))
        assert wait_until(lambda: agent.state == "stopped_session", deadline())
        responder = EchoResponder(endpoint)
        stack.callback(responder.close)
        assert wait_until(lambda: agent.metrics.dropped["session_lost"] >= 2, deadline())
        assert stopped(robot)
        edge.start_serving()  # heard at once: the commands that follow drive the robot
        assert wait_until(lambda: moving(robot), deadline())
        responder.close()  # the robot holds its last command (60 s) ...
        edge.token.undeclare()  # ... until the service goes: it stops without a tick
        assert wait_until(lambda: stopped(robot), deadline(1.0))
        assert agent.state == "stopped_session"


def test_ros2_driver_without_ros2_installed_fails_with_the_install_hint(capsys, monkeypatch):
    import robot_agent.drivers

    # Hide rclpy (the ros2 extra is installed here) to see what a robot without it gets.
    monkeypatch.setitem(sys.modules, "rclpy", None)
    monkeypatch.delitem(sys.modules, "robot_agent.drivers.ros2", raising=False)
    monkeypatch.delattr(robot_agent.drivers, "ros2", raising=False)
    parser = argparse.ArgumentParser()
    agent_command.register(parser.add_subparsers())
    args = parser.parse_args(["agent", "--driver", "ros2", "--robot-id", "r1"])
    assert args.func(args) == 2
    assert "pip install .[ros2]" in capsys.readouterr().err


# -- the simulated robots the agent drives ------------------------------------------------


def test_fleet_robots_start_apart_and_see_each_other():
    sim = SimWorld.from_scenario("open", robots=2)
    first, second = sim.robot("r1"), sim.robot("r2")
    (x1, y1, _), (x2, y2, _) = first.pose, second.pose
    assert math.hypot(x2 - x1, y2 - y1) == pytest.approx(FLEET_SPACING)
    sim.step(0.2)  # the first step takes the scans
    frame = first.read_scan(timeout=0.0)
    assert frame is not None and first.read_scan(timeout=0.0) is None  # each scan read once
    bearing = math.atan2(y2 - y1, x2 - x1)
    beam = int(round((bearing - frame.geometry.angle_min) / frame.geometry.angle_increment))
    # The other robot's side faces r1 at the spacing minus half its width.
    assert frame.ranges[beam] == pytest.approx(FLEET_SPACING - 0.33 / 2, abs=0.05)


def test_a_robot_driving_into_a_wall_is_stopped_and_the_collision_recorded():
    sim = SimWorld.from_scenario("open", robots=1)
    robot = sim.robot("r1")
    robot.apply(-0.3, 0.0, "driving")  # reverse into the wall 2 m behind
    for _ in range(500):
        sim.step(0.05)
    collision = robot.collision
    assert collision is not None and collision.x < 0.5
    assert robot.velocity == (0.0, 0.0)
    assert robot.pose[0] > collision.x  # stopped before the contact pose
    assert robot.trajectory()[-1].state == "driving"
