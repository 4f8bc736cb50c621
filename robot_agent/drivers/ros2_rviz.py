"""What the edge is doing, for RViz: its plan, waypoint and local costmap as ROS messages.

With the `rviz` parameter on, the driver listens on Zenoh (a session of its own, on the
agent's Zenoh settings) for this robot's Waypoint (the global plan and the selected
waypoint) and Costmap, and republishes them on `~/plan` (nav_msgs/Path), `~/waypoint`
(geometry_msgs/PoseStamped) and `~/local_costmap` (nav_msgs/OccupancyGrid), each at most
once per `rviz_period_s`, in the frame the edge plans in. The edge's separate services
(`serve --only ...`) publish both; pipeline workers publish the Waypoint while someone
listens for it, and keep the costmap in memory (nothing to show).

Costs become occupancy as costmap_2d does for its OccupancyGrid: 0..252 scaled to 0..98,
253 (inscribed) 99, 254 (lethal) 100, 255 (unknown) -1.
"""

from __future__ import annotations

import threading
import time
from typing import TYPE_CHECKING

import numpy as np
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import OccupancyGrid, Path

from common import keys
from common.codec import MessageError, decode
from common.messages import Costmap, Waypoint
from common.transport import open_session_retrying
from robot_agent.drivers import ros2_convert as convert
from robot_agent.drivers.ros2_params import qos

if TYPE_CHECKING:
    from robot_agent.drivers.ros2 import Ros2Driver

RETRY_S = 1.0  # between tries to reach the edge's Zenoh network


def occupancy(costs: np.ndarray) -> np.ndarray:
    """costmap_2d costs (uint8) as OccupancyGrid values (int8)."""
    costs = np.asarray(costs, np.uint8)
    out = np.rint(costs.astype(np.float32) * 98.0 / 252.0).astype(np.int8)
    out[costs == 253] = 99
    out[costs == 254] = 100
    out[costs == 255] = -1
    return out


def occupancy_grid(costmap: Costmap, frame_id: str, stamp) -> OccupancyGrid:
    grid = OccupancyGrid()
    grid.header.frame_id, grid.header.stamp = frame_id, stamp
    height, width = costmap.data.shape
    info = grid.info
    info.resolution = float(costmap.resolution)
    info.width, info.height = int(width), int(height)
    info.origin.position.x, info.origin.position.y = costmap.origin_x, costmap.origin_y
    info.origin.orientation = convert.quaternion_of(0.0)
    grid.data = occupancy(costmap.data).ravel().tolist()
    return grid


def pose_stamped(x: float, y: float, frame_id: str, stamp) -> PoseStamped:
    pose = PoseStamped()
    pose.header.frame_id, pose.header.stamp = frame_id, stamp
    pose.pose.position.x, pose.pose.position.y = float(x), float(y)
    pose.pose.orientation = convert.quaternion_of(0.0)
    return pose


def plan_path(waypoint: Waypoint, frame_id: str, stamp) -> Path:
    path = Path()
    path.header.frame_id, path.header.stamp = frame_id, stamp
    path.poses = [pose_stamped(x, y, frame_id, stamp) for x, y in np.asarray(waypoint.path)]
    return path


class EdgeViewRelay:
    """This robot's Waypoint and Costmap from Zenoh, republished for RViz, rate-limited."""

    def __init__(self, driver: Ros2Driver) -> None:
        self._driver = driver
        node, p = driver.node, driver.params
        latched = qos("reliable", 1, latched=True)
        self._plan_pub = node.create_lifecycle_publisher(Path, p.plan_topic, latched)
        self._waypoint_pub = node.create_lifecycle_publisher(PoseStamped, p.waypoint_topic, latched)
        self._costmap_pub = node.create_lifecycle_publisher(OccupancyGrid, p.costmap_topic, latched)
        self._sent_at: dict[str, float] = {}
        self._closed = threading.Event()
        self._thread = threading.Thread(target=self._listen, name="rviz-relay", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._closed.set()
        self._thread.join()
        node = self._driver.node
        for pub in (self._plan_pub, self._waypoint_pub, self._costmap_pub):
            node.destroy_lifecycle_publisher(pub)

    def _listen(self) -> None:
        d = self._driver
        prefix = d.agent_settings.key_prefix
        while not self._closed.is_set():
            try:
                with open_session_retrying(d.agent_settings.zenoh, timeout_s=RETRY_S) as session:
                    session.declare_subscriber(
                        keys.robot_key(d.robot_id, keys.Topic.WAYPOINT, prefix=prefix),
                        self._on_waypoint,
                    )
                    session.declare_subscriber(
                        keys.robot_key(d.robot_id, keys.Topic.COSTMAP, prefix=prefix),
                        self._on_costmap,
                    )
                    self._closed.wait()
            except TimeoutError:
                continue  # the edge's network is not there yet: try again

    def _due(self, what: str) -> bool:
        now = time.monotonic()
        if now - self._sent_at.get(what, -float("inf")) < self._driver.params.rviz_period_s:
            return False
        self._sent_at[what] = now
        return True

    def _malformed(self, what: str, err: MessageError) -> None:
        self._driver.log.warning(
            f"robot {self._driver.robot_id}: a malformed {what} from the edge is not shown: {err}",
            throttle_duration_sec=5.0,
        )

    def _on_waypoint(self, sample) -> None:
        self._relay(sample, "waypoint", Waypoint, self._publish_waypoint)

    def _on_costmap(self, sample) -> None:
        self._relay(sample, "costmap", Costmap, self._publish_costmap)

    def _relay(self, sample, what: str, model: type, publish) -> None:
        """Decode one sample and publish it, if the node is active and `what` is due."""
        if not self._driver.active or not self._due(what):
            return
        try:
            message = decode(sample.payload, model)
        except MessageError as err:
            self._malformed(what, err)
            return
        d = self._driver
        frame = d.frames.planning_frame(d.read_odom().frame_id)
        publish(message, frame, d.node.get_clock().now().to_msg())

    def _publish_waypoint(self, waypoint: Waypoint, frame: str, stamp) -> None:
        self._plan_pub.publish(plan_path(waypoint, frame, stamp))
        self._waypoint_pub.publish(pose_stamped(waypoint.x, waypoint.y, frame, stamp))

    def _publish_costmap(self, costmap: Costmap, frame: str, stamp) -> None:
        self._costmap_pub.publish(occupancy_grid(costmap, frame, stamp))
