"""Conversions between ROS 2 messages and the driver's types, with no node in them.

LiDAR ranges cross unchanged, bit for bit, so the edge sees them as ROS defines them
(REP 117): NaN = no measurement, +inf = no return within range, -inf = too close, and any
finite value outside [range_min, range_max] is invalid. The edge's costmap and the
on-board shield read them that way; rewriting them here would only lose information.
The one change is the beam order of a scan with a negative angle_increment (a LiDAR
spinning clockwise), reversed so that every beam keeps its angle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import PoseStamped, Quaternion, Twist, TwistStamped
from nav_msgs.msg import Odometry
from sensor_msgs.msg import LaserScan

from common.geometry import wrap_angle
from common.robot import ScanGeometry
from robot_agent.drivers.base import GoalPose, OdomReading

DEFAULT_SCAN_FRAME = "base_laser"  # for a scan whose header has no frame_id
DEFAULT_ODOM_FRAME = "odom"
DEFAULT_GOAL_FRAME = "map"


@dataclass(frozen=True)
class SensorMount:
    """Where the LiDAR sits in the robot's base frame (m, rad): the base_link -> laser TF."""

    x: float = 0.0
    y: float = 0.0
    yaw: float = 0.0


def seconds(stamp: Time) -> float:
    """A builtin_interfaces/Time as float seconds."""
    return stamp.sec + stamp.nanosec * 1e-9


def ros_time(t: float) -> Time:
    """Float seconds (>= 0) as a builtin_interfaces/Time."""
    sec = math.floor(t)
    return Time(sec=int(sec), nanosec=min(int(round((t - sec) * 1e9)), 999_999_999))


def yaw_of(q: Quaternion) -> float:
    """Heading (rotation about z) of a quaternion, wrapped to (-pi, pi]."""
    return wrap_angle(math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y**2 + q.z**2)))


def quaternion_of(yaw: float) -> Quaternion:
    """The planar rotation by `yaw` as a quaternion."""
    return Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2.0), w=math.cos(yaw / 2.0))


def scan_ranges(msg: LaserScan) -> np.ndarray:
    """The ranges as a float32 array, NaN / +-inf / out-of-range values untouched."""
    ranges = np.array(msg.ranges, dtype=np.float32)
    return ranges[::-1].copy() if msg.angle_increment < 0 else ranges


def scan_geometry(msg: LaserScan, mount: SensorMount) -> ScanGeometry:
    """Angles and range limits of a scan, with increasing angles, and the sensor's mount."""
    angle_min, angle_max, increment = msg.angle_min, msg.angle_max, msg.angle_increment
    if increment < 0:
        # Reversed beams: the last beam's angle comes first; taken from the beam count,
        # not angle_max, so each beam keeps its own angle even if angle_max is a bit off.
        angle_max = angle_min
        angle_min = angle_min + increment * (len(msg.ranges) - 1)
        increment = -increment
    return ScanGeometry(
        angle_min=angle_min,
        angle_max=angle_max,
        angle_increment=increment,
        range_min=msg.range_min,
        range_max=msg.range_max,
        frame_id=msg.header.frame_id or DEFAULT_SCAN_FRAME,
        sensor_x=mount.x,
        sensor_y=mount.y,
        sensor_yaw=mount.yaw,
    )


def odom_reading(msg: Odometry, stamp: float) -> OdomReading:
    """Pose and body velocities (the twist is in child_frame_id, the base), at `stamp`."""
    pose = msg.pose.pose
    return OdomReading(
        stamp=stamp,
        x=pose.position.x,
        y=pose.position.y,
        yaw=yaw_of(pose.orientation),
        v=msg.twist.twist.linear.x,
        w=msg.twist.twist.angular.z,
        frame_id=msg.header.frame_id or DEFAULT_ODOM_FRAME,
    )


def goal_pose(msg: PoseStamped) -> GoalPose:
    """A goal as RViz's "2D Goal Pose" tool sends it."""
    pose = msg.pose
    return GoalPose(
        x=pose.position.x,
        y=pose.position.y,
        yaw=yaw_of(pose.orientation),
        frame_id=msg.header.frame_id or DEFAULT_GOAL_FRAME,
    )


def twist(v: float, w: float) -> Twist:
    """Body velocities as a Twist (REP 103: x forward, yaw about z)."""
    msg = Twist()
    msg.linear.x = float(v)
    msg.angular.z = float(w)
    return msg


def twist_stamped(v: float, w: float, stamp: Time, frame_id: str) -> TwistStamped:
    msg = TwistStamped()
    msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    msg.twist = twist(v, w)
    return msg
