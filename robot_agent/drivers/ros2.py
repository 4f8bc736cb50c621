"""The ROS 2 driver: the robot agent on a ROS 2 robot, through one rclpy node.

The node subscribes the LiDAR (`scan`, sensor_msgs/LaserScan), odometry (`odom`,
nav_msgs/Odometry) and navigation goals (`goal_pose`, geometry_msgs/PoseStamped, what
RViz's "2D Goal Pose" tool sends), and publishes every command the agent applies on
`cmd_vel` (geometry_msgs/Twist, or TwistStamped) and the agent's state on `~/status`
(std_msgs/String, JSON). Topic names, frames, QoS and the LiDAR mount are ROS parameters
(see `DriverParams`); `SACP_ROS_ARGS` passes ROS arguments (`-p name:=value`,
`-r from:=to`, `--params-file F`) to `create_driver`.

The node spins on its own thread with its own rclpy context, so several nodes can live in
one process. A scan is stamped with the robot's monotonic clock when it arrives (the
clock the watchdog measures command ages on); its header stamp is kept as `ros_stamp`.
Scans are paired with the newest odometry, and held back while there is none fresh.

`apply` publishes what it is given on every call: when the edge goes quiet the agent's
watchdog brakes to zero and the robot's base keeps receiving zero Twists at the control
rate, so it never falls back on its own cmd_vel timeout.
"""

from __future__ import annotations

import json
import logging
import os
import shlex
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, fields
from typing import Any

# Fast DDS is the middleware the `ros2` extra installs; a user's own choice wins. Set
# before rclpy loads a middleware, which happens once per process.
os.environ.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")

try:
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from rclpy.signals import SignalHandlerOptions
except ImportError as err:  # the CLI turns this into its `pip install .[ros2]` hint
    raise ImportError(
        f"rclpy cannot be loaded ({err}). With the PyPI wheels, start Python from the "
        "virtual environment they are installed in (its ros_wheels_bootstrapper sets "
        "LD_LIBRARY_PATH); with a ROS 2 install, `source /opt/ros/<distro>/setup.bash` first"
    ) from err

from geometry_msgs.msg import PoseStamped, Twist, TwistStamped
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import ParameterDescriptor
from sensor_msgs.msg import LaserScan
from std_msgs.msg import String

from robot_agent.drivers import ros2_convert as convert
from robot_agent.drivers.base import Driver, GoalPose, OdomReading, SensorFrame

log = logging.getLogger(__name__)

NODE_NAME = "sacp_agent"
ROS_ARGS_ENV = "SACP_ROS_ARGS"
SPIN_TIMEOUT_S = 0.1  # how often the spin thread looks at the stop flag
# A scan is forwarded once this fraction of the period has passed: a 5 Hz LiDAR's jitter
# must not halve the rate, a 10 Hz one is halved.
RATE_TOLERANCE = 0.9
WARNING_INTERVAL_S = 5.0  # a condition that lasts logs once per interval


def _param(default: Any, doc: str) -> Any:
    return field(default=default, metadata={"doc": doc})


@dataclass(frozen=True)
class DriverParams:
    """The node's ROS parameters, with their defaults (relative names follow the namespace)."""

    scan_topic: str = _param("scan", "LiDAR scans in (sensor_msgs/LaserScan).")
    odom_topic: str = _param("odom", "Odometry in (nav_msgs/Odometry), e.g. odometry/filtered.")
    goal_topic: str = _param("goal_pose", "Goals in (geometry_msgs/PoseStamped), RViz's tool.")
    cmd_vel_topic: str = _param("cmd_vel", "Velocity commands out (Twist or TwistStamped).")
    status_topic: str = _param("~/status", "Agent state out (std_msgs/String, JSON, latched).")
    cmd_vel_stamped: bool = _param(False, "Publish TwistStamped instead of Twist.")
    base_frame: str = _param("base_link", "frame_id of TwistStamped commands.")
    laser_x: float = _param(0.0, "LiDAR position in the base frame, m (base_link -> laser TF).")
    laser_y: float = _param(0.0, "LiDAR position in the base frame, m.")
    laser_yaw: float = _param(0.0, "LiDAR heading in the base frame, rad.")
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

    @property
    def mount(self) -> convert.SensorMount:
        return convert.SensorMount(self.laser_x, self.laser_y, self.laser_yaw)


