"""Plan from where the robot will be when the command arrives, not from where it scanned.

A command answers a scan and starts acting one round trip after it; meanwhile the robot kept
moving under the commands already sent. With compensation on, the edge integrates the scan at
the pose it was taken from (the costmap's obstacles stay where they are) and then moves the
robot's pose in the costmap forward along its measured velocities for the round trip the
robot reports (`Odometry.round_trip_s`), at most `MAX_HORIZON_S`: the waypoint is chosen and
the planner's state built from that predicted pose. The velocities are assumed constant over
the horizon (the commands in flight are not known here); on a clean link the horizon is a few
milliseconds and nothing changes.
"""

from __future__ import annotations

import math

from common.geometry import wrap_angle
from common.messages import Costmap, Odometry

MAX_HORIZON_S = 0.6  # beyond this the robot's own latency guard drops the command anyway


def predict_pose(
    x: float, y: float, yaw: float, v: float, w: float, horizon_s: float
) -> tuple[float, float, float]:
    """The pose after `horizon_s` s at constant (v, w): the exact unicycle arc."""
    if abs(w) < 1e-6:
        return x + v * horizon_s * math.cos(yaw), y + v * horizon_s * math.sin(yaw), yaw
    yaw_end = yaw + w * horizon_s
    radius = v / w
    return (
        x + radius * (math.sin(yaw_end) - math.sin(yaw)),
        y - radius * (math.cos(yaw_end) - math.cos(yaw)),
        wrap_angle(yaw_end),
    )


def compensate(costmap: Costmap, odometry: Odometry) -> Costmap:
    """`costmap` with its robot pose moved forward by the robot's reported round trip."""
    horizon = min(odometry.round_trip_s or 0.0, MAX_HORIZON_S)
    if horizon <= 0.0:
        return costmap
    x, y, yaw = predict_pose(
        costmap.robot_x,
        costmap.robot_y,
        costmap.robot_yaw,
        costmap.robot_v,
        costmap.robot_w,
        horizon,
    )
    return costmap.model_copy(update={"robot_x": x, "robot_y": y, "robot_yaw": yaw})
