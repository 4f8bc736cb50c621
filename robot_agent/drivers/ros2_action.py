"""The `navigate_to_pose` action server (nav2_msgs/NavigateToPose) on the agent's node.

A goal becomes the robot's goal, in the frame the edge plans in (refused with TF_ERROR when
TF cannot take it there), and the edge's verdict on it ends the action: `reached` ->
succeeded, `aborted` -> aborted with the edge's reason in `error_msg`. A cancel request
cancels the goal on the edge too (the agent stops the robot at once and sends GoalCancel)
and ends the action as canceled. A newer goal, from the action or `goal_pose`, or an
operator's, replaces this one, which ends as aborted saying so. Feedback, several times a
second: the robot's pose, the distance left, the time since the goal came, a time left at
the robot's top speed, and the recoveries the edge ran.

The goal's loop runs on the node's executor threads (a reentrant callback group of its
own), so sensor callbacks go on while it waits.
"""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING

from builtin_interfaces.msg import Duration
from geometry_msgs.msg import PoseStamped
from nav2_msgs.action import NavigateToPose
from rclpy.action import ActionServer, CancelResponse, GoalResponse
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.task import Future

from robot_agent.drivers import ros2_convert as convert
from robot_agent.drivers.base import GoalPose
from robot_agent.drivers.ros2_frames import FrameError

if TYPE_CHECKING:
    from robot_agent.drivers.ros2 import Ros2Driver

FEEDBACK_PERIOD_S = 0.2
Result = NavigateToPose.Result


def duration(seconds: float) -> Duration:
    seconds = max(0.0, seconds)
    whole = math.floor(seconds)
    return Duration(sec=int(whole), nanosec=min(int((seconds - whole) * 1e9), 999_999_999))


class NavigateToPoseServer:
    """NavigateToPose for one driver; the driver's agent supplies the outcome."""

    def __init__(self, driver: Ros2Driver, name: str) -> None:
        self._driver = driver
        self._server = ActionServer(
            driver.node,
            NavigateToPose,
            name,
            execute_callback=self._execute,
            goal_callback=self._on_goal,
            cancel_callback=lambda _handle: CancelResponse.ACCEPT,
            callback_group=ReentrantCallbackGroup(),
        )

    def close(self) -> None:
        self._server.destroy()

    def _on_goal(self, _request: NavigateToPose.Goal) -> GoalResponse:
        d = self._driver
        ready = d.active and d.agent is not None and not d.closed
        return GoalResponse.ACCEPT if ready else GoalResponse.REJECT

    async def _execute(self, handle) -> Result:
        d = self._driver
        started = time.monotonic()
        try:
            goal = d.set_goal(d.goal_in_planning_frame(handle.request.pose))
        except FrameError as err:
            d.log.error(f"robot {d.robot_id}: navigate_to_pose: {err}")
            handle.abort()
            return Result(error_code=Result.TF_ERROR, error_msg=str(err))
        d.log.info(
            f"robot {d.robot_id}: navigate_to_pose ({goal.x:.2f}, {goal.y:.2f}) in {goal.frame_id}"
        )
        taken = False
        while True:
            if d.closed or d.agent is None or not d.active:
                handle.abort()
                return Result(error_code=Result.UNKNOWN, error_msg="the agent stopped")
            if handle.is_cancel_requested:
                if d.agent.goal_status()[0] == goal:
                    d.agent.cancel_goal()  # the robot stops; the edge drops the goal
                d.clear_goal(goal)  # and the agent does not take it up later
                handle.canceled()
                return Result(error_msg="cancelled")
            if d.goal() != goal:
                handle.abort()
                return Result(error_code=Result.UNKNOWN, error_msg="replaced by a newer goal")
            followed, goal_id, fields = d.agent.goal_status()
            taken = taken or followed == goal  # the agent takes a new goal within goal_period_s
            if taken and followed != goal:  # then an operator's (`sacplanner goal`) replaced it
                handle.abort()
                return Result(error_code=Result.UNKNOWN, error_msg="replaced by a newer goal")
            if followed == goal and fields.get("goal_id") == goal_id:
                outcome, reason = fields.get("goal_outcome"), fields.get("goal_reason", "")
                if outcome == "reached":
                    handle.succeed()
                    return Result()
                if outcome in ("aborted", "cancelled"):
                    handle.abort()
                    why = reason or outcome
                    return Result(error_code=Result.UNKNOWN, error_msg=f"edge: {why}")
            handle.publish_feedback(self._feedback(goal, started, fields.get("recoveries", 0)))
            await self._pause(FEEDBACK_PERIOD_S)

    async def _pause(self, seconds: float) -> None:
        """Let the node's one executor thread serve its sensors for `seconds` (a one-shot
        timer completes a future this coroutine awaits)."""
        done = Future()
        timer = self._driver.node.create_timer(
            seconds, lambda: None if done.done() else done.set_result(True)
        )
        try:
            await done
        finally:
            self._driver.node.destroy_timer(timer)

    def _feedback(self, goal: GoalPose, started: float, recoveries: int):
        d = self._driver
        odom = d.read_odom()
        feedback = NavigateToPose.Feedback()
        pose = PoseStamped()
        pose.header.frame_id = goal.frame_id
        pose.header.stamp = d.node.get_clock().now().to_msg()
        pose.pose.position.x, pose.pose.position.y = odom.x, odom.y
        pose.pose.orientation = convert.quaternion_of(odom.yaw)
        feedback.current_pose = pose
        distance = math.hypot(goal.x - odom.x, goal.y - odom.y)
        feedback.distance_remaining = float(distance)
        feedback.navigation_time = duration(time.monotonic() - started)
        feedback.estimated_time_remaining = duration(distance / d.agent_settings.robot.limits.v_max)
        feedback.number_of_recoveries = int(recoveries)
        return feedback
