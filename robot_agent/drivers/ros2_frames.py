"""Which frame each thing is in, and the transforms that bring it to the edge's frame.

The edge plans in one frame, the *planning frame*: the odometry's own frame, or
`global_frame` (`map`) when one is set, the odometry's pose then carried into it by the
`map -> odom` transform a localiser publishes on TF. The LiDAR's mount on the base comes
from TF (`base_link -> laser`) when there, else from the laser_* parameters. A goal in
another frame is carried into the planning frame when TF connects the two, and refused
with a `FrameError` saying so when it does not.
"""

from __future__ import annotations

from dataclasses import replace

from robot_agent.drivers.base import GoalPose, OdomReading
from robot_agent.drivers.ros2_convert import DEFAULT_ODOM_FRAME, SensorMount
from robot_agent.drivers.ros2_params import DriverParams
from robot_agent.drivers.ros2_tf import Pose2D, TransformBuffer


class FrameError(ValueError):
    """Something is in a frame TF does not connect to the planning frame."""


class Frames:
    """The planning frame, the LiDAR mount and goal transforms, over one TransformBuffer."""

    def __init__(self, params: DriverParams, tf: TransformBuffer) -> None:
        self.params, self.tf = params, tf
        self._global_from_odom: Pose2D | None = None  # the newest map -> odom found

    def planning_frame(self, odom_frame: str | None) -> str:
        return self.params.global_frame or odom_frame or DEFAULT_ODOM_FRAME

    def mount(self, scan_frame: str) -> tuple[SensorMount, bool]:
        """The LiDAR's pose in the base frame, and whether TF gave it."""
        if self.params.laser_from_tf:
            pose = self.tf.lookup(self.params.base_frame, scan_frame)
            if pose is not None:
                return SensorMount(pose.x, pose.y, pose.yaw), True
        return self.params.mount, False

    def to_planning(self, odom: OdomReading) -> OdomReading | None:
        """The odometry's pose in the planning frame; None while TF has no fresh transform
        from the odometry's frame to it."""
        target = self.planning_frame(odom.frame_id)
        if target == odom.frame_id:
            return odom
        offset = self.tf.lookup(target, odom.frame_id)
        if offset is None:
            return None
        self._global_from_odom = offset
        return _moved(odom, offset, target)

    def to_planning_latest(self, odom: OdomReading) -> OdomReading:
        """As to_planning, with the newest transform found even if it has gone stale: the
        control loop's pose stays in the frame its scans were in."""
        target = self.planning_frame(odom.frame_id)
        if target == odom.frame_id:
            return odom
        fresh = self.to_planning(odom)
        if fresh is not None:
            return fresh
        offset = self._global_from_odom or Pose2D()
        return _moved(odom, offset, target)

    def goal(self, goal: GoalPose, odom_frame: str | None) -> GoalPose:
        """`goal` in the planning frame; FrameError when TF cannot take it there."""
        target = self.planning_frame(odom_frame)
        if goal.frame_id in ("", target):
            return replace(goal, frame_id=target)
        offset = self.tf.lookup(target, goal.frame_id)
        if offset is None:
            known = ", ".join(sorted(self.tf.frames())) or "none"
            raise FrameError(
                f"goal refused: it is in frame {goal.frame_id!r} and TF has no transform from "
                f"{goal.frame_id!r} to {target!r}, the frame the edge plans in (frames on TF: "
                f"{known}); send it in {target!r} or publish the transform"
            )
        pose = offset.compose(Pose2D(goal.x, goal.y, goal.yaw))
        return replace(goal, x=pose.x, y=pose.y, yaw=pose.yaw, frame_id=target)


def _moved(odom: OdomReading, offset: Pose2D, frame_id: str) -> OdomReading:
    pose = offset.compose(Pose2D(odom.x, odom.y, odom.yaw))
    return replace(odom, x=pose.x, y=pose.y, yaw=pose.yaw, frame_id=frame_id)
