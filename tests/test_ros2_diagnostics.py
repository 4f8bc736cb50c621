"""What the agent's node tells a ROS user: /diagnostics from the agent's state, and the
edge's plan, waypoint and local costmap republished for RViz."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import OccupancyGrid, Path
from rclpy.qos import DurabilityPolicy, QoSProfile
from ros2util import (
    FAR_GOAL,
    GOAL,
    ROS2_MARKS,
    deadline,
    private_ros_domain,  # noqa: F401 - autouse
    shim_rig,
)

from common.transport import wait_until
from robot_agent.agent import STOPPED_STATES
from robot_agent.drivers.ros2_rviz import occupancy
from robot_agent.drivers.ros2_spin import spinning_node

pytestmark = [pytest.mark.timeout(60), *ROS2_MARKS]

LATCHED = QoSProfile(depth=10, durability=DurabilityPolicy.TRANSIENT_LOCAL)


class Heard:
    """Messages of one topic with their arrival times."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.items: list[tuple[float, object]] = []

    def __call__(self, msg) -> None:
        with self._lock:
            self.items.append((time.monotonic(), msg))

    def between(self, t0: float, t1: float) -> list:
        with self._lock:
            return [m for t, m in self.items if t0 <= t < t1]

    def any(self, check) -> bool:
        with self._lock:
            return any(check(m) for _, m in self.items)


def values(status: DiagnosticStatus) -> dict[str, str]:
    return {kv.key: kv.value for kv in status.values}


def agent_statuses(heard: Heard, t0: float, t1: float) -> list[DiagnosticStatus]:
    return [s for array in heard.between(t0, t1) for s in array.status if s.hardware_id == "r1"]


def test_diagnostics_at_1_hz_report_the_watchdog_stopping_when_the_edge_is_killed():
    heard = Heard()
    with shim_rig() as rig, spinning_node("test_monitor") as node:
        node.create_subscription(DiagnosticArray, "/diagnostics", heard, 10)
        rig.ros.send_goal(*FAR_GOAL)
        assert wait_until(lambda: rig.body.velocity[0] > 0.2, deadline(10.0)), "never drove"

        def driving_ok(array) -> bool:
            return any(
                s.level == DiagnosticStatus.OK and values(s)["watchdog"] == "driving"
                for s in array.status
            )

        assert wait_until(lambda: heard.any(driving_ok), deadline())
        t0 = time.monotonic()
        time.sleep(3.0)
        in_3s = agent_statuses(heard, t0, time.monotonic())
        assert 2 <= len(in_3s) <= 4, f"{len(in_3s)} in 3 s at 1 Hz"
        first = values(in_3s[0])
        assert first["edge_link"] == "connected" and first["edge_services_alive"] != "0"
        assert float(first["command_age_s"]) < 0.5
        assert {"shield", "shield_interventions", "round_trip_s", "state"} <= set(first)

        t_asked = time.monotonic()
        rig.edge.stop()

        def stopped(array) -> bool:
            return any(
                s.level == DiagnosticStatus.ERROR and values(s)["watchdog"] in STOPPED_STATES
                for s in array.status
            )

        assert wait_until(lambda: heard.any(stopped), deadline(3.0)), "no stop reported"
        report = agent_statuses(heard, t_asked, time.monotonic())[-1]
        assert report.message.startswith("stopped: ")
        assert values(report)["edge_services_alive"] == "0"


def test_rviz_gets_the_edges_plan_waypoint_and_costmap_rate_limited():
    plans, waypoints, costmaps = Heard(), Heard(), Heard()
    params = {"rviz": True, "rviz_period_s": 0.5}
    with shim_rig(parameters=params) as rig, spinning_node("test_rviz") as node:
        node.create_subscription(Path, "/sacp_agent/plan", plans, LATCHED)
        node.create_subscription(PoseStamped, "/sacp_agent/waypoint", waypoints, LATCHED)
        node.create_subscription(OccupancyGrid, "/sacp_agent/local_costmap", costmaps, LATCHED)
        rig.ros.send_goal(*GOAL)

        def plan_to_goal(path: Path) -> bool:
            if len(path.poses) < 2:
                return False
            end = path.poses[-1].pose.position
            return abs(end.x - GOAL[0]) < 0.1 and abs(end.y - GOAL[1]) < 0.1

        assert wait_until(lambda: plans.any(plan_to_goal), deadline(10.0)), "no plan shown"
        assert wait_until(lambda: bool(waypoints.items) and bool(costmaps.items), deadline())
        t0 = time.monotonic()
        time.sleep(2.0)
        # The edge sends a waypoint and a costmap with every scan (5 Hz): 10 in 2 s.
        for heard in (plans, waypoints, costmaps):
            assert 2 <= len(heard.between(t0, time.monotonic())) <= 5
        waypoint = waypoints.items[-1][1]
        assert waypoint.header.frame_id == "odom" == plans.items[-1][1].header.frame_id
        grid = costmaps.items[-1][1]
        cells = np.asarray(grid.data, np.int8)
        assert grid.info.resolution > 0 and cells.size == grid.info.width * grid.info.height
        assert set(np.unique(cells)) <= set(range(-1, 101))
        assert (cells == 100).any(), "the walls and the box are lethal"


def test_costs_become_occupancy_as_costmap_2d_does():
    costs = np.array([0, 126, 252, 253, 254, 255], np.uint8)
    assert occupancy(costs).tolist() == [0, 49, 98, 99, 100, -1]
