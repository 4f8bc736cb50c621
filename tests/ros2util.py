"""The ROS 2 tests' rig: a private ROS domain, the edge in a thread, a simulated robot behind
ROS 2 topics, and the agent on the ROS 2 driver between them.

A test node plays the robot: a simulated robot (sim.world, sim.lidar, sim.kinematics in
real time) behind `scan` and `odom` at 5 Hz, driven by what arrives on `cmd_vel`; it sends
its goal on `goal_pose` like RViz. The agent runs the ROS 2 driver (its own node and
context) and talks over Zenoh on 127.0.0.1 to the edge services (costmap, waypoint,
inference with the shortest-path planner, no map) in a thread of this process.

Every test session draws its own ROS_DOMAIN_ID and keeps discovery on localhost, so test
runs side by side (or a robot on the LAN) never see each other. A module using the rig
imports `private_ros_domain` (an autouse fixture) and carries `ROS2_MARKS`.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import random
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from typing import Any

import pytest
from geometry_msgs.msg import PoseStamped, TwistStamped
from nav_msgs.msg import Odometry
from netutil import loopback_endpoint
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, qos_profile_sensor_data
from sensor_msgs.msg import LaserScan
from std_msgs.msg import String

from common.config import AgentZenohSettings, ZenohSettings
from common.grid import empty_grid
from common.robot import DriveLimits
from common.transport import wait_until
from robot_agent.agent import AgentSettings, RobotAgent
from robot_agent.drivers import ros2_convert as convert
from robot_agent.drivers.base import SensorFrame
from robot_agent.drivers.ros2 import Ros2Driver
from robot_agent.drivers.ros2_spin import spinning_node
from services.edge import EdgeSettings, run_edge
from sim.driver import SimRobot, SimWorld
from sim.shapes import border_walls, fill_box
from sim.world import World

ROS2_MARKS = [
    pytest.mark.xdist_group("ros2"),  # one ROS domain per worker: all of them on one worker
    pytest.mark.filterwarnings("ignore:module 'sre_:DeprecationWarning"),  # lark, via rosidl
]

WAIT_S = 5.0
ROOM_M = (7.0, 5.0)
START = (1.0, 2.5, 0.0)
GOAL = (3.8, 2.5)  # behind a box: the planner must go round it
BOX = (2.4, 2.55, 0.3, 0.5)  # centre x, y, length, width
FAR_GOAL = (6.3, 1.0)
DRIVE_S = 14.0
LIMITS = DriveLimits()
SETTINGS = AgentSettings()
CONTROL_PERIOD = 1.0 / SETTINGS.control_hz
# How late the agent's and this node's threads may wake on a loaded 2-core machine running
# three test workers (make test). A stop bound here only has to tell the watchdog's stop from
# none; its exact timing is asserted on an injected clock in test_watchdog.py.
SCHEDULING_SLACK = 0.5
TICK_LATENESS_S = 0.15  # how late most (95%) control ticks may come
OUTAGE_S = 1.5


def deadline(seconds: float = WAIT_S) -> float:
    return time.monotonic() + seconds


def _session_domain() -> int:
    """1..100: the xdist workers of one run take consecutive domains from a base the run
    draws (no two of them share one: their nodes would hear each other's /scan and
    /cmd_vel); a run without xdist draws one."""
    worker = os.environ.get("PYTEST_XDIST_WORKER", "")
    run = os.environ.get("PYTEST_XDIST_TESTRUNUID")
    if not worker.startswith("gw") or run is None:
        return random.SystemRandom().randint(1, 100)
    base = int(hashlib.sha256(run.encode()).hexdigest(), 16) % 100
    return 1 + (base + int(worker[2:])) % 100


@pytest.fixture(scope="session", autouse=True)
def private_ros_domain() -> Iterator[None]:
    """A ROS 2 domain of this session's own, discovered on localhost only (read at init)."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("ROS_DOMAIN_ID", str(_session_domain()))
        patch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
        patch.setenv("ROS_STATIC_PEERS", "")
        yield


class Edge:
    """The three edge services on one endpoint, in a thread; stopped and started at will."""

    def __init__(self, endpoint: str):
        self.endpoint = endpoint
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    def start(self) -> Edge:
        settings = EdgeSettings(
            zenoh=ZenohSettings(listen=[self.endpoint]), instance="ros2test", planner="sp"
        )
        self._stop, ready = threading.Event(), threading.Event()
        self._thread = threading.Thread(
            target=run_edge, args=(settings, None, self._stop, ready), daemon=True
        )
        self._thread.start()
        assert ready.wait(WAIT_S), "edge did not come up"
        return self

    def stop(self) -> float:
        """Stop serving; returns when the edge's session is closed (time.monotonic())."""
        if self._thread is not None:
            self._stop.set()
            self._thread.join(WAIT_S)
            assert not self._thread.is_alive(), "edge did not shut down"
            self._thread = None
        return time.monotonic()


# The robot's topics as the agent's node names them by default (the test node is at /).
ROBOT_TOPICS = {
    "scan": "scan",
    "odom": "odom",
    "goal": "goal_pose",
    "cmd_vel": "cmd_vel",
    "status": "sacp_agent/status",
}
ScanFilter = Callable[[int, LaserScan], None]  # (scan number, message) -> edits it in place


