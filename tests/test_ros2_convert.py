"""ROS 2 message conversions, and that REP 117 range semantics survive them to the edge.

No node here: real ROS 2 message objects, the wire codec and the costmap stage.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from geometry_msgs.msg import PoseStamped, Quaternion
from nav_msgs.msg import Odometry as RosOdometry
from sensor_msgs.msg import LaserScan as RosLaserScan

from common.codec import decode, encode
from common.costmap import LETHAL, CostmapParams
from common.messages import LaserScan, Odometry
from robot_agent.drivers import ros2_convert as convert
from robot_agent.shield import scan_points
from services.costmap.stage import CostmapStage

BEAMS = 36  # 10 degrees apart: one beam's cells are far from its neighbours'
RANGE_MIN, RANGE_MAX = 0.1, 8.0
WALL_M = 3.0
OBSTACLE_M = 2.0  # on beam 0 (straight ahead) in the first scan


def ros_scan(ranges, increment: float = 2 * math.pi / BEAMS, frame_id: str = "laser"):
    msg = RosLaserScan()
    msg.header.frame_id = frame_id
    msg.angle_min = 0.0 if increment > 0 else 2 * math.pi - abs(increment)
    msg.angle_increment = increment
    msg.angle_max = msg.angle_min + increment * (len(ranges) - 1)
    msg.range_min, msg.range_max = RANGE_MIN, RANGE_MAX
    msg.ranges = np.asarray(ranges, np.float32)
    return msg


def wire_scan(msg: RosLaserScan, seq: int) -> LaserScan:
    """What the agent sends for a ROS scan, after a trip through the codec."""
    g = convert.scan_geometry(msg, convert.SensorMount())
    scan = LaserScan(
        robot_id="r1",
        seq=seq,
        stamp=float(seq),
        angle_min=g.angle_min,
        angle_max=g.angle_max,
        angle_increment=g.angle_increment,
        range_min=g.range_min,
        range_max=g.range_max,
        ranges=convert.scan_ranges(msg),
    )
    return decode(encode(scan), LaserScan)


def test_ranges_cross_bit_for_bit_including_nan_inf_and_out_of_range():
    special = [math.nan, math.inf, -math.inf, 0.0, RANGE_MIN / 2, RANGE_MAX + 5.0, 1.5]
    ranges = convert.scan_ranges(ros_scan(special))
    assert ranges.dtype == np.float32
    assert np.array_equal(ranges, np.asarray(special, np.float32), equal_nan=True)
    assert np.signbit(ranges[2]) and np.isinf(ranges[2])  # -inf stays "too close"


def test_a_clockwise_scan_is_reversed_and_every_beam_keeps_its_angle():
    increment = -2 * math.pi / BEAMS
    msg = ros_scan(np.arange(1, BEAMS + 1, dtype=np.float32), increment)
    g = convert.scan_geometry(msg, convert.SensorMount(0.1, 0.0, math.pi))
    ranges = convert.scan_ranges(msg)
    assert g.angle_increment == pytest.approx(-increment)
    assert g.angle_max == pytest.approx(msg.angle_min)
    assert (g.sensor_x, g.sensor_yaw, g.frame_id) == (pytest.approx(0.1), math.pi, "laser")
    for beam, value in enumerate(msg.ranges):
        angle = msg.angle_min + increment * beam
        mine = np.flatnonzero(ranges == value)[0]
        assert g.angle_min + g.angle_increment * mine == pytest.approx(angle, abs=1e-5)


def test_odometry_goal_and_quaternions():
    for yaw in (0.0, 0.7, -2.5, math.pi):
        assert convert.yaw_of(convert.quaternion_of(yaw)) == pytest.approx(yaw)
    # Yaw 0.8 then a roll of 10 degrees (q = q_yaw * q_roll): the heading is still 0.8.
    half_roll, half_yaw = math.radians(10) / 2, 0.4
    q = Quaternion(
        x=math.sin(half_roll) * math.cos(half_yaw),
        y=math.sin(half_roll) * math.sin(half_yaw),
        z=math.cos(half_roll) * math.sin(half_yaw),
        w=math.cos(half_roll) * math.cos(half_yaw),
    )
    assert convert.yaw_of(q) == pytest.approx(0.8)

    odom = RosOdometry()
    odom.pose.pose.position.x, odom.pose.pose.position.y = 1.0, -2.0
    odom.pose.pose.orientation = convert.quaternion_of(1.0)
    odom.twist.twist.linear.x, odom.twist.twist.angular.z = 0.4, -0.3
    reading = convert.odom_reading(odom, stamp=12.5)
    assert (reading.x, reading.y, reading.v, reading.w) == (1.0, -2.0, 0.4, -0.3)
    assert reading.yaw == pytest.approx(1.0)
    assert (reading.stamp, reading.frame_id) == (12.5, "odom")  # header without a frame

    goal = PoseStamped()
    goal.header.frame_id = "odom"
    goal.pose.position.x = 3.0
    goal.pose.orientation = convert.quaternion_of(-1.0)
    pose = convert.goal_pose(goal)
    assert (pose.x, pose.y, pose.frame_id) == (3.0, 0.0, "odom")
    assert pose.yaw == pytest.approx(-1.0)

    t = convert.ros_time(1234.000_000_9996)
    assert (t.sec, t.nanosec) == (1234, 1000)
    assert convert.seconds(t) == pytest.approx(1234.000001)


def costmap_cost_on_beam_0(second_beam_0: float) -> int:
    """Cost, after two scans, of the cell where the first scan saw an obstacle on beam 0."""
    stage = CostmapStage(CostmapParams(inflation_radius=0.0))
    odom = Odometry(robot_id="r1", seq=0, stamp=0.0, x=0.0, y=0.0, yaw=0.0, v=0.0, w=0.0)
    first = np.full(BEAMS, WALL_M, np.float32)
    first[0] = OBSTACLE_M
    stage.update(wire_scan(ros_scan(first), 0), odom)
    second = first.copy()
    second[0] = second_beam_0
    costmap = stage.update(wire_scan(ros_scan(second), 1), odom.model_copy(update={"seq": 1}))
    col = int(math.floor((OBSTACLE_M - costmap.origin_x) / costmap.resolution))
    row = int(math.floor((0.0 - costmap.origin_y) / costmap.resolution))
    return int(costmap.data[row, col])


@pytest.mark.parametrize(
    ("beam", "kept"),
    [
        (math.nan, True),  # no measurement: neither marks nor clears
        (-math.inf, True),  # too close to measure: says nothing about 2 m out
        (RANGE_MIN / 2, True),  # below range_min: invalid, ignored
        (math.inf, False),  # no return within range: the space ahead is free
        (WALL_M, False),  # a real return further out clears what is in front of it
    ],
)
def test_costmap_reads_converted_ranges_as_ros_defines_them(beam, kept):
    cost = costmap_cost_on_beam_0(beam)
    assert (cost == LETHAL) is kept


def test_shield_keeps_only_real_measurements_of_a_converted_scan():
    ranges = [math.nan, math.inf, -math.inf, RANGE_MIN / 2, RANGE_MAX + 1.0, 1.0] + [2.0] * 30
    points = scan_points(wire_scan(ros_scan(ranges), 0))
    assert len(points) == BEAMS - 5
    assert np.allclose(np.hypot(points[:, 0], points[:, 1])[0], 1.0)
