"""The ROS 2 shim's extra latency: /scan published -> /cmd_vel received, through the agent and
the edge, against the Zenoh-native agent's scan -> applied command, in one run on one edge.

Both agents run here against the same edge (costmap, waypoint, inference; no map) on
127.0.0.1, one after the other, at 5 Hz with a goal 8 m ahead in an empty room:

- native: a simulated robot (`SimRobot`) as the driver; the round trip is from a scan's
  stamp to the `apply` of the command answering it.
- ros2: a node publishes `scan` and `odom` and times each Twist on `cmd_vel`; the agent
  runs the ROS 2 driver. The round trip adds DDS in, the driver, and DDS out.

Both robots stay at one pose (commands are timed, not executed) and send the same scan, so
the edge does the same work for each.

The agents' control loops are kept quiet (no periodic ticks, status or goal re-sends), so
every command applied answers exactly one scan and pairs with it. `zenoh_leg` is the
agent's own figure (scan stamp -> command arrival), in each run.
"""

from __future__ import annotations

import os
import random
import socket
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import numpy as np

DESCRIPTION = "ROS 2 shim round trip (/scan -> /cmd_vel) vs the Zenoh-native agent's, ms"

RATE_HZ = 5.0
POSE = (2.0, 4.0, 0.0)  # in the 12 x 8 m room, 8 m from the goal
GOAL_XY = (10.0, 4.0)
GOAL_TRIES = 5


def add_arguments(parser) -> None:
    parser.add_argument("--scans", type=int, default=100, help="timed scans per agent (5 Hz)")
    parser.add_argument("--warmup", type=int, default=10, help="scans answered before timing")
    parser.add_argument("--planner", choices=("sp", "dwa"), default="sp", help="edge planner")


def run(args) -> dict:
    _private_ros_domain()
    from common.config import ZenohSettings
    from services.edge import EdgeSettings

    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    zenoh = ZenohSettings(listen=[endpoint])
    with _serving_edge(EdgeSettings(zenoh=zenoh, instance="bench", planner=args.planner)):
        native = _native(endpoint, args.scans + args.warmup)
        ros2 = _ros2(endpoint, args.scans + args.warmup)
    figures: dict[str, object] = {"scans": args.scans, "planner": args.planner}
    for name, (round_trips, zenoh_leg, sent) in (("native", native), ("ros2", ros2)):
        timed = round_trips[args.warmup :]
        figures |= _percentiles(f"{name}_round_trip", timed)
        figures |= _percentiles(f"{name}_zenoh_leg", zenoh_leg[args.warmup :])
        figures[f"{name}_unanswered"] = sent - len(round_trips)
        # Outside the Zenoh leg: the control step and apply; for ros2 also DDS in and out.
        figures[f"{name}_outside_zenoh_ms_p50"] = round(
            figures[f"{name}_round_trip_ms_p50"] - figures[f"{name}_zenoh_leg_ms_p50"], 3
        )
    figures["ros2_extra_ms_p50"] = round(
        figures["ros2_round_trip_ms_p50"] - figures["native_round_trip_ms_p50"], 3
    )
    figures["load_avg_1m"] = round(os.getloadavg()[0], 2)
    return figures


# -- the two agents --------------------------------------------------------------------------
def _native(endpoint: str, scans: int) -> tuple[list[float], list[float], int]:
    from robot_agent.agent import RobotAgent
    from robot_agent.drivers.sim import SimWorld

    with SimWorld(_empty_room(), {"native": (POSE, None)}) as sim:
        driver = _timed_driver(sim.robot("native"))
        with RobotAgent("native", driver, _quiet_settings(endpoint)) as agent:
            _send_goal_until_answered(endpoint, "native", lambda: bool(driver.applied))
            driver.scans.clear()
            time.sleep(scans / RATE_HZ + 0.5)
            sent, applied = list(driver.scans), list(driver.applied)
            latencies = list(agent.metrics.latencies)
    return _pair(sent[:scans], applied), _ms(latencies), min(scans, len(sent))


def _ros2(endpoint: str, scans: int) -> tuple[list[float], list[float], int]:
    import rclpy
    from geometry_msgs.msg import Twist
    from nav_msgs.msg import Odometry
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import LaserScan

    from robot_agent.agent import RobotAgent
    from robot_agent.drivers.ros2 import Ros2Driver

    context = Context()
    rclpy.init(args=["bench_robot"], context=context)
    node = Node("bench_robot", context=context)
    twists: list[float] = []
    node.create_subscription(Twist, "cmd_vel", lambda _msg: twists.append(time.monotonic()), 10)
    scan_pub = node.create_publisher(LaserScan, "scan", qos_profile_sensor_data)
    odom_pub = node.create_publisher(Odometry, "odom", 10)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    driver = Ros2Driver("ros2")
    scan, odom = _ros_messages(LaserScan, Odometry)
    stop = threading.Event()
    published: list[float] = []

    def publish_at_rate() -> None:
        next_at = time.monotonic()
        while not stop.wait(max(0.0, next_at - time.monotonic())):
            odom.header.stamp = scan.header.stamp = node.get_clock().now().to_msg()
            odom_pub.publish(odom)  # first: the driver pairs the scan with it
            published.append(time.monotonic())
            scan_pub.publish(scan)
            next_at += 1.0 / RATE_HZ

    publisher = threading.Thread(target=publish_at_rate, daemon=True)
    try:
        publisher.start()
        with RobotAgent("ros2", driver, _quiet_settings(endpoint)) as agent:
            _send_goal_until_answered(endpoint, "ros2", lambda: bool(twists))
            start = len(published)
            time.sleep(scans / RATE_HZ + 0.5)
            sent, received = published[start : start + scans], list(twists)
            latencies = list(agent.metrics.latencies)
    finally:
        stop.set()
        publisher.join()
        driver.close()
        executor.shutdown()
        spinner.join()
        node.destroy_node()
        rclpy.try_shutdown(context=context)
    return _pair(sent, received), _ms(latencies), len(sent)


