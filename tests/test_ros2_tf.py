"""TF in the ROS 2 driver: the planar transform buffer, and real /tf and /tf_static
publishers giving the LiDAR mount, the map pose the edge receives, and goal frames."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

import pytest
from geometry_msgs.msg import PoseStamped, TransformStamped
from nav_msgs.msg import Odometry
from netutil import loopback_endpoint
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from ros2util import (
    ROS2_MARKS,
    START,
    ManualClock,
    deadline,
    private_ros_domain,  # noqa: F401 - autouse
    shim_rig,
)
from sensor_msgs.msg import LaserScan
from tf2_msgs.msg import TFMessage

from common import keys
from common.codec import decode
from common.config import ZenohSettings
from common.messages import Odometry as WireOdometry
from common.transport import open_session_retrying, wait_until
from robot_agent.drivers import ros2_convert as convert
from robot_agent.drivers.ros2 import Ros2Driver
from robot_agent.drivers.ros2_spin import spinning_node
from robot_agent.drivers.ros2_tf import Pose2D, TransformBuffer

pytestmark = [pytest.mark.timeout(40), *ROS2_MARKS]

STATIC_QOS = QoSProfile(
    depth=10, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL
)
MAP_FROM_ODOM = Pose2D(2.0, -1.0, math.pi / 2)


def transform(parent: str, child: str, pose: Pose2D, stamp) -> TransformStamped:
    t = TransformStamped()
    t.header.frame_id, t.header.stamp, t.child_frame_id = parent, stamp, child
    t.transform.translation.x, t.transform.translation.y = pose.x, pose.y
    t.transform.rotation = convert.quaternion_of(pose.yaw)
    return t


def close(a: Pose2D, b: Pose2D, tol: float = 1e-6) -> bool:
    yaw = math.atan2(math.sin(a.yaw - b.yaw), math.cos(a.yaw - b.yaw))
    return math.hypot(a.x - b.x, a.y - b.y) < tol and abs(yaw) < tol


def test_the_buffer_composes_chains_inverts_and_forgets_stale_dynamic_links():
    clock = ManualClock()
    tf = TransformBuffer(clock, max_age_s=1.0)
    tf.set("map", "odom", MAP_FROM_ODOM, static=False)
    tf.set("odom", "base_link", Pose2D(1.0, 0.0, 0.0), static=False)
    tf.set("/base_link", "laser", Pose2D(0.2, 0.0, math.pi), static=True)
    # laser in map: map->odom, odom->base_link, base_link->laser composed.
    expected = MAP_FROM_ODOM.compose(Pose2D(1.0, 0.0, 0.0)).compose(Pose2D(0.2, 0.0, math.pi))
    assert close(tf.lookup("map", "laser"), expected)
    assert close(expected, Pose2D(2.0, 0.2, -math.pi / 2))  # worked by hand
    assert close(tf.lookup("laser", "map"), expected.inverse())
    assert close(expected.compose(expected.inverse()), Pose2D())
    assert tf.lookup("map", "unknown") is None
    clock.advance(1.5)  # the dynamic links go stale, the static one stays
    assert tf.lookup("map", "laser") is None
    assert close(tf.lookup("base_link", "laser"), Pose2D(0.2, 0.0, math.pi))


@contextmanager
def lone_driver(parameters: dict) -> Iterator[Ros2Driver]:
    driver = Ros2Driver("r1", {"scan_rate_hz": 0.0, **parameters})
    try:
        yield driver
    finally:
        driver.close()


def test_the_lidar_mount_comes_from_tf_static_and_falls_back_on_the_parameters():
    params = {"laser_x": 0.1, "laser_y": 0.0, "laser_yaw": 0.0}
    with lone_driver(params) as driver, spinning_node("test_tf") as node:
        scans = node.create_publisher(LaserScan, "scan", qos_profile_sensor_data)
        odoms = node.create_publisher(Odometry, "odom", 10)
        static = node.create_publisher(TFMessage, "/tf_static", STATIC_QOS)
        scan = LaserScan(angle_increment=0.1, range_max=8.0, ranges=[1.0])
        scan.header.frame_id = "front_laser"

        def mount() -> tuple[float, float, float] | None:
            odoms.publish(Odometry())
            scans.publish(scan)
            frame = driver.read_scan(0.2)
            g = None if frame is None else frame.geometry
            return None if g is None else (g.sensor_x, g.sensor_y, g.sensor_yaw)

        assert wait_until(lambda: mount() == (0.1, 0.0, 0.0), deadline()), "the fallback"
        mounted = Pose2D(0.25, -0.05, math.pi)
        stamp = node.get_clock().now().to_msg()
        mount_tf = transform("base_link", "front_laser", mounted, stamp)
        static.publish(TFMessage(transforms=[mount_tf]))

        def from_tf() -> bool:
            got = mount()
            return got is not None and close(Pose2D(*got), mounted)

        assert wait_until(from_tf, deadline()), mount()


class TfBroadcaster:
    """Publishes `parent -> child` on /tf at 20 Hz, as a localiser does, until closed."""

    def __init__(self, node, parent: str, child: str, pose: Pose2D) -> None:
        self._pub = node.create_publisher(TFMessage, "/tf", 10)
        self._node, self._frames, self.pose = node, (parent, child), pose
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(0.05):
            stamp = self._node.get_clock().now().to_msg()
            self._pub.publish(TFMessage(transforms=[transform(*self._frames, self.pose, stamp)]))

    def close(self) -> None:
        self._stop.set()
        self._thread.join()


def test_with_a_map_the_edge_gets_the_pose_from_map_to_odom_and_the_odometry():
    with shim_rig(parameters={"global_frame": "map"}) as rig:
        received: list[WireOdometry] = []
        key = keys.robot_key("r1", keys.Topic.ODOM)
        # A peer that listens: gossip through the edge brings the agent to it.
        listener = ZenohSettings(listen=[loopback_endpoint()], connect=[rig.endpoint])
        with open_session_retrying(listener) as session:
            session.declare_subscriber(
                key, lambda sample: received.append(decode(sample.payload, WireOdometry))
            )
            # No map -> odom yet: nothing is sent (a pose in the wrong frame would misplace
            # every obstacle).
            assert not wait_until(lambda: bool(received), deadline(1.0))
            with spinning_node("test_localiser") as node:
                broadcaster = TfBroadcaster(node, "map", "odom", MAP_FROM_ODOM)
                try:
                    assert wait_until(lambda: bool(received), deadline()), "no odometry sent"
                finally:
                    broadcaster.close()
        latest = received[-1]
        assert latest.frame_id == "map"
        expected = MAP_FROM_ODOM.compose(Pose2D(*START))  # the robot stands at START in odom
        assert close(Pose2D(latest.x, latest.y, latest.yaw), expected, tol=0.02), latest


def test_goals_in_another_frame_are_transformed_or_refused_with_a_clear_error(capfd):
    console: list[str] = []  # the agent node's log lines, as ROS prints them

    def refusals() -> int:
        console.extend(capfd.readouterr().err.splitlines())
        return sum(
            "[sacp_agent]" in line and "goal refused" in line and "'elsewhere'" in line
            for line in console
        )

    with spinning_node("test_goals") as node, lone_driver({}) as driver:
        goals = node.create_publisher(PoseStamped, "goal_pose", 1)
        assert wait_until(lambda: goals.get_subscription_count() > 0, deadline())

        def goal(frame: str, x: float, y: float) -> PoseStamped:
            msg = PoseStamped()
            msg.header.frame_id, msg.header.stamp = frame, node.get_clock().now().to_msg()
            msg.pose.position.x, msg.pose.position.y = x, y
            msg.pose.orientation = convert.quaternion_of(0.0)
            return msg

        # Sent again each second until one is refused: a first sample can be lost while DDS
        # still matches the agent's reader (it was, once, in CI's busiest minute).
        sent, end = 0, deadline()
        while refusals() == 0 and time.monotonic() < end:
            goals.publish(goal("elsewhere", 3.0, 1.0))
            sent += 1
            wait_until(lambda: refusals() > 0, min(end, time.monotonic() + 1.0))
        assert refusals() > 0, console
        assert driver.goal() is None, "a goal TF cannot place is not used"
        refused = sum("goal refused" in line for line in console)
        assert 1 <= refused <= sent, "one error per goal sent, never more"

        # map -> odom known: a goal in map is carried into odom, where the edge plans.
        broadcaster = TfBroadcaster(node, "map", "odom", Pose2D(1.0, 0.0, 0.0))
        try:
            known = lambda: driver.frames.tf.lookup("odom", "map") is not None  # noqa: E731
            assert wait_until(known, deadline())
            goals.publish(goal("map", 3.0, 1.0))
            assert wait_until(lambda: driver.goal() is not None, deadline())
        finally:
            broadcaster.close()
        placed = driver.goal()
        assert placed.frame_id == "odom"
        assert math.isclose(placed.x, 2.0, abs_tol=1e-6) and math.isclose(placed.y, 1.0)
