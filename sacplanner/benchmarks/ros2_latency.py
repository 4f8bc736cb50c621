"""The ROS 2 shim's extra latency: /scan published -> /cmd_vel received, through the agent and
the edge, against the Zenoh-native agent's scan -> applied command, in one run on one edge.

Both agents run against the same edge (costmap, waypoint, inference; no map) on 127.0.0.1,
one after the other, at 5 Hz with a goal 8 m ahead in an empty room. Both robots stay at
one pose (commands are timed, not executed) and send the same scan, so the edge does the
same work for each.

- native: a simulated robot (`SimRobot`) as the driver; the round trip runs from a scan's
  stamp to the `apply` of the command answering it.
- ros2: a node publishes `scan` and `odom` and times each Twist on `cmd_vel`; the agent
  runs the ROS 2 driver. The round trip runs from publishing a scan to receiving the Twist.
  Each scan is also timed where it enters and leaves the agent (the driver's arrival stamp,
  and `apply`). What lies outside those two times, DDS in plus DDS out, is `ros2_shim`:
  the shim's own latency, per scan. The part between them is the same agent and edge
  path the native agent takes (`ros2_agent_path`).

The agents' control loops are kept quiet (no periodic ticks, status or goal re-sends), so
every command applied answers exactly one scan and pairs with it.
"""

from __future__ import annotations

import os
import random
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import numpy as np

from common.stats import percentiles_ms
from sacplanner.benchmarks.common import loopback_endpoint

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

    endpoint = loopback_endpoint()
    zenoh = ZenohSettings(listen=[endpoint])
    scans = args.warmup + args.scans
    with _serving_edge(EdgeSettings(zenoh=zenoh, instance="bench", planner=args.planner)):
        native_scans, native_applied = _native(endpoint, scans)
        ros2 = _ros2(endpoint, scans)
    native = _chain(native_scans, native_applied)[args.warmup :]
    timed = _chain(*ros2)[args.warmup :]
    figures: dict[str, object] = {"scans": args.scans, "planner": args.planner}
    figures |= _percentiles("native_round_trip", [e[-1] - e[0] for e in native])
    figures |= _percentiles("ros2_round_trip", [e[-1] - e[0] for e in timed])
    figures |= _percentiles("ros2_agent_path", [applied - came for _, came, applied, _ in timed])
    figures |= _percentiles(
        "ros2_shim", [(came - sent) + (got - applied) for sent, came, applied, got in timed]
    )
    figures["native_unanswered"] = args.scans - len(native)
    figures["ros2_unanswered"] = args.scans - len(timed)
    figures["load_avg_1m"] = round(os.getloadavg()[0], 2)
    return figures


# -- the two agents --------------------------------------------------------------------------
def _native(endpoint: str, scans: int) -> tuple[list[float], list[float]]:
    """Scan stamps and apply times of the Zenoh-native agent."""
    from robot_agent.agent import RobotAgent
    from sim.driver import SimWorld

    with SimWorld(_empty_room(), {"native": (POSE, None)}) as sim:
        driver = _timed(sim.robot("native"), execute=False)
        with RobotAgent("native", driver, _quiet_settings(endpoint)):
            _send_goal_until_answered(endpoint, "native", lambda: bool(driver.applied))
            start = len(driver.scans)
            time.sleep(scans / RATE_HZ + 0.5)
            return driver.scans[start : start + scans], list(driver.applied)


def _ros2(endpoint: str, scans: int) -> tuple[list[float], ...]:
    """Publish, arrival, apply and Twist receive times of the agent on the ROS 2 driver."""
    from geometry_msgs.msg import Twist
    from nav_msgs.msg import Odometry
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import LaserScan

    from robot_agent.agent import RobotAgent
    from robot_agent.drivers.ros2 import Ros2Driver

    received: list[float] = []
    published: list[float] = []
    from robot_agent.drivers.ros2_spin import spinning_node

    with spinning_node("bench_robot") as node:
        node.create_subscription(
            Twist, "cmd_vel", lambda _msg: received.append(time.monotonic()), 10
        )
        scan_pub = node.create_publisher(LaserScan, "scan", qos_profile_sensor_data)
        odom_pub = node.create_publisher(Odometry, "odom", 10)
        scan, odom = _ros_messages(LaserScan, Odometry)

        def publish() -> None:
            odom.header.stamp = scan.header.stamp = node.get_clock().now().to_msg()
            odom_pub.publish(odom)  # first: the driver pairs the scan with it
            published.append(time.monotonic())
            scan_pub.publish(scan)

        ros_driver = Ros2Driver("ros2", {"cmd_vel_stamped": False})  # timed as a Twist
        driver = _timed(ros_driver, execute=True)
        try:
            with _at_rate(publish), RobotAgent("ros2", driver, _quiet_settings(endpoint)):
                _send_goal_until_answered(endpoint, "ros2", lambda: bool(received))
                start = len(published)
                time.sleep(scans / RATE_HZ + 0.5)
                timed = published[start : start + scans]
                return timed, list(driver.scans), list(driver.applied), list(received)
        finally:
            ros_driver.close()


