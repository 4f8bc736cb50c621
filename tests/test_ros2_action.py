"""The NavigateToPose action server against a real edge: a ROS 2 action client sends goals
to the agent's node, the simulated ROS robot drives, the edge's verdicts end the goals."""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager

import pytest
from action_msgs.msg import GoalStatus
from geometry_msgs.msg import PoseStamped
from nav2_msgs.action import NavigateToPose
from netutil import loopback_endpoint
from rclpy.action import ActionClient
from ros2util import (
    DRIVE_S,
    FAR_GOAL,
    GOAL,
    ROS2_MARKS,
    SETTINGS,
    START,
    Rig,
    deadline,
    distance_to,
    private_ros_domain,  # noqa: F401 - autouse
    shim_rig,
)

from common import keys
from common.codec import decode
from common.config import ZenohSettings
from common.messages import GoalResult
from common.transport import open_session_retrying, wait_until
from robot_agent.drivers import ros2_convert as convert
from robot_agent.drivers.ros2_spin import spinning_node

pytestmark = [pytest.mark.timeout(60), *ROS2_MARKS]

# Farther than GlobalPlannerParams.max_canvas_cells (2048 cells of 0.05 m) allows.
UNPLANNABLE_M = 2048 * 0.05 + 50.0


class Navigator:
    """An action client of navigate_to_pose on a node of its own, as RViz's Nav2 panel."""

    def __init__(self, node) -> None:
        self.node = node
        self.client = ActionClient(node, NavigateToPose, "navigate_to_pose")
        self.feedback: list[NavigateToPose.Feedback] = []

    def wait_for_server(self) -> Navigator:
        assert self.client.wait_for_server(timeout_sec=5.0), "no navigate_to_pose server"
        return self

    def send(self, x: float, y: float, frame: str = "odom"):
        goal = NavigateToPose.Goal()
        goal.pose = PoseStamped()
        goal.pose.header.frame_id = frame
        goal.pose.header.stamp = self.node.get_clock().now().to_msg()
        goal.pose.pose.position.x, goal.pose.pose.position.y = x, y
        goal.pose.pose.orientation = convert.quaternion_of(0.0)
        # A first answer can be lost while DDS still matches the reply path (the request
        # path, which wait_for_server checks, matched first): send again after a while
        # (a goal the server did take is then replaced by the new one, as a client's is).
        end = deadline()
        while time.monotonic() < end:
            future = self.client.send_goal_async(
                goal, feedback_callback=lambda msg: self.feedback.append(msg.feedback)
            )
            if wait_until(future.done, time.monotonic() + 2.0):
                handle = future.result()
                assert handle.accepted
                return handle
        raise AssertionError("goal not answered")

    @staticmethod
    def result(handle, timeout: float):
        future = handle.get_result_async()
        assert wait_until(future.done, deadline(timeout)), "no result"
        return future.result()


@contextmanager
def navigation() -> Iterator[tuple[Rig, Navigator]]:
    # The client is made before its node spins (see spinning_node's before_spin).
    made: list[Navigator] = []
    with shim_rig() as rig, spinning_node("test_navigator", lambda n: made.append(Navigator(n))):
        yield rig, made[0].wait_for_server()


@contextmanager
def goal_results(rig: Rig) -> Iterator[list[GoalResult]]:
    """The edge's verdicts on this robot's goals, heard on Zenoh."""
    results: list[GoalResult] = []
    listener = ZenohSettings(listen=[loopback_endpoint()], connect=[rig.endpoint])
    with open_session_retrying(listener) as session:
        session.declare_subscriber(
            keys.robot_key("r1", keys.Topic.GOAL_RESULT),
            lambda sample: results.append(decode(sample.payload, GoalResult)),
        )
        yield results


def test_a_goal_succeeds_with_feedback_on_the_way():
    with navigation() as (rig, nav):
        handle = nav.send(*GOAL)
        outcome = nav.result(handle, DRIVE_S + 5)
        assert outcome.status == GoalStatus.STATUS_SUCCEEDED, outcome.result.error_msg
        assert distance_to(rig.body, GOAL) <= SETTINGS.goal_tolerance + 0.1
        assert rig.body.collision is None
        assert len(nav.feedback) >= 5
        first, last = nav.feedback[0], nav.feedback[-1]
        assert first.current_pose.header.frame_id == "odom"
        assert first.distance_remaining > last.distance_remaining + 1.5
        seconds = [f.navigation_time.sec + f.navigation_time.nanosec * 1e-9 for f in nav.feedback]
        assert seconds == sorted(seconds) and seconds[-1] > 1.0
        assert last.estimated_time_remaining.sec <= first.estimated_time_remaining.sec


def test_a_cancel_mid_route_stops_the_robot_and_the_edge_drops_the_goal():
    with navigation() as (rig, nav), goal_results(rig) as results:
        handle = nav.send(*FAR_GOAL)
        assert wait_until(lambda: rig.body.velocity[0] > 0.2, deadline(10.0)), "never drove"
        cancel = handle.cancel_goal_async()
        assert wait_until(cancel.done, deadline())
        outcome = nav.result(handle, 5.0)
        assert outcome.status == GoalStatus.STATUS_CANCELED
        # Braking from at most 0.5 m/s at 1.5 m/s^2 takes a third of a second.
        assert wait_until(lambda: rig.body.velocity == (0.0, 0.0), deadline(2.0))
        assert wait_until(lambda: any(r.outcome == "cancelled" for r in results), deadline())
        stopped_at = rig.body.pose
        time.sleep(1.0)  # the ended goal is not taken up again
        assert rig.body.pose == stopped_at
        assert distance_to(rig.body, FAR_GOAL) > 1.0


def test_a_goal_the_edge_cannot_reach_is_aborted_with_its_reason_and_the_next_one_goes():
    with navigation() as (rig, nav):
        # Beyond the largest canvas the edge plans on without a map: it has no plan at once.
        handle = nav.send(START[0] + UNPLANNABLE_M, START[1])
        outcome = nav.result(handle, 10.0)
        assert outcome.status == GoalStatus.STATUS_ABORTED
        assert outcome.result.error_code == NavigateToPose.Result.UNKNOWN
        assert "no plan" in outcome.result.error_msg, outcome.result.error_msg
        assert rig.body.collision is None
        assert distance_to(rig.body, START[:2]) < 0.1, "it never set off"
        # The next goal is a goal of its own: reached, whatever became of the one before.
        outcome = nav.result(nav.send(*GOAL), DRIVE_S + 5)
        assert outcome.status == GoalStatus.STATUS_SUCCEEDED, outcome.result.error_msg


def test_a_goal_in_a_frame_tf_does_not_know_is_aborted_as_a_tf_error():
    with navigation() as (rig, nav):
        handle = nav.send(*GOAL, frame="elsewhere")
        outcome = nav.result(handle, 5.0)
        assert outcome.status == GoalStatus.STATUS_ABORTED
        assert outcome.result.error_code == NavigateToPose.Result.TF_ERROR
        assert "'elsewhere'" in outcome.result.error_msg
        assert rig.driver.goal() is None
