"""The launch file, the Jackal params YAML and the lifecycle, with real rclpy nodes.

ROS 2's `launch` has no wheels here: the launch file's own `agent_command` (what its
launch description runs) is checked and then run as a process, with its Jackal params
file, against an edge and a simulated ROS robot under the Jackal's namespace.
"""

from __future__ import annotations

import importlib.util
import inspect
import signal
import subprocess
import sys
import time
from contextlib import ExitStack
from pathlib import Path

import pytest
import yaml
from lifecycle_msgs.msg import State, Transition
from lifecycle_msgs.srv import ChangeState, GetState
from netutil import loopback_endpoint
from ros2util import (
    DRIVE_S,
    GOAL,
    LIMITS,
    ROS2_MARKS,
    SETTINGS,
    START,
    Edge,
    RosRobot,
    deadline,
    distance_to,
    private_ros_domain,  # noqa: F401 - autouse
    room_with_box,
    shim_rig,
)

from common.transport import wait_until
from robot_agent.drivers.ros2 import Ros2Driver
from robot_agent.drivers.ros2_agent_params import AGENT_PARAMETERS
from robot_agent.drivers.ros2_params import DriverParams
from robot_agent.drivers.ros2_spin import spinning_node
from sim.driver import SimWorld

pytestmark = [pytest.mark.timeout(60), *ROS2_MARKS]

ROS2_DIR = Path(__file__).resolve().parents[1] / "deploy" / "ros2"
LAUNCH_FILE = ROS2_DIR / "launch" / "sacp_agent.launch.py"
JACKAL = ROS2_DIR / "params" / "jackal.yaml"
NAMESPACE = "/j100_0000"
DELIVERY_S = 0.2  # a command published as the node goes inactive may arrive this much later


