"""The ROS 2 driver: the robot agent on a ROS 2 robot, through one managed rclpy node.

The node (`sacp_agent`, a lifecycle node) subscribes the LiDAR (`scan`), odometry
(`odom`), goals (`goal_pose`, what RViz's "2D Goal Pose" tool sends) and TF (`/tf`,
`/tf_static`); it publishes every command the agent applies on `cmd_vel` (TwistStamped, or
Twist), the agent's state on `~/status`, diagnostics on `/diagnostics`, and serves the
`navigate_to_pose` action (nav2_msgs/NavigateToPose). Topic names, frames, QoS and the
agent's own settings are ROS parameters (ros2_params, ros2_agent_params); ROS arguments
(`-p name:=value`, `-r from:=to`, `--params-file F`) come from `--ros-args` on the command
line or `$SACP_ROS_ARGS`.

Lifecycle: unconfigured and inactive, the node forwards no scans and publishes nothing; on
deactivation it sends one zero command first. With `autostart` (the default) it configures
and activates itself; with `autostart:=false` a lifecycle manager (nav2_lifecycle_manager)
drives it.

The node spins on its own threads with its own rclpy context, so several nodes can live in
one process. A scan is stamped with the robot's monotonic clock when it arrives (the clock
the watchdog measures command ages on); its header stamp is kept as `ros_stamp`. Scans are
paired with the newest odometry, and held back while there is none fresh, or while the
planning frame (ros2_frames) cannot be reached on TF.

`apply` publishes what it is given on every call: when the edge goes quiet the agent's
watchdog brakes to zero and the robot's base keeps receiving zero commands at the control
rate, so it never falls back on its own cmd_vel timeout.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shlex
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

# Fast DDS is the middleware the `ros2` extra installs; a user's own choice wins. Set
# before rclpy loads a middleware, which happens once per process.
os.environ.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")

try:
    import rclpy
    from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
    from rclpy.context import Context
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
    from rclpy.parameter import Parameter
    from rclpy.signals import SignalHandlerOptions
except ImportError as err:  # the CLI turns this into its `pip install .[ros2]` hint
    raise ImportError(
        f"rclpy cannot be loaded ({err}). With the PyPI wheels, start Python from the "
        "virtual environment they are installed in (its ros_wheels_bootstrapper sets "
        "LD_LIBRARY_PATH); with a ROS 2 install, `source /opt/ros/<distro>/setup.bash` first"
    ) from err

from geometry_msgs.msg import PoseStamped, Twist, TwistStamped
from nav_msgs.msg import Odometry
from sensor_msgs.msg import LaserScan
from std_msgs.msg import String

from robot_agent.agent import AgentSettings
from robot_agent.drivers import ros2_convert as convert
from robot_agent.drivers.base import Driver, GoalPose, OdomReading, SensorFrame
from robot_agent.drivers.ros2_action import NavigateToPoseServer
from robot_agent.drivers.ros2_agent_params import declare_agent_params
from robot_agent.drivers.ros2_diagnostics import DiagnosticsPublisher
from robot_agent.drivers.ros2_frames import FrameError, Frames
from robot_agent.drivers.ros2_params import DriverParams, declare_params, qos
from robot_agent.drivers.ros2_rviz import EdgeViewRelay
from robot_agent.drivers.ros2_tf import TfListener, TransformBuffer

if TYPE_CHECKING:
    from robot_agent.agent import RobotAgent

NODE_NAME = "sacp_agent"
ROS_ARGS_ENV = "SACP_ROS_ARGS"
# A scan is forwarded once this fraction of the period has passed: a 5 Hz LiDAR's jitter
# must not halve the rate, a 10 Hz one is halved.
RATE_TOLERANCE = 0.9
WARNING_INTERVAL_S = 5.0  # a condition that lasts logs once per interval


@dataclass(frozen=True)
class RosSensorFrame(SensorFrame):
    """A SensorFrame that also keeps the scan's header stamp (ROS time, s)."""

    ros_stamp: float = 0.0


