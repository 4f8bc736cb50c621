"""The ROS 2 driver end to end: a ROS 2 robot, the on-board agent, real Zenoh, a real edge
(the rig of ros2util)."""

from __future__ import annotations

import argparse
import time
from contextlib import ExitStack

import numpy as np
import pytest
from geometry_msgs.msg import Twist, TwistStamped
from nav_msgs.msg import Odometry
from netutil import loopback_endpoint
from rclpy.qos import qos_profile_sensor_data
from ros2util import (
    CONTROL_PERIOD,
    DRIVE_S,
    FAR_GOAL,
    GOAL,
    LIMITS,
    OUTAGE_S,
    ROS2_MARKS,
    SCHEDULING_SLACK,
    SETTINGS,
    START,
    TICK_LATENESS_S,
    WAIT_S,
    Edge,
    ManualClock,
    Rig,
    deadline,
    distance_to,
    private_ros_domain,  # noqa: F401 - autouse
    shim_rig,
)
from sensor_msgs.msg import LaserScan

from common.transport import wait_until
from robot_agent.agent import STOPPED_STATES
from robot_agent.drivers.ros2 import Ros2Driver
from robot_agent.drivers.ros2_spin import spinning_node
from sacplanner.commands import agent as agent_command

pytestmark = [
    pytest.mark.timeout(30),  # a hang guard; each test is built to end within 20 s
    *ROS2_MARKS,
]


def drives_to_goal(rig: Rig) -> None:
    rig.ros.send_goal(*GOAL)
    reached = wait_until(
        lambda: distance_to(rig.body, GOAL) <= SETTINGS.goal_tolerance, deadline(DRIVE_S)
    )
    assert reached, f"robot at {rig.body.pose}, {distance_to(rig.body, GOAL):.2f} m from goal"
    assert rig.body.collision is None
    assert max(abs(p.y - START[1]) for p in rig.body.trajectory()) > 0.3, "went round the box"


def test_robot_drives_round_a_box_to_the_goal_sent_on_goal_pose():
    with shim_rig() as rig:
        drives_to_goal(rig)
        assert wait_until(lambda: rig.ros.state_seen("goal_reached"), deadline())
        assert rig.agent.metrics.accepted > 0


def test_edge_outage_gives_zero_twists_at_the_control_rate_then_the_robot_moves_on():
    with shim_rig() as rig:
        rig.ros.send_goal(*FAR_GOAL)
        assert wait_until(lambda: rig.body.velocity[0] > 0.2, deadline(2 * WAIT_S))
        t_asked = time.monotonic()
        t_down = rig.edge.stop()
        time.sleep(OUTAGE_S)
        t_restart = time.monotonic()
        twists = rig.ros.twists_between(t_asked, t_restart)
        stops = [t for t, s in rig.ros.states_between(t_asked, t_restart) if s in STOPPED_STATES]

        # The watchdog's stop starts within its timeout + one control tick of the edge's
        # last possible command, and brakes to zero within the deceleration limit.
        assert stops, "the agent never reported a stop"
        assert stops[0] <= t_down + SETTINGS.command_timeout + CONTROL_PERIOD + SCHEDULING_SLACK
        before = rig.ros.twists_between(t_asked - 0.5, t_asked)
        braking_s = max(max(abs(v) / LIMITS.dec_v, abs(w) / LIMITS.acc_w) for _, v, w in before)
        zero_by = stops[0] + braking_s + CONTROL_PERIOD + SCHEDULING_SLACK
        zeros = [t for t, v, w in twists if v == 0.0 and w == 0.0]
        assert zeros and zeros[0] <= zero_by
        # ... and goes on commanding zero at the control rate: the base never goes unfed.
        after = [(t, v, w) for t, v, w in twists if t >= zeros[0]]
        moving = [(round(t - t_down, 3), v, w) for t, v, w in after if v != 0.0 or w != 0.0]
        states = [(round(t - t_down, 3), s) for t, s in rig.ros.states_between(t_asked, t_restart)]
        assert not moving, (
            f"twists after the first zero (s after the edge went): {moving}; "
            f"first zero at {zeros[0] - t_down:.3f} s; states {states}"
        )
        gaps = np.diff([t for t, _, _ in after])
        assert len(after) >= 0.7 * (t_restart - zeros[0]) / CONTROL_PERIOD
        # At the control rate, never silent: a busy CI box may delay one tick, not go quiet.
        assert np.percentile(gaps, 95) <= CONTROL_PERIOD + TICK_LATENESS_S
        assert gaps.max() <= 0.5
        assert rig.body.velocity == (0.0, 0.0)

        rig.edge.start()
        assert wait_until(lambda: rig.body.velocity[0] > 0.2, deadline(2 * WAIT_S)), "no resume"
        assert rig.body.collision is None


def corrupt_beams(count: int, msg: LaserScan) -> None:
    """What real LiDARs send: NaN dropouts, -inf (too close), 0.0 and over-range returns,
    a scan of NaN now and then, and now and then a scan no ROS consumer can read."""
    ranges = np.asarray(msg.ranges, np.float32)
    if count % 7 == 3:
        msg.range_max = 0.0  # below range_min: malformed, the agent must skip it
        return
    if count % 5 == 2:
        ranges[:] = np.nan
    else:
        ranges[0::11] = np.nan
        ranges[3::11] = -np.inf
        ranges[6::11] = 0.0  # below range_min: invalid (older drivers' "no return")
        ranges[9::11] = msg.range_max + 1.0
    msg.ranges = ranges


def test_nan_inf_and_out_of_range_scans_leave_the_agent_driving():
    with shim_rig(corrupt_beams) as rig:
        drives_to_goal(rig)
        sent = rig.agent.metrics.scans_sent
        assert wait_until(lambda: rig.agent.metrics.scans_sent > sent + 2, deadline())