def launch_module():
    spec = importlib.util.spec_from_file_location("sacp_agent_launch", LAUNCH_FILE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def flat(tree: dict, prefix: str = "") -> dict:
    out = {}
    for key, value in tree.items():
        name = f"{prefix}{key}"
        out.update(flat(value, f"{name}.") if isinstance(value, dict) else {name: value})
    return out


def test_the_launch_file_runs_the_agent_with_ros_args_last_and_the_jackal_params():
    launch = launch_module()
    assert list(inspect.signature(launch.agent_command).parameters) == list(launch.ARGUMENTS)
    defaults = {name: default for name, (default, _doc) in launch.ARGUMENTS.items()}
    assert Path(defaults["params_file"]) == JACKAL
    cmd = launch.agent_command(**defaults)
    assert cmd[:4] == ["sacplanner", "agent", "--driver", "ros2"]
    ros = cmd[cmd.index("--ros-args") :]
    assert ros == [
        *("--ros-args", "-r", "__node:=sacp_agent", "-r", f"__ns:={NAMESPACE}"),
        *("--params-file", str(JACKAL)),
    ]
    assert launch.agent_command(**{**defaults, "namespace": "", "params_file": ""})[-3:] == [
        "--ros-args",
        "-r",
        "__node:=sacp_agent",
    ]
    # Every parameter of the YAML is one the node declares, read back as written.
    values = flat(yaml.safe_load(JACKAL.read_text())["/**"]["ros__parameters"])
    known = {f for f in DriverParams.__dataclass_fields__} | set(AGENT_PARAMETERS)
    assert set(values) <= known, set(values) - known
    driver = Ros2Driver("j100", ros_args=["--params-file", str(JACKAL)])
    try:
        assert driver.params.scan_topic == values["scan_topic"]
        assert driver.params.tf_topic == "tf" and driver.params.cmd_vel_stamped is True
        assert driver.agent_settings.robot.footprint.length == values["robot.footprint.length"]
        assert driver.agent_settings.shield.stop_margin == values["shield.stop_margin"]
    finally:
        driver.close()


def test_the_launch_command_with_the_jackal_params_drives_a_ros_robot_to_a_goal():
    launch = launch_module()
    endpoint = loopback_endpoint()
    defaults = {name: default for name, (default, _doc) in launch.ARGUMENTS.items()}
    executable = str(Path(sys.executable).parent / "sacplanner")
    cmd = launch.agent_command(**{**defaults, "connect": endpoint, "executable": executable})
    topics = {
        "scan": f"{NAMESPACE}/sensors/lidar2d_0/scan",
        "odom": f"{NAMESPACE}/platform/odom/filtered",
        "cmd_vel": f"{NAMESPACE}/cmd_vel",
        "goal": "/goal_pose",
        "status": f"{NAMESPACE}/sacp_agent/status",
    }
    with ExitStack() as stack:
        edge = Edge(endpoint).start()
        stack.callback(edge.stop)
        sim = stack.enter_context(SimWorld(room_with_box(), {"r1": (START, None)}, limits=LIMITS))
        body = sim.robot("r1")
        node = stack.enter_context(spinning_node("test_jackal"))
        ros = RosRobot(node, body, topics=topics)
        stack.callback(ros.close)
        agent = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        try:
            assert wait_until(lambda: bool(ros.twists), deadline(20.0)), "the agent never commanded"
            ros.send_goal(*GOAL)
            reached = wait_until(
                lambda: distance_to(body, GOAL) <= SETTINGS.goal_tolerance, deadline(DRIVE_S)
            )
            assert reached, f"robot at {body.pose}"
            assert body.collision is None
        finally:
            agent.send_signal(signal.SIGINT)  # what launch sends first at shutdown
            output, _ = agent.communicate(timeout=15)
        # Ctrl-C's exit status, after a clean stop: the base's last command is a zero.
        assert agent.returncode == 130 and "Traceback" not in output, output[-3000:]
        assert wait_until(lambda: ros.twists[-1][1:] == (0.0, 0.0), deadline(1.0))
        # The agent's own log lines come through the node's logger (console and /rosout).
        assert f"[{NAMESPACE[1:]}.sacp_agent]: robot j100: agent started" in output


def test_the_generated_interfaces_are_built_once_from_their_definitions():
    from nav2_msgs.action import NavigateToPose
    from tf2_msgs.msg import TFMessage

    done = subprocess.run(
        [sys.executable, str(ROS2_DIR / "build_interfaces.py")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 0, done.stderr
    assert "tf2_msgs: up to date" in done.stdout and "nav2_msgs: up to date" in done.stdout
    # The types carry the fields of their definitions (and so of the upstream types).
    assert list(TFMessage.get_fields_and_field_types()) == ["transforms"]
    assert NavigateToPose.Feedback.get_fields_and_field_types() == {
        "current_pose": "geometry_msgs/PoseStamped",
        "navigation_time": "builtin_interfaces/Duration",
        "estimated_time_remaining": "builtin_interfaces/Duration",
        "number_of_recoveries": "int16",
        "distance_remaining": "float",
    }
    assert NavigateToPose.Result.TF_ERROR == 9002 and NavigateToPose.Result.UNKNOWN == 9000


class Lifecycle:
    """A lifecycle manager's view of one node: its change_state and get_state services."""

    # DDS discovery of the node's services: at once on an idle machine, but it took over
    # 5 s once in CI's first minute (three test workers starting on two cores). Waiting
    # longer costs nothing when they are there sooner.
    DISCOVERY_S = 20.0

    def __init__(self, node, target: str = "sacp_agent") -> None:
        self.node = node
        self._change = node.create_client(ChangeState, f"/{target}/change_state")
        self._get = node.create_client(GetState, f"/{target}/get_state")
        assert self._change.wait_for_service(timeout_sec=self.DISCOVERY_S)
        assert self._get.wait_for_service(timeout_sec=self.DISCOVERY_S)

    # A service's first answers can be lost while DDS still matches the reply's path (the
    # request path, which wait_for_service checks, matched first): ask again after a while.
    ANSWER_S = 2.0

    def _ask(self, client, request):
        """The answer, or None if none came within ANSWER_S (the request is withdrawn)."""
        future = client.call_async(request)
        if wait_until(future.done, time.monotonic() + self.ANSWER_S):
            return future.result()
        client.remove_pending_request(future)
        return None

    def change(self, transition: int) -> bool:
        """Ask for `transition`; True once it happened (its answer said so, or, the answer
        lost, the node's state moved: a transition is not asked twice)."""
        before = self.state()
        end = deadline()
        while time.monotonic() < end:
            answer = self._ask(
                self._change, ChangeState.Request(transition=Transition(id=transition))
            )
            if answer is not None:
                return answer.success
            if self.state() != before:
                return True
        raise AssertionError(f"no answer to transition {transition}")

    def state(self) -> int:
        end = deadline()
        while time.monotonic() < end:
            answer = self._ask(self._get, GetState.Request())
            if answer is not None:
                return answer.current_state.id
        raise AssertionError("no answer to get_state")


def test_lifecycle_inactive_publishes_nothing_active_drives_deactivating_stops():
    with shim_rig(parameters={"autostart": False}) as rig, spinning_node("test_manager") as node:
        manager = Lifecycle(node)
        assert manager.state() == State.PRIMARY_STATE_UNCONFIGURED
        time.sleep(1.0)
        assert rig.ros.twists_between(0.0, time.monotonic()) == []
        assert rig.agent.metrics.scans_sent == 0

        assert manager.change(Transition.TRANSITION_CONFIGURE)
        assert manager.state() == State.PRIMARY_STATE_INACTIVE
        rig.ros.send_goal(*GOAL)
        time.sleep(1.0)
        assert rig.ros.twists_between(0.0, time.monotonic()) == [], "inactive: no commands"
        assert rig.agent.metrics.scans_sent == 0 and rig.body.velocity == (0.0, 0.0)
        assert rig.driver.goal() is None, "inactive: a goal is not taken"

        assert manager.change(Transition.TRANSITION_ACTIVATE)
        assert manager.state() == State.PRIMARY_STATE_ACTIVE
        rig.ros.send_goal(*GOAL)
        assert wait_until(lambda: rig.body.velocity[0] > 0.2, deadline(10.0)), "never drove"

        assert manager.change(Transition.TRANSITION_DEACTIVATE)
        t_off = time.monotonic()
        time.sleep(1.0)
        last = rig.ros.twists_between(0.0, time.monotonic())[-1]
        assert (last[1], last[2]) == (0.0, 0.0), "the last command is a stop"
        # Active, 0.8 s would carry 16 commands at 20 Hz; the last arrives as it goes inactive.
        after = rig.ros.twists_between(t_off + DELIVERY_S, time.monotonic())
        assert after == [], f"inactive, yet {len(after)} commands"
        sent = rig.agent.metrics.scans_sent
        time.sleep(0.5)
        assert rig.agent.metrics.scans_sent == sent, "inactive, yet scans forwarded"

        assert manager.change(Transition.TRANSITION_CLEANUP)
        assert manager.state() == State.PRIMARY_STATE_UNCONFIGURED