class _AgentNode(LifecycleNode):
    """The lifecycle node; its transitions are the driver's."""

    def __init__(self, driver: Ros2Driver, name: str, **kwargs: Any) -> None:
        self._driver = driver
        super().__init__(name, **kwargs)

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            self._driver._configure()
        except ValueError as err:  # a bad parameter value (a QoS name, ...)
            self._driver.failure = str(err)
            self.get_logger().error(f"configure failed: {err}")
            self._driver._cleanup()
            return TransitionCallbackReturn.FAILURE
        return super().on_configure(state)

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        result = super().on_activate(state)
        self._driver._set_active(True)
        return result

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._driver._set_active(False)
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._driver._cleanup()
        return super().on_cleanup(state)

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._driver._set_active(False)
        self._driver._cleanup()
        return super().on_shutdown(state)


class Ros2Driver(Driver):
    """A robot behind ROS 2 topics.

    Parameter values come from `parameters` (which win), then `ros_args`, then `defaults`
    and, for the agent's settings, `agent_settings` (read back as `self.agent_settings`).
    `clock` stamps what arrives and paces the scans: the agent's clock, time.monotonic.
    """

    def __init__(
        self,
        robot_id: str,
        parameters: Mapping[str, Any] | None = None,
        *,
        defaults: DriverParams | None = None,
        agent_settings: AgentSettings | None = None,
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
            self.node = _AgentNode(
                self,
                node_name,
                context=self._context,
                parameter_overrides=[Parameter(k, value=v) for k, v in (parameters or {}).items()],
            )
            self.params = declare_params(self.node, defaults or DriverParams())
            self.agent_settings = declare_agent_params(self.node, agent_settings or AgentSettings())
        except BaseException:
            rclpy.try_shutdown(context=self._context)
            raise
        self.log = self.node.get_logger()  # to /rosout
        self.frames = Frames(self.params, TransformBuffer(clock, self.params.tf_max_age_s))
        self._changed = threading.Condition()  # frame, counters, odometry, goal; per scan
        self._frame: RosSensorFrame | None = None
        self._frames_made = self._frames_read = 0
        self._last_forwarded = -float("inf")
        self._odom: OdomReading | None = None  # in the odometry's own frame
        self._goal: GoalPose | None = None
        self._goal_requests = 0
        self._publish_lock = threading.Lock()  # publishers vs apply, transitions, close
        self._status_state: str | None = None
        self._status_sent_at = -float("inf")
        self._active = self._closed = False
        self._entities: list[Any] = []  # what configure made, for cleanup
        self._parts: list[Any] = []  # the action server, diagnostics, RViz relay
        self._undo: list[Callable[[], None]] = []  # run at close
        self._cmd_pub = self._status_pub = None
        self.agent: RobotAgent | None = None
        self.failure = "see the node's log"  # why the latest transition failed
        if self.params.autostart:
            for transition in (self.node.trigger_configure, self.node.trigger_activate):
                if transition() != TransitionCallbackReturn.SUCCESS:
                    self.node.destroy_node()
                    rclpy.try_shutdown(context=self._context)
                    step = transition.__name__.removeprefix("trigger_")
                    raise RuntimeError(f"{node_name}: {step} failed: {self.failure}")
        # One thread: rclpy's multi-threaded executor took the shim's p99 from 2.5 to 47 ms
        # (bench ros2_latency); the action's goal loop is a coroutine that yields instead.
        self._executor = SingleThreadedExecutor(context=self._context)
        self._executor.add_node(self.node)
        self._spinner = threading.Thread(target=self._spin, name=f"{node_name}-spin", daemon=True)
        self._spinner.start()

    def attach(self, agent: RobotAgent) -> None:
        """The agent this driver serves: the action server and diagnostics report on it."""
        self.agent = agent

    @property
    def active(self) -> bool:
        return self._active

    def route_logs(self, logger_name: str) -> None:
        """Send Python logger `logger_name`'s records through this node's logger (printed
        once, by ROS's console output, and on /rosout) until the driver closes."""
        logger, handler = logging.getLogger(logger_name), RosoutHandler(self.log)
        logger.addHandler(handler)
        propagate, logger.propagate = logger.propagate, False

        def restore() -> None:
            logger.removeHandler(handler)
            logger.propagate = propagate

        self._undo.append(restore)

    # -- lifecycle (the node's transitions) ------------------------------------------------
    def _configure(self) -> None:
        node, p = self.node, self.params
        sensors = MutuallyExclusiveCallbackGroup()

        def sub(msg_type, topic, callback, profile):
            return node.create_subscription(
                msg_type, topic, callback, profile, callback_group=sensors
            )

        self._entities = [
            sub(LaserScan, p.scan_topic, self._on_scan, qos(p.scan_reliability, p.scan_depth)),
            sub(Odometry, p.odom_topic, self._on_odom, qos(p.odom_reliability, p.odom_depth)),
            sub(PoseStamped, p.goal_topic, self._on_goal, qos(p.goal_reliability, 1)),
            *TfListener(node, self.frames.tf, p.tf_topic, p.tf_static_topic, sensors).subscriptions,
        ]
        command_type = TwistStamped if p.cmd_vel_stamped else Twist
        with self._publish_lock:
            self._cmd_pub = node.create_lifecycle_publisher(
                command_type, p.cmd_vel_topic, qos(p.cmd_vel_reliability, p.cmd_vel_depth)
            )
            self._status_pub = node.create_lifecycle_publisher(
                String, p.status_topic, qos("reliable", 1, True)
            )
        self._parts = [
            NavigateToPoseServer(self, p.action_name),
            DiagnosticsPublisher(self, p.diagnostics_topic, p.diagnostics_period_s),
        ]
        if p.rviz:
            self._parts.append(EdgeViewRelay(self))

    def _set_active(self, active: bool) -> None:
        with self._publish_lock:
            if not active and self._active and self._cmd_pub is not None:
                self._cmd_pub.publish(self._command(0.0, 0.0))  # the base's last command: stop
            self._active = active
        self.log.info(f"robot {self.robot_id}: {'active' if active else 'inactive'}")

    def _cleanup(self) -> None:
        for part in self._parts:
            part.close()
        self._parts = []
        for entity in self._entities:
            self.node.destroy_subscription(entity)
        self._entities = []
        with self._publish_lock:
            for pub in (self._cmd_pub, self._status_pub):
                if pub is not None:
                    self.node.destroy_lifecycle_publisher(pub)
            self._cmd_pub = self._status_pub = None

    # -- ROS 2 callbacks (spin threads) ----------------------------------------------------
    def _on_scan(self, msg: LaserScan) -> None:
        if not self._active:
            return
        now = self._clock()
        rate = self.params.scan_rate_hz
        if rate > 0 and now - self._last_forwarded < RATE_TOLERANCE / rate:
            return
        scan_frame = msg.header.frame_id or convert.DEFAULT_SCAN_FRAME
        mount, from_tf = self.frames.mount(scan_frame)
        if self.params.laser_from_tf and not from_tf:
            self.log.warning(
                f"robot {self.robot_id}: no TF {self.params.base_frame} -> {scan_frame}; "
                "the LiDAR mount is laser_x, laser_y, laser_yaw",
                throttle_duration_sec=WARNING_INTERVAL_S,
            )
        ranges = convert.scan_ranges(msg)
        geometry = convert.scan_geometry(msg, mount)
        with self._changed:
            odom = self._odom
            if odom is None or now - odom.stamp > self.params.max_odom_age_s:
                # A scan placed at a stale pose would draw obstacles in the wrong place;
                # without scans no commands come and the watchdog stops the robot.
                self._warn_odometry(odom, now)
                return
            placed = self.frames.to_planning(odom)
            if placed is None:
                self._warn_no_global_pose(odom)
                return
            self._frame = RosSensorFrame(
                now, ranges, geometry, placed, convert.seconds(msg.header.stamp)
            )
            self._frames_made += 1
            self._last_forwarded = now
            self._changed.notify_all()

    def _on_odom(self, msg: Odometry) -> None:
        reading = convert.odom_reading(msg, self._clock())
        with self._changed:
            self._odom = reading

    def _on_goal(self, msg: PoseStamped) -> None:
        if not self._active:
            self.log.warning(f"robot {self.robot_id}: inactive: goal on goal_pose ignored")
            return
        try:
            goal = self.goal_in_planning_frame(msg)
        except FrameError as err:
            self.log.error(f"robot {self.robot_id}: {err}")
            return
        self.set_goal(goal)
        self.log.info(
            f"robot {self.robot_id}: goal ({goal.x:.2f}, {goal.y:.2f}) in {goal.frame_id}"
        )

    def _warn_odometry(self, odom: OdomReading | None, now: float) -> None:
        age = "none yet" if odom is None else f"the last is {now - odom.stamp:.2f} s old"
        topic = self.node.resolve_topic_name(self.params.odom_topic)
        self.log.warning(
            f"robot {self.robot_id}: scans held back: no fresh odometry on {topic} ({age})",
            throttle_duration_sec=WARNING_INTERVAL_S,
        )

    def _warn_no_global_pose(self, odom: OdomReading) -> None:
        target = self.frames.planning_frame(odom.frame_id)
        self.log.warning(
            f"robot {self.robot_id}: scans held back: no fresh TF {target} -> {odom.frame_id} "
            f"(a localiser's, e.g. AMCL or slam_toolbox, on {self.params.tf_topic})",
            throttle_duration_sec=WARNING_INTERVAL_S,
        )

    def _spin(self) -> None:
        with contextlib.suppress(ExternalShutdownException):  # the context went down first
            self._executor.spin()

    # -- goals (topic and action) ----------------------------------------------------------
    def goal_in_planning_frame(self, msg: PoseStamped) -> GoalPose:
        """A PoseStamped goal in the frame the edge plans in; FrameError when TF cannot."""
        with self._changed:
            odom_frame = self._odom.frame_id if self._odom else None
        return self.frames.goal(convert.goal_pose(msg), odom_frame)

    def set_goal(self, goal: GoalPose) -> GoalPose:
        """Make `goal` the robot's goal, as a new request even if it is the same pose."""
        with self._changed:
            self._goal_requests += 1
            self._goal = replace(goal, request=self._goal_requests)
            return self._goal

    def clear_goal(self, goal: GoalPose) -> None:
        """Forget `goal` if it is still the robot's goal (a cancelled action's)."""
        with self._changed:
            if self._goal == goal:
                self._goal = None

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
            odom = self._odom
        if odom is None:
            return OdomReading(self._clock(), 0.0, 0.0, 0.0, 0.0, 0.0)  # none yet: at rest
        return self.frames.to_planning_latest(odom)

    def apply(self, v: float, w: float, state: str) -> None:
        with self._publish_lock:
            if self._closed or not self._active:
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
            if self._active:
                self._cmd_pub.publish(self._command(0.0, 0.0))
            self._closed = True
            self._active = False
        with self._changed:
            self._changed.notify_all()  # release a reader blocked in read_scan
        # The executor first: it waits for running callbacks (an action goal's loop ends
        # within its period once closed), so nothing is in them when their owners go.
        self._executor.shutdown()
        self._spinner.join()
        for part in self._parts:
            part.close()
        for undo in self._undo:
            undo()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self._context)

    @property
    def closed(self) -> bool:
        return self._closed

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


class RosoutHandler(logging.Handler):
    """Python log records (the agent's) through a node's logger: to the console and /rosout."""

    def __init__(self, logger: Any) -> None:
        super().__init__()
        self._logger = logger

    def emit(self, record: logging.LogRecord) -> None:
        try:
            message = self.format(record)
            if record.levelno >= logging.ERROR:
                self._logger.error(message)
            elif record.levelno >= logging.WARNING:
                self._logger.warning(message)
            elif record.levelno >= logging.INFO:
                self._logger.info(message)
            else:
                self._logger.debug(message)
        except Exception:  # a log line must never break the agent
            self.handleError(record)


def ros_arguments(command_line: Sequence[str] = ()) -> list[str]:
    """The node's ROS arguments: `$SACP_ROS_ARGS` first, then those after `--ros-args`."""
    return [*shlex.split(os.environ.get(ROS_ARGS_ENV, "")), *command_line]


def create_driver(
    robot_id: str, settings: AgentSettings, ros_args: Sequence[str] = ()
) -> Ros2Driver:
    """The driver `sacplanner agent --driver ros2` runs. The agent's settings as the node
    read them are `driver.agent_settings`; the agent's log goes to /rosout.

    Scans are forwarded at most at the agent's `rate_hz` (the rate the edge's planners
    were tuned and trained for) unless `scan_rate_hz` is given.
    """
    defaults = DriverParams(scan_rate_hz=float(settings.rate_hz))
    driver = Ros2Driver(
        robot_id, defaults=defaults, agent_settings=settings, ros_args=ros_arguments(ros_args)
    )
    driver.route_logs("robot_agent")
    return driver