def _ros_messages(scan_type, odom_type):
    """A scan of the empty room from POSE (sim.lidar) and the odometry there."""
    from robot_agent.drivers import ros2_convert as convert
    from sim.lidar import Lidar

    world = _empty_room()
    lidar = Lidar()
    p = lidar.params
    ranges = lidar.cast(world.occupancy(), world.resolution, world.origin, *POSE)
    scan = scan_type()
    scan.header.frame_id = "base_laser"
    scan.angle_min, scan.angle_max, scan.angle_increment = (
        p.angle_min,
        p.angle_max,
        p.angle_increment,
    )
    scan.range_min, scan.range_max = p.range_min, p.range_max
    scan.ranges = ranges
    odom = odom_type()
    odom.header.frame_id, odom.child_frame_id = "odom", "base_link"
    odom.pose.pose.position.x, odom.pose.pose.position.y = POSE[0], POSE[1]
    odom.pose.pose.orientation = convert.quaternion_of(POSE[2])
    return scan, odom


def _timed_driver(robot):
    """A simulated robot held still that notes when each scan was taken and each command
    applied."""
    from robot_agent.drivers.base import Driver

    class TimedDriver(Driver):
        def __init__(self) -> None:
            self.scans: list[float] = []
            self.applied: list[float] = []

        def read_scan(self, timeout: float):
            frame = robot.read_scan(timeout)
            if frame is not None:
                self.scans.append(frame.stamp)
            return frame

        def read_odom(self):
            return robot.read_odom()

        def apply(self, v: float, w: float, state: str) -> None:
            self.applied.append(time.monotonic())  # not executed: the pose stays POSE

    return TimedDriver()


# -- helpers ---------------------------------------------------------------------------------
def _quiet_settings(endpoint: str):
    """Agent settings whose control loop wakes only on commands (see the module docstring)."""
    from common.config import AgentZenohSettings
    from robot_agent.agent import AgentSettings

    return AgentSettings(
        zenoh=AgentZenohSettings(connect=[endpoint]),
        control_hz=0.01,
        status_hz=0.01,
        goal_period_s=3600.0,
        command_timeout=60.0,
        connect_timeout_s=10.0,
    )


def _send_goal_until_answered(endpoint: str, robot_id: str, answered: Callable[[], bool]) -> None:
    """Send the goal from an operator's session until commands come (the edge may not have
    seen the robot's liveliness token when the first one arrives)."""
    from common.config import AgentZenohSettings
    from common.transport import open_session_retrying, wait_until
    from sacplanner.commands.goal import make_goal, send_goal

    with open_session_retrying(AgentZenohSettings(connect=[endpoint]), timeout_s=10.0) as session:
        for _ in range(GOAL_TRIES):
            send_goal(session, make_goal(robot_id, *GOAL_XY), timeout_s=5.0)
            if wait_until(answered, time.monotonic() + 2.0):
                return
    raise RuntimeError(f"the edge never answered robot {robot_id}")


def _pair(sent: list[float], received: list[float]) -> list[float]:
    """Round trips, ms: for each scan, the first command received before the next scan."""
    out = []
    bounds = [*sent[1:], float("inf")]
    received = np.asarray(received)
    for t0, t1 in zip(sent, bounds, strict=True):
        hits = received[(received >= t0) & (received < t1)]
        if hits.size:
            out.append((hits[0] - t0) * 1e3)
    return out


def _ms(seconds: list[float]) -> list[float]:
    return [s * 1e3 for s in seconds]


def _percentiles(prefix: str, ms: list[float]) -> dict[str, float]:
    if not ms:
        return {f"{prefix}_ms_{q}": float("nan") for q in ("p50", "p99", "max")}
    a = np.asarray(ms)
    return {
        f"{prefix}_ms_p50": round(float(np.percentile(a, 50)), 3),
        f"{prefix}_ms_p99": round(float(np.percentile(a, 99)), 3),
        f"{prefix}_ms_max": round(float(a.max()), 3),
    }


def _private_ros_domain() -> None:
    """Set before rclpy.init: nothing else on this machine or the LAN sees the bench's nodes."""
    os.environ["ROS_DOMAIN_ID"] = str(random.SystemRandom().randint(1, 100))
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    os.environ["ROS_STATIC_PEERS"] = ""


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@contextmanager
def _serving_edge(settings) -> Iterator[None]:
    """The edge services in a thread for the duration of a `with` block."""
    from services.edge import run_edge

    stop, ready = threading.Event(), threading.Event()
    thread = threading.Thread(target=run_edge, args=(settings, None, stop, ready), daemon=True)
    thread.start()
    try:
        if not ready.wait(10.0):
            raise RuntimeError("the edge did not come up")
        yield
    finally:
        stop.set()
        thread.join(10.0)


def _empty_room():
    """The "open" scenario's room: 12 x 8 m, walls only."""
    from common.grid import empty_grid
    from robot_agent.drivers.sim import OPEN_ROOM_M
    from sim.shapes import border_walls
    from sim.world import World

    grid = empty_grid(*OPEN_ROOM_M, 0.05)
    border_walls(grid, 0.15)
    return World(grid)
