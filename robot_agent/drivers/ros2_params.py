"""The ROS 2 node's own parameters (topics, frames, QoS, rates) and its QoS profiles.

Relative names follow the node's namespace (`-r __ns:=/j100_0000`); `~/x` is under the
node's name. The agent's settings (footprint, limits, watchdog, shield) are parameters
too, declared by ros2_agent_params.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any

from rcl_interfaces.msg import ParameterDescriptor
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

from robot_agent.drivers import ros2_convert as convert


def _param(default: Any, doc: str) -> Any:
    return field(default=default, metadata={"doc": doc})


@dataclass(frozen=True)
class DriverParams:
    """The node's ROS parameters, with their defaults."""

    autostart: bool = _param(
        True, "Configure and activate at start (false: wait for a lifecycle manager)."
    )
    scan_topic: str = _param("scan", "LiDAR scans in (sensor_msgs/LaserScan).")
    odom_topic: str = _param("odom", "Odometry in (nav_msgs/Odometry), e.g. odometry/filtered.")
    goal_topic: str = _param("goal_pose", "Goals in (geometry_msgs/PoseStamped), RViz's tool.")
    cmd_vel_topic: str = _param("cmd_vel", "Velocity commands out (TwistStamped or Twist).")
    status_topic: str = _param("~/status", "Agent state out (std_msgs/String, JSON, latched).")
    action_name: str = _param("navigate_to_pose", "NavigateToPose action server (nav2_msgs).")
    diagnostics_topic: str = _param("/diagnostics", "diagnostic_msgs/DiagnosticArray out.")
    diagnostics_period_s: float = _param(1.0, "Diagnostics are published this often, s.")
    tf_topic: str = _param("/tf", "Dynamic transforms in (tf2_msgs/TFMessage).")
    tf_static_topic: str = _param("/tf_static", "Static transforms in (latched).")
    tf_max_age_s: float = _param(1.0, "A dynamic transform older than this is missing, s.")
    cmd_vel_stamped: bool = _param(True, "Publish TwistStamped (false: Twist).")
    base_frame: str = _param("base_link", "The robot's base frame: TwistStamped frame_id.")
    global_frame: str = _param(
        "", "Frame the edge plans in: '' the odometry's; 'map': map -> odom (TF) + odometry."
    )
    laser_from_tf: bool = _param(True, "LiDAR mount from TF base_frame -> the scan's frame.")
    laser_x: float = _param(0.0, "LiDAR x in the base frame without TF, m.")
    laser_y: float = _param(0.0, "LiDAR y in the base frame without TF, m.")
    laser_yaw: float = _param(0.0, "LiDAR heading in the base frame without TF, rad.")
    scan_rate_hz: float = _param(5.0, "Forward at most this many scans a second (0: all).")
    max_odom_age_s: float = _param(0.5, "Hold scans back while the odometry is older, s.")
    scan_reliability: str = _param("best_effort", "Scan QoS: best_effort or reliable.")
    scan_depth: int = _param(5, "Scan QoS history depth (keep last).")
    odom_reliability: str = _param("best_effort", "Odometry QoS: best_effort or reliable.")
    odom_depth: int = _param(5, "Odometry QoS history depth (keep last).")
    goal_reliability: str = _param("reliable", "Goal QoS (RViz publishes reliable).")
    cmd_vel_reliability: str = _param("reliable", "Command QoS: reliable or best_effort.")
    cmd_vel_depth: int = _param(1, "Command QoS history depth: only the newest matters.")
    status_period_s: float = _param(1.0, "Status is re-sent this often besides on changes, s.")
    rviz: bool = _param(False, "Republish the edge's plan, waypoint and local costmap.")
    rviz_period_s: float = _param(1.0, "Republish each of them at most this often, s.")
    plan_topic: str = _param("~/plan", "The edge's global plan out (nav_msgs/Path).")
    waypoint_topic: str = _param("~/waypoint", "The selected waypoint out (PoseStamped).")
    costmap_topic: str = _param("~/local_costmap", "The local costmap out (OccupancyGrid).")

    @property
    def mount(self) -> convert.SensorMount:
        return convert.SensorMount(self.laser_x, self.laser_y, self.laser_yaw)


def declare_params(node: Any, defaults: DriverParams) -> DriverParams:
    """Declare every DriverParams field on `node` and read back the values it got."""
    values = {
        f.name: node.declare_parameter(
            f.name, getattr(defaults, f.name), ParameterDescriptor(description=f.metadata["doc"])
        ).value
        for f in fields(DriverParams)
    }
    return DriverParams(**values)


def qos(reliability: str, depth: int, latched: bool = False) -> QoSProfile:
    """A keep-last profile; ValueError names the bad reliability."""
    if reliability not in ("best_effort", "reliable"):
        raise ValueError(f"QoS reliability must be best_effort or reliable, got {reliability!r}")
    return QoSProfile(
        depth=depth,
        reliability=ReliabilityPolicy.get_from_short_key(reliability),
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )
