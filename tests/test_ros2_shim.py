"""The ROS 2 driver end to end: a ROS 2 robot, the on-board agent, real Zenoh, a real edge.

A test node plays the robot: a simulated robot (sim.world, sim.lidar, sim.kinematics in
real time) behind `scan` and `odom` at 5 Hz, driven by what arrives on `cmd_vel`; it sends
its goal on `goal_pose` like RViz. The agent runs the ROS 2 driver (its own node and
context) and talks over Zenoh on 127.0.0.1 to the edge services (costmap, waypoint,
inference with the shortest-path planner, no map) in a thread of this process.

Every test session draws its own ROS_DOMAIN_ID and keeps discovery on localhost, so test
runs side by side (or a robot on the LAN) never see each other.
"""

from __future__ import annotations

import argparse
import json
import math
import random
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass

import numpy as np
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
from robot_agent.agent import STOPPED_STATES, AgentSettings, RobotAgent
from robot_agent.drivers import ros2_convert as convert
from robot_agent.drivers.base import SensorFrame
from robot_agent.drivers.ros2 import Ros2Driver
from robot_agent.drivers.ros2_spin import spinning_node
from sacplanner.commands import agent as agent_command
from services.edge import EdgeSettings, run_edge
from sim.driver import SimRobot, SimWorld
from sim.shapes import border_walls, fill_box
from sim.world import World