class RosRobot:
    """A ROS 2 robot played by `node`: a simulated robot behind scan, odom and cmd_vel."""

    def __init__(
        self,
        node: Node,
        robot: SimRobot,
        scan_filter: ScanFilter | None = None,
        topics: Mapping[str, str] | None = None,
    ):
        self.node, self.robot = node, robot
        self._filter = scan_filter
        self._lock = threading.Lock()
        self.twists: list[tuple[float, float, float]] = []  # (arrival, v, w)
        self.states: list[tuple[float, str]] = []  # (arrival, agent state)
        t = {**ROBOT_TOPICS, **(topics or {})}
        self._scan_pub = node.create_publisher(LaserScan, t["scan"], qos_profile_sensor_data)
        self._odom_pub = node.create_publisher(Odometry, t["odom"], 10)
        self._goal_pub = node.create_publisher(PoseStamped, t["goal"], 1)
        node.create_subscription(TwistStamped, t["cmd_vel"], self._on_twist, 10)  # the default
        latched = QoSProfile(depth=10, durability=DurabilityPolicy.TRANSIENT_LOCAL)
        node.create_subscription(String, t["status"], self._on_status, latched)
        self._closed = threading.Event()
        self._sensors = threading.Thread(target=self._publish_sensors, daemon=True)
        self._sensors.start()

    def send_goal(self, x: float, y: float) -> None:
        """Publish a goal as RViz does, once the agent's node subscribes to it."""
        assert wait_until(lambda: self._goal_pub.get_subscription_count() > 0, deadline())
        msg = PoseStamped()
        msg.header.frame_id = "odom"  # the simulated odom frame is the world's
        msg.header.stamp = self.node.get_clock().now().to_msg()
        msg.pose.position.x, msg.pose.position.y = x, y
        msg.pose.orientation = convert.quaternion_of(0.0)
        self._goal_pub.publish(msg)

    def twists_between(self, t0: float, t1: float) -> list[tuple[float, float, float]]:
        with self._lock:
            return [t for t in self.twists if t0 <= t[0] < t1]

    def states_between(self, t0: float, t1: float) -> list[tuple[float, str]]:
        with self._lock:
            return [s for s in self.states if t0 <= s[0] < t1]

    def state_seen(self, state: str) -> bool:
        with self._lock:
            return any(s == state for _, s in self.states)

    def close(self) -> None:
        self._closed.set()
        self._sensors.join()

    def _on_twist(self, msg: TwistStamped) -> None:
        v, w = msg.twist.linear.x, msg.twist.angular.z
        self.robot.apply(v, w, "ros2")
        with self._lock:
            self.twists.append((time.monotonic(), v, w))

    def _on_status(self, msg: String) -> None:
        with self._lock:
            self.states.append((time.monotonic(), json.loads(msg.data)["state"]))

    def _publish_sensors(self) -> None:
        count = 0
        while not self._closed.is_set():
            frame = self.robot.read_scan(0.1)
            if frame is None:
                continue
            stamp = self.node.get_clock().now().to_msg()
            self._odom_pub.publish(odometry_msg(frame, stamp))  # first: the scan pairs with it
            scan = scan_msg(frame, stamp)
            if self._filter is not None:
                self._filter(count, scan)
            self._scan_pub.publish(scan)
            count += 1


def odometry_msg(frame: SensorFrame, stamp) -> Odometry:
    msg = Odometry()
    msg.header.stamp, msg.header.frame_id, msg.child_frame_id = stamp, "odom", "base_link"
    odom = frame.odom
    msg.pose.pose.position.x, msg.pose.pose.position.y = odom.x, odom.y
    msg.pose.pose.orientation = convert.quaternion_of(odom.yaw)
    msg.twist.twist.linear.x, msg.twist.twist.angular.z = odom.v, odom.w
    return msg


def scan_msg(frame: SensorFrame, stamp) -> LaserScan:
    g = frame.geometry
    msg = LaserScan()
    msg.header.stamp, msg.header.frame_id = stamp, "base_laser"
    msg.angle_min, msg.angle_max, msg.angle_increment = g.angle_min, g.angle_max, g.angle_increment
    msg.range_min, msg.range_max = g.range_min, g.range_max
    msg.ranges = frame.ranges
    return msg


def room_with_box() -> World:
    grid = empty_grid(*ROOM_M, 0.05)
    border_walls(grid, 0.15)
    fill_box(grid, *BOX)
    return World(grid)


@dataclass
class Rig:
    edge: Edge
    body: SimRobot  # the simulated robot's ground truth
    ros: RosRobot
    agent: RobotAgent
    driver: Ros2Driver
    endpoint: str  # the edge's Zenoh endpoint


@contextmanager
def shim_rig(
    scan_filter: ScanFilter | None = None, parameters: Mapping[str, Any] | None = None
) -> Iterator[Rig]:
    """The edge, the robot node and the agent on a Ros2Driver given `parameters`."""
    endpoint = loopback_endpoint()
    with ExitStack() as stack:
        edge = Edge(endpoint).start()
        stack.callback(edge.stop)
        sim = stack.enter_context(SimWorld(room_with_box(), {"r1": (START, None)}, limits=LIMITS))
        ros = RosRobot(
            stack.enter_context(spinning_node("test_robot")), sim.robot("r1"), scan_filter
        )
        stack.callback(ros.close)
        settings = SETTINGS.model_copy(
            update={"zenoh": AgentZenohSettings(connect=[endpoint]), "connect_timeout_s": WAIT_S}
        )
        driver = Ros2Driver("r1", parameters, agent_settings=settings)
        stack.callback(driver.close)
        agent = stack.enter_context(RobotAgent("r1", driver, driver.agent_settings))
        driver.attach(agent)
        yield Rig(edge, sim.robot("r1"), ros, agent, driver, endpoint)


def distance_to(body: SimRobot, goal: tuple[float, float]) -> float:
    x, y, _ = body.pose
    return math.hypot(goal[0] - x, goal[1] - y)


class ManualClock:
    """A clock that moves only when the test moves it."""

    def __init__(self, now: float = 100.0):
        self.now = now

    def __call__(self) -> float:
        return self.now

    def advance(self, seconds: float) -> None:
        self.now += seconds