def declare_params(node: Node, defaults: DriverParams) -> DriverParams:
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


@dataclass(frozen=True)
class RosSensorFrame(SensorFrame):
    """A SensorFrame that also keeps the scan's header stamp (ROS time, s)."""

    ros_stamp: float = 0.0


class Ros2Driver(Driver):
    """A robot behind ROS 2 topics.

    Parameter values come from `parameters` (which win), then `ros_args`, then `defaults`.
    `clock` stamps what arrives and paces the scans: the agent's clock, time.monotonic.
    """

    def __init__(
        self,
        robot_id: str,
        parameters: Mapping[str, Any] | None = None,
        *,
        defaults: DriverParams | None = None,
        ros_args: Sequence[str] = (),
        node_name: str = NODE_NAME,
        domain_id: int | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.robot_id = robot_id
        self._clock = clock
        self._context = Context()
        rclpy.init(
            args=[node_name, "--ros-args", *ros_args],
            context=self._context,
            domain_id=domain_id,
            # Ctrl-C is the agent's to handle: it stops the robot through this node first.
            signal_handler_options=SignalHandlerOptions.NO,
        )
        try:
            self.node = Node(
                node_name,
                context=self._context,
                parameter_overrides=[Parameter(k, value=v) for k, v in (parameters or {}).items()],
            )
            self.params = declare_params(self.node, defaults or DriverParams())
            self._declare_topics(self.params)
        except BaseException:
            rclpy.try_shutdown(context=self._context)
            raise
        self._changed = threading.Condition()  # frame, counters, odometry, goal; per scan
        self._frame: RosSensorFrame | None = None
        self._frames_made = self._frames_read = 0
        self._last_forwarded = -float("inf")
        self._odom: OdomReading | None = None
        self._goal: GoalPose | None = None
        self._warned_at = -float("inf")
        self._publish_lock = threading.Lock()  # apply vs close
        self._status_state: str | None = None
        self._status_sent_at = -float("inf")
        self._closed = False
        self._executor = SingleThreadedExecutor(context=self._context)
        self._executor.add_node(self.node)
        self._spinner = threading.Thread(target=self._spin, name=f"{node_name}-spin", daemon=True)
        self._spinner.start()

    def _declare_topics(self, p: DriverParams) -> None:
        node = self.node
        node.create_subscription(
            LaserScan, p.scan_topic, self._on_scan, qos(p.scan_reliability, p.scan_depth)
        )
        node.create_subscription(
            Odometry, p.odom_topic, self._on_odom, qos(p.odom_reliability, p.odom_depth)
        )
        node.create_subscription(
            PoseStamped, p.goal_topic, self._on_goal, qos(p.goal_reliability, 1)
        )
        command_type = TwistStamped if p.cmd_vel_stamped else Twist
        self._cmd_pub = node.create_publisher(
            command_type, p.cmd_vel_topic, qos(p.cmd_vel_reliability, p.cmd_vel_depth)
        )
        self._status_pub = node.create_publisher(String, p.status_topic, qos("reliable", 1, True))

    # -- ROS 2 callbacks (spin thread) -----------------------------------------------------
    def _on_scan(self, msg: LaserScan) -> None:
        now = self._clock()
        rate = self.params.scan_rate_hz
        if rate > 0 and now - self._last_forwarded < RATE_TOLERANCE / rate:
            return
        ranges = convert.scan_ranges(msg)
        geometry = convert.scan_geometry(msg, self.params.mount)
        with self._changed:
            odom = self._odom
            if odom is None or now - odom.stamp > self.params.max_odom_age_s:
                # A scan placed at a stale pose would draw obstacles in the wrong place;
                # without scans no commands come and the watchdog stops the robot.
                self._warn_odometry(odom, now)
                return
            self._frame = RosSensorFrame(
                now, ranges, geometry, odom, convert.seconds(msg.header.stamp)
            )
            self._frames_made += 1
            self._last_forwarded = now
            self._changed.notify_all()

    def _on_odom(self, msg: Odometry) -> None:
        reading = convert.odom_reading(msg, self._clock())
        with self._changed:
            self._odom = reading

    def _on_goal(self, msg: PoseStamped) -> None:
        goal = convert.goal_pose(msg)
        with self._changed:
            self._goal = goal
            odom_frame = self._odom.frame_id if self._odom else None
        log.info("robot %s: goal (%.2f, %.2f) in %s", self.robot_id, goal.x, goal.y, goal.frame_id)
        if odom_frame is not None and goal.frame_id != odom_frame:
            # The edge plans in the odometry's frame; it has no TF to convert.
            log.warning(
                "robot %s: goal is in %r but odometry in %r; the edge treats them as one frame",
                self.robot_id,
                goal.frame_id,
                odom_frame,
            )

    def _warn_odometry(self, odom: OdomReading | None, now: float) -> None:
        if now - self._warned_at < WARNING_INTERVAL_S:
            return
        self._warned_at = now
        age = "none yet" if odom is None else f"the last is {now - odom.stamp:.2f} s old"
        log.warning(
            "robot %s: scans held back: no fresh odometry on %s (%s)",
            self.robot_id,
            self.node.resolve_topic_name(self.params.odom_topic),
            age,
        )

    def _spin(self) -> None:
        while self._context.ok() and not self._closed:
            try:
                self._executor.spin_once(timeout_sec=SPIN_TIMEOUT_S)
            except ExternalShutdownException:
                return
            except Exception:  # one bad message must not stop the sensor stream
                if self._closed:
                    return
                log.exception("robot %s: ROS 2 callback failed", self.robot_id)

    # -- Driver ----------------------------------------------------------------------------
    def read_scan(self, timeout: float) -> SensorFrame | None:
        with self._changed:
            fresh = self._changed.wait_for(
                lambda: self._frames_made > self._frames_read or self._closed, timeout
            )
            if not fresh or self._frames_made == self._frames_read:
                return None
            self._frames_read = self._frames_made
            return self._frame

    def read_odom(self) -> OdomReading:
        with self._changed:
            if self._odom is not None:
                return self._odom
        return OdomReading(self._clock(), 0.0, 0.0, 0.0, 0.0, 0.0)  # none yet: at rest

    def apply(self, v: float, w: float, state: str) -> None:
        with self._publish_lock:
            if self._closed:
                return
            self._cmd_pub.publish(self._command(v, w))
            self._publish_status(v, w, state)

    def goal(self) -> GoalPose | None:
        with self._changed:
            return self._goal

    def close(self) -> None:
        """Command a stop, then take the node down."""
        with self._publish_lock:
            if self._closed:
                return
            self._cmd_pub.publish(self._command(0.0, 0.0))
            self._closed = True
        with self._changed:
            self._changed.notify_all()  # release a reader blocked in read_scan
        self._spinner.join()
        self._executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self._context)

    # -- publishing ------------------------------------------------------------------------
    def _command(self, v: float, w: float) -> Twist | TwistStamped:
        if not self.params.cmd_vel_stamped:
            return convert.twist(v, w)
        stamp = self.node.get_clock().now().to_msg()
        return convert.twist_stamped(v, w, stamp, self.params.base_frame)

    def _publish_status(self, v: float, w: float, state: str) -> None:
        now = self._clock()
        if state == self._status_state and now - self._status_sent_at < self.params.status_period_s:
            return
        self._status_state, self._status_sent_at = state, now
        status = {"robot_id": self.robot_id, "state": state, "v": round(v, 4), "w": round(w, 4)}
        self._status_pub.publish(String(data=json.dumps(status)))


def create_driver(robot_id: str, settings: Any) -> Ros2Driver:
    """The driver `sacplanner agent --driver ros2` runs: ROS arguments from $SACP_ROS_ARGS.

    Scans are forwarded at most at the agent's `rate_hz` (the rate the edge's planners
    were tuned and trained for) unless `scan_rate_hz` is given.
    """
    ros_args = shlex.split(os.environ.get(ROS_ARGS_ENV, ""))
    defaults = DriverParams(scan_rate_hz=float(settings.rate_hz))
    return Ros2Driver(robot_id, defaults=defaults, ros_args=ros_args)