def _timed(inner, execute: bool):
    """`inner` as a Driver that notes each scan's stamp and each apply's time; with
    `execute` false the commands go no further (the robot stays at its pose)."""
    from robot_agent.drivers.base import Driver

    class TimedDriver(Driver):
        def __init__(self) -> None:
            self.scans: list[float] = []
            self.applied: list[float] = []

        def read_scan(self, timeout: float):
            frame = inner.read_scan(timeout)
            if frame is not None:
                self.scans.append(frame.stamp)
            return frame

        def read_odom(self):
            return inner.read_odom()

        def apply(self, v: float, w: float, state: str) -> None:
            self.applied.append(time.monotonic())
            if execute:
                inner.apply(v, w, state)

    return TimedDriver()


# -- timing ----------------------------------------------------------------------------------
def _chain(starts: list[float], *stages: list[float]) -> list[tuple[float, ...]]:
    """Follow each start through the stages: at each, the first event after the previous
    one and before the next start's. Starts that lose their way are left out."""
    chains = [(t,) for t in starts]
    for events in stages:
        ordered = np.sort(np.asarray(events))
        followed = []
        for k, chain in enumerate(chains):
            until = chains[k + 1][-1] if k + 1 < len(chains) else np.inf
            i = np.searchsorted(ordered, chain[-1])
            if i < len(ordered) and ordered[i] < until:
                followed.append((*chain, float(ordered[i])))
        chains = followed
    return chains


def _percentiles(prefix: str, seconds: list[float]) -> dict[str, float]:
    if not seconds:
        return {f"{prefix}_ms_{q}": float("nan") for q in ("p50", "p99", "max")}
    figures = percentiles_ms(seconds, (50, 99), with_max=True, digits=3)
    return {f"{prefix}_ms_{key}": value for key, value in figures.items()}


@contextmanager
def _at_rate(fn: Callable[[], None]) -> Iterator[None]:
    """Call `fn` at RATE_HZ on a thread while inside."""
    stop = threading.Event()

    def loop() -> None:
        next_at = time.monotonic()
        while not stop.wait(max(0.0, next_at - time.monotonic())):
            fn()
            next_at += 1.0 / RATE_HZ

    thread = threading.Thread(target=loop, daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join()


# -- set-up ----------------------------------------------------------------------------------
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


def _ros_messages(scan_type, odom_type):
    """A scan of the empty room from POSE (sim.lidar) and the odometry there."""
    from robot_agent.drivers import ros2_convert as convert
    from sim.lidar import Lidar

    world = _empty_room()
    lidar = Lidar()
    p = lidar.params
    scan = scan_type()
    scan.header.frame_id = "base_laser"
    scan.angle_min, scan.angle_max, scan.angle_increment = (
        p.angle_min,
        p.angle_max,
        p.angle_increment,
    )
    scan.range_min, scan.range_max = p.range_min, p.range_max
    scan.ranges = lidar.cast(world.occupancy(), world.resolution, world.origin, *POSE)
    odom = odom_type()
    odom.header.frame_id, odom.child_frame_id = "odom", "base_link"
    odom.pose.pose.position.x, odom.pose.pose.position.y = POSE[0], POSE[1]
    odom.pose.pose.orientation = convert.quaternion_of(POSE[2])
    return scan, odom


def _empty_room():
    """The "open" scenario's room: 12 x 8 m, walls only."""
    from common.grid import empty_grid
    from sim.driver import OPEN_ROOM_M
    from sim.shapes import border_walls
    from sim.world import World

    grid = empty_grid(*OPEN_ROOM_M, 0.05)
    border_walls(grid, 0.15)
    return World(grid)


def _private_ros_domain() -> None:
    """Set before rclpy.init: nothing else on this machine or the LAN sees the bench's nodes."""
    os.environ["ROS_DOMAIN_ID"] = str(random.SystemRandom().randint(1, 100))
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    os.environ["ROS_STATIC_PEERS"] = ""


@contextmanager
def _serving_edge(settings) -> Iterator[None]:
    """The edge services in a thread while inside."""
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