def test_agent_command_runs_the_ros2_driver_with_ros_args_from_the_environment(monkeypatch):
    endpoint = loopback_endpoint()
    stamped: list[TwistStamped] = []
    with ExitStack() as stack:
        edge = Edge(endpoint).start()
        stack.callback(edge.stop)
        base = stack.enter_context(spinning_node("test_base"))
        base.create_subscription(TwistStamped, "platform/cmd_vel", stamped.append, 10)
        monkeypatch.setenv(
            "SACP_ROS_ARGS",
            "-r cmd_vel:=platform/cmd_vel -p cmd_vel_stamped:=true -p base_frame:=base_footprint",
        )
        parser = argparse.ArgumentParser()
        agent_command.register(parser.add_subparsers())
        argv = ["agent", "--driver", "ros2", "--connect", endpoint, "--duration", "2"]
        args = parser.parse_args(argv)
        assert args.func(args) == 0
    # No goal: the agent holds the robot still, commanding zero at the control rate.
    assert len(stamped) >= 0.7 * 2.0 / CONTROL_PERIOD
    assert all(m.header.frame_id == "base_footprint" for m in stamped)
    assert all(m.twist.linear.x == 0.0 and m.twist.angular.z == 0.0 for m in stamped)
    assert stamped[-1].header.stamp.sec > 0


def agent_cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser()
    agent_command.register(parser.add_subparsers())
    args = parser.parse_args(argv)
    return args.func(args)


def test_ros_args_on_the_command_line_set_topics_and_the_agents_own_settings(monkeypatch):
    endpoint = loopback_endpoint()
    twists: list[Twist] = []
    seen: list[float] = []
    original = agent_command.RobotAgent

    def noting_agent(robot_id, driver, settings):  # the settings the agent is built with
        seen.append(settings.robot.limits.v_max)
        return original(robot_id, driver, settings)

    monkeypatch.setattr(agent_command, "RobotAgent", noting_agent)
    monkeypatch.setenv("SACP_ROS_ARGS", "-p cmd_vel_stamped:=true")  # the command line wins
    with ExitStack() as stack:
        edge = Edge(endpoint).start()
        stack.callback(edge.stop)
        base = stack.enter_context(spinning_node("test_base"))
        base.create_subscription(Twist, "base/cmd_vel", twists.append, 10)
        ros = ["-r", "cmd_vel:=base/cmd_vel", "-p", "cmd_vel_stamped:=false"]
        ros += ["-p", "robot.limits.v_max:=0.3"]
        argv = ["agent", "--driver", "ros2", "--connect", endpoint, "--duration", "1.5"]
        assert agent_cli([*argv, "--ros-args", *ros]) == 0
    assert seen == [0.3]
    assert len(twists) >= 0.7 * 1.5 / CONTROL_PERIOD, "Twist, on the remapped topic"


def test_a_bad_agent_parameter_is_refused_naming_it(capsys):
    argv = ["agent", "--driver", "ros2", "--duration", "1"]
    assert agent_cli([*argv, "--ros-args", "-p", "robot.limits.v_max:=-1.0"]) == 2
    err = capsys.readouterr().err
    assert "robot.limits.v_max" in err and "greater than 0" in err
    assert agent_cli(["agent", "--driver", "sim", "--ros-args", "-p", "x:=1"]) == 2


def test_a_bad_qos_name_fails_the_start_saying_why():
    with pytest.raises(RuntimeError, match="configure failed: QoS reliability must be"):
        Ros2Driver("r1", {"scan_reliability": "sometimes"})


def test_scans_wait_for_fresh_odometry_and_a_fast_lidar_is_brought_down_to_the_scan_rate():
    clock = ManualClock()
    driver = Ros2Driver("r1", {"scan_rate_hz": 5.0, "max_odom_age_s": 0.3}, clock=clock)
    try:
        scan = LaserScan(angle_increment=0.1, range_max=8.0, ranges=[1.0])
        # The node's own callbacks, called as its executor would, each at a time set on
        # the driver's clock: what a message meets on arrival does not depend on when
        # this machine gets round to delivering it.
        driver._on_scan(scan)
        assert driver.read_scan(0.0) is None, "forwarded without odometry"
        driver._on_odom(Odometry())
        clock.advance(0.31)
        driver._on_scan(scan)
        assert driver.read_scan(0.0) is None, "forwarded with stale odometry"

        def lidar(period_s: float, scans: int) -> list[float]:
            """Scans every `period_s` with fresh odometry; the stamps of those forwarded."""
            stamps = []
            for _ in range(scans):
                clock.advance(period_s)
                driver._on_odom(Odometry())
                driver._on_scan(scan)
                if (frame := driver.read_scan(0.0)) is not None:
                    stamps.append(frame.stamp)
            return stamps

        fast = lidar(0.05, 20)  # 1 s of a 20 Hz LiDAR: one scan in four
        assert len(fast) == 5 and np.allclose(np.diff(fast), 0.2)
        early = lidar(0.19, 5)  # a 5 Hz LiDAR running 5% fast is not halved
        assert len(early) == 5

        # Over ROS 2: scans and odometry on their topics come out as frames.
        clock.advance(1.0)
        with spinning_node("test_sensors") as node:
            scans = node.create_publisher(LaserScan, "scan", qos_profile_sensor_data)
            odoms = node.create_publisher(Odometry, "odom", 10)
            assert wait_until(
                lambda: scans.get_subscription_count() and odoms.get_subscription_count(),
                deadline(),
            )

            def forwarded() -> bool:
                odoms.publish(Odometry())
                scans.publish(scan)
                return driver.read_scan(0.1) is not None

            assert wait_until(forwarded, deadline())
    finally:
        driver.close()
