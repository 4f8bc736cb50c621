"""Launch the sacplanner agent on a ROS 2 robot (defaults: a Jackal, params/jackal.yaml):

    ros2 launch deploy/ros2/launch/sacp_agent.launch.py robot_id:=j100 connect:=tcp/EDGE:7447

It runs one process, the same command as without `launch` (`agent_command` builds it, and
the tests run what it builds): `sacplanner agent --driver ros2 ... --ros-args -r __ns:=NS
-r __node:=NAME --params-file FILE`. The node is a lifecycle node that activates itself
unless the params file says `autostart: false` (then add it to nav2_lifecycle_manager's
node_names).
"""

from __future__ import annotations

from pathlib import Path

PARAMS_DIR = Path(__file__).resolve().parent.parent / "params"

# name -> (default, description): the launch arguments, also agent_command's parameters.
ARGUMENTS = {
    "robot_id": ("j100", "The robot's id at the edge (keys sacp/robot/<id>/...)."),
    "connect": ("tcp/127.0.0.1:7447", "Zenoh endpoint of the edge or its router."),
    "namespace": ("/j100_0000", "The robot's ROS namespace (Clearpath: its serial)."),
    "node_name": ("sacp_agent", "The node's name."),
    "params_file": (str(PARAMS_DIR / "jackal.yaml"), "The node's parameters (YAML)."),
    "executable": ("sacplanner", "The sacplanner command (its venv's bin/ if not on PATH)."),
}


def agent_command(
    robot_id: str, connect: str, namespace: str, node_name: str, params_file: str, executable: str
) -> list[str]:
    """The agent's command line, ROS arguments last as every ROS 2 node takes them."""
    ros_args = ["--ros-args", "-r", f"__node:={node_name}"]
    if namespace:
        ros_args += ["-r", f"__ns:={namespace}"]
    if params_file:
        ros_args += ["--params-file", params_file]
    return [
        *(executable, "agent", "--driver", "ros2", "--robot-id", robot_id),
        *("--connect", connect),
        *ros_args,
    ]


def _launch_setup(context):
    from launch.actions import ExecuteProcess
    from launch.substitutions import LaunchConfiguration

    values = {name: LaunchConfiguration(name).perform(context) for name in ARGUMENTS}
    # SIGINT first: the agent stops the robot (a zero command) before it exits.
    return [ExecuteProcess(cmd=agent_command(**values), output="screen", sigterm_timeout="5")]


def generate_launch_description():
    # Imported here: the plain parts above load (and are tested) without ROS 2 `launch`.
    from launch import LaunchDescription
    from launch.actions import DeclareLaunchArgument, OpaqueFunction

    declared = [
        DeclareLaunchArgument(name, default_value=default, description=doc)
        for name, (default, doc) in ARGUMENTS.items()
    ]
    return LaunchDescription([*declared, OpaqueFunction(function=_launch_setup)])