pytestmark = [
    pytest.mark.timeout(30),  # a hang guard; each test is built to end within 20 s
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


@pytest.fixture(scope="session", autouse=True)
def private_ros_domain() -> Iterator[None]:
    """A ROS 2 domain of this session's own, discovered on localhost only (read at init)."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("ROS_DOMAIN_ID", str(random.SystemRandom().randint(1, 100)))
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


ScanFilter = Callable[[int, LaserScan], None]  # (scan number, message) -> edits it in place


class RosRobot:
    """A ROS 2 robot played by `node`: a simulated robot behind scan, odom and cmd_vel."""

    def __init__(self, node: Node, robot: SimRobot, scan_filter: ScanFilter | None = None):
        self.node, self.robot = node, robot
        self._filter = scan_filter
        self._lock = threading.Lock()
        self.twists: list[tuple[float, float, float]] = []  # (arrival, v, w)
        self.states: list[tuple[float, str]] = []  # (arrival, agent state)
        self._scan_pub = node.create_publisher(LaserScan, "scan", qos_profile_sensor_data)
        self._odom_pub = node.create_publisher(Odometry, "odom", 10)
        self._goal_pub = node.create_publisher(PoseStamped, "goal_pose", 1)
        node.create_subscription(TwistStamped, "cmd_vel", self._on_twist, 10)  # the default
        latched = QoSProfile(depth=10, durability=DurabilityPolicy.TRANSIENT_LOCAL)
        node.create_subscription(String, "sacp_agent/status", self._on_status, latched)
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


@contextmanager
def shim_rig(scan_filter: ScanFilter | None = None) -> Iterator[Rig]:
    endpoint = loopback_endpoint()
    with ExitStack() as stack:
        edge = Edge(endpoint).start()
        stack.callback(edge.stop)
        sim = stack.enter_context(SimWorld(room_with_box(), {"r1": (START, None)}, limits=LIMITS))
        ros = RosRobot(
            stack.enter_context(spinning_node("test_robot")), sim.robot("r1"), scan_filter
        )
        stack.callback(ros.close)
        driver = Ros2Driver("r1")
        stack.callback(driver.close)
        settings = SETTINGS.model_copy(
            update={"zenoh": AgentZenohSettings(connect=[endpoint]), "connect_timeout_s": WAIT_S}
        )
        agent = stack.enter_context(RobotAgent("r1", driver, settings))
        yield Rig(edge, sim.robot("r1"), ros, agent)


def distance_to(body: SimRobot, goal: tuple[float, float]) -> float:
    x, y, _ = body.pose
    return math.hypot(goal[0] - x, goal[1] - y)


def drives_to_goal(rig: Rig) -> None:
    rig.ros.send_goal(*GOAL)
    reached = wait_until(
        lambda: distance_to(rig.body, GOAL) <= SETTINGS.goal_tolerance, deadline(DRIVE_S)
    )
    assert reached, f"robot at {rig.body.pose}, {distance_to(rig.body, GOAL):.2f} m from goal"
    assert rig.body.collision is None
    assert max(abs(p.y - START[1]) for p in rig.body.trajectory()) > 0.3, "went round the box"


def test_robot_drives_round_a_box_to_the_goal_sent_on_goal_pose():
    with shim_rig() as rig:
        drives_to_goal(rig)
        assert wait_until(lambda: rig.ros.state_seen("goal_reached"), deadline())
        assert rig.agent.metrics.accepted > 0


def test_edge_outage_gives_zero_twists_at_the_control_rate_then_the_robot_moves_on():
    with shim_rig() as rig:
        rig.ros.send_goal(*FAR_GOAL)
        assert wait_until(lambda: rig.body.velocity[0] > 0.2, deadline(2 * WAIT_S))
        t_asked = time.monotonic()
        t_down = rig.edge.stop()
        time.sleep(OUTAGE_S)
        t_restart = time.monotonic()
        twists = rig.ros.twists_between(t_asked, t_restart)
        stops = [t for t, s in rig.ros.states_between(t_asked, t_restart) if s in STOPPED_STATES]

        # The watchdog's stop starts within its timeout + one control tick of the edge's
        # last possible command, and brakes to zero within the deceleration limit.
        assert stops, "the agent never reported a stop"
        assert stops[0] <= t_down + SETTINGS.command_timeout + CONTROL_PERIOD + SCHEDULING_SLACK
        before = rig.ros.twists_between(t_asked - 0.5, t_asked)
        braking_s = max(max(abs(v) / LIMITS.dec_v, abs(w) / LIMITS.acc_w) for _, v, w in before)
        zero_by = stops[0] + braking_s + CONTROL_PERIOD + SCHEDULING_SLACK
        zeros = [t for t, v, w in twists if v == 0.0 and w == 0.0]
        assert zeros and zeros[0] <= zero_by
        # ... and goes on commanding zero at the control rate: the base never goes unfed.
        after = [(t, v, w) for t, v, w in twists if t >= zeros[0]]
        moving = [(round(t - t_down, 3), v, w) for t, v, w in after if v != 0.0 or w != 0.0]
        states = [(round(t - t_down, 3), s) for t, s in rig.ros.states_between(t_asked, t_restart)]
        assert not moving, (
            f"twists after the first zero (s after the edge went): {moving}; "
            f"first zero at {zeros[0] - t_down:.3f} s; states {states}"
        )
        gaps = np.diff([t for t, _, _ in after])
        assert len(after) >= 0.7 * (t_restart - zeros[0]) / CONTROL_PERIOD
        # At the control rate, never silent: a busy CI box may delay one tick, not go quiet.
        assert np.percentile(gaps, 95) <= CONTROL_PERIOD + TICK_LATENESS_S
        assert gaps.max() <= 0.5
        assert rig.body.velocity == (0.0, 0.0)

        rig.edge.start()
        assert wait_until(lambda: rig.body.velocity[0] > 0.2, deadline(2 * WAIT_S)), "no resume"
        assert rig.body.collision is None


def corrupt_beams(count: int, msg: LaserScan) -> None:
    """What real LiDARs send: NaN dropouts, -inf (too close), 0.0 and over-range returns,
    a scan of NaN now and then, and now and then a scan no ROS consumer can read."""
    ranges = np.asarray(msg.ranges, np.float32)
    if count % 7 == 3:
        msg.range_max = 0.0  # below range_min: malformed, the agent must skip it
        return
    if count % 5 == 2:
        ranges[:] = np.nan
    else:
        ranges[0::11] = np.nan
        ranges[3::11] = -np.inf
        ranges[6::11] = 0.0  # below range_min: invalid (older drivers' "no return")
        ranges[9::11] = msg.range_max + 1.0
    msg.ranges = ranges


def test_nan_inf_and_out_of_range_scans_leave_the_agent_driving():
    with shim_rig(corrupt_beams) as rig:
        drives_to_goal(rig)
        sent = rig.agent.metrics.scans_sent
        assert wait_until(lambda: rig.agent.metrics.scans_sent > sent + 2, deadline())


def test_agent_command_runs_the_ros2_driver_with_ros_args_from_the_environment(monkeypatch):
    endpoint = loopback_endpoint()
    stamped: list[TwistStamped] = []
    with ExitStack() as stack:
        edge = Edge(endpoint).start()
        stack.callback(edge.stop)
        base = stack.enter_context(spinning_node("test_base"))
        base.create_subscription(TwistStamped, "platform/cmd_vel", stamped.append, 10)
        monkeypatch.setenv(
            "SACP_ROS_ARGS",
            "-r cmd_vel:=platform/cmd_vel -p cmd_vel_stamped:=true -p base_frame:=base_footprint",
        )
        parser = argparse.ArgumentParser()
        agent_command.register(parser.add_subparsers())
        argv = ["agent", "--driver", "ros2", "--connect", endpoint, "--duration", "2"]
        args = parser.parse_args(argv)
        assert args.func(args) == 0
    # No goal: the agent holds the robot still, commanding zero at the control rate.
    assert len(stamped) >= 0.7 * 2.0 / CONTROL_PERIOD
    assert all(m.header.frame_id == "base_footprint" for m in stamped)
    assert all(m.twist.linear.x == 0.0 and m.twist.angular.z == 0.0 for m in stamped)
    assert stamped[-1].header.stamp.sec > 0


class ManualClock:
    """A clock that moves only when the test moves it."""

    def __init__(self, now: float = 100.0):
        self.now = now

    def __call__(self) -> float:
        return self.now

    def advance(self, seconds: float) -> None:
        self.now += seconds


def test_scans_wait_for_fresh_odometry_and_a_fast_lidar_is_brought_down_to_the_scan_rate():
    clock = ManualClock()
    driver = Ros2Driver("r1", {"scan_rate_hz": 5.0, "max_odom_age_s": 0.3}, clock=clock)
    try:
        scan = LaserScan(angle_increment=0.1, range_max=8.0, ranges=[1.0])
        # The node's own callbacks, called as its executor would, each at a time set on
        # the driver's clock: what a message meets on arrival does not depend on when
        # this machine gets round to delivering it.
        driver._on_scan(scan)
        assert driver.read_scan(0.0) is None, "forwarded without odometry"
        driver._on_odom(Odometry())
        clock.advance(0.31)
        driver._on_scan(scan)
        assert driver.read_scan(0.0) is None, "forwarded with stale odometry"

        def lidar(period_s: float, scans: int) -> list[float]:
            """Scans every `period_s` with fresh odometry; the stamps of those forwarded."""
            stamps = []
            for _ in range(scans):
                clock.advance(period_s)
                driver._on_odom(Odometry())
                driver._on_scan(scan)
                if (frame := driver.read_scan(0.0)) is not None:
                    stamps.append(frame.stamp)
            return stamps

        fast = lidar(0.05, 20)  # 1 s of a 20 Hz LiDAR: one scan in four
        assert len(fast) == 5 and np.allclose(np.diff(fast), 0.2)
        early = lidar(0.19, 5)  # a 5 Hz LiDAR running 5% fast is not halved
        assert len(early) == 5

        # Over ROS 2: scans and odometry on their topics come out as frames.
        clock.advance(1.0)
        with spinning_node("test_sensors") as node:
            scans = node.create_publisher(LaserScan, "scan", qos_profile_sensor_data)
            odoms = node.create_publisher(Odometry, "odom", 10)
            assert wait_until(
                lambda: scans.get_subscription_count() and odoms.get_subscription_count(),
                deadline(),
            )

            def forwarded() -> bool:
                odoms.publish(Odometry())
                scans.publish(scan)
                return driver.read_scan(0.1) is not None

            assert wait_until(forwarded, deadline())
    finally:
        driver.close()
