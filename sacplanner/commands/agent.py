"""``sacplanner agent``: run the on-board robot agent against the edge.

With ``--driver sim`` the robots are simulated in real time in one process on
a shared world (one agent and one Zenoh session per robot; repeat
``--robot-id`` for a fleet). ``--driver ros2`` drives a real robot through
ROS 2, which comes with the ``ros2`` extra. Prints a JSON summary per robot at
the end (metrics, final pose, collision).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from collections.abc import Callable
from contextlib import ExitStack
from pathlib import Path
from typing import TYPE_CHECKING, Any

from common import keys
from common.config import AgentZenohSettings
from common.metrics import metrics_endpoint
from robot_agent.agent import PLANNERS, AgentSettings, RobotAgent
from sacplanner.extras import install_hint, missing_extra
from sacplanner.metrics_options import add_metrics_options, metrics_settings

if TYPE_CHECKING:
    from sim.driver import SimRobot, SimWorld

# The simulator is the `sim` extra: a robot's thin install runs --driver ros2 without it.
try:
    from sim import driver as sim_driver
except ModuleNotFoundError as err:
    if missing_extra(err) is None:
        raise
    sim_driver, SIM_MISSING = None, install_hint("--driver sim", err)

log = logging.getLogger(__name__)

PROGRESS_INTERVAL_S = 5.0
ROS2_MISSING = (
    "--driver ros2 needs the ROS 2 driver, which comes from `pip install .[ros2]` and "
    "`python deploy/ros2/build_interfaces.py` (or a sourced ROS 2 environment)"
)


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "agent", help="run the robot agent: stream scans to the edge, apply its commands"
    )
    parser.add_argument(
        "--robot-id",
        dest="robot_ids",
        action="append",
        type=_robot_id,
        metavar="ID",
        help="robot id (repeat for several simulated robots; default $SACP_ROBOT_ID or r1)",
    )
    parser.add_argument("--driver", choices=["sim", "ros2"], default="sim")
    parser.add_argument(
        "--scenario",
        choices=sim_driver.SCENARIOS if sim_driver else None,
        default="c1",
        help="sim world",
    )
    parser.add_argument(
        "--connect",
        action="append",
        metavar="EP",
        help="Zenoh endpoint of the edge or a router, e.g. tcp/10.0.0.2:7447 (repeatable)",
    )
    parser.add_argument(
        "--duration", type=_positive, default=None, help="seconds to run (default: until Ctrl-C)"
    )
    parser.add_argument("--planner", choices=PLANNERS, help="local planner to ask the edge for")
    parser.add_argument(
        "--lidar-noise", type=float, default=0.0, metavar="M", help="sim LiDAR range noise std, m"
    )
    parser.add_argument("--seed", type=int, default=0, help="sim noise seed")
    parser.add_argument(
        "--trajectories",
        type=Path,
        default=None,
        metavar="PATH",
        help="sim: write every robot's trajectory and summary here as JSON at the end",
    )
    add_metrics_options(parser, "one endpoint for every robot of this process")
    parser.add_argument(
        "--ros-args",
        dest="ros_args",
        nargs=argparse.REMAINDER,
        default=None,
        metavar="ARG",
        help="--driver ros2: ROS arguments for the node, as any ROS 2 node takes them "
        "(-p name:=value, -r from:=to, --params-file F); last on the line",
    )
    parser.set_defaults(func=run)


def _robot_id(text: str) -> str:
    try:
        return keys.validate_robot_id(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def _positive(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError("must be > 0")
    return value


def run(args: argparse.Namespace) -> int:
    try:
        settings = _settings(args)
    except ValueError as err:  # pydantic's ValidationError: bad flags or SACP_* variables
        print(f"error: {err}", file=sys.stderr)
        return 2
    robot_ids = args.robot_ids or [settings.robot_id]
    try:
        with metrics_endpoint(settings.metrics):
            if args.driver == "ros2":
                return _run_ros2(robot_ids, settings, args.duration, args.ros_args or [])
            if args.ros_args is not None:
                print("error: --ros-args is for --driver ros2", file=sys.stderr)
                return 2
            return _run_sim(robot_ids, settings, args)
    except TimeoutError as err:  # the edge never answered
        print(
            f"error: {err}; is the edge up (`sacplanner serve`) or --connect right?",
            file=sys.stderr,
        )
        return 1
    except OSError as err:  # the metrics port is taken
        print(f"error: cannot serve metrics: {err}", file=sys.stderr)
        return 1


def _settings(args: argparse.Namespace) -> AgentSettings:
    settings = AgentSettings()
    update: dict[str, Any] = {}
    if args.connect:
        update["zenoh"] = AgentZenohSettings(connect=args.connect)
    if args.planner:
        update["planner"] = args.planner
    update["metrics"] = metrics_settings(args, settings.metrics)
    return settings.model_copy(update=update)


def _run_ros2(
    robot_ids: list[str], settings: AgentSettings, duration: float | None, ros_args: list[str]
) -> int:
    if len(robot_ids) != 1:
        print("error: --driver ros2 runs one robot; give one --robot-id", file=sys.stderr)
        return 2
    try:
        from robot_agent.drivers import ros2  # optional: needs rclpy
        from robot_agent.drivers.ros2_agent_params import ParameterError
    except ImportError as err:  # ModuleNotFoundError included
        print(f"error: {ROS2_MISSING} ({err})", file=sys.stderr)
        return 2
    try:
        driver = ros2.create_driver(robot_ids[0], settings, ros_args)
    except (ParameterError, RuntimeError) as err:  # a bad parameter or a failed transition
        print(f"error: {err}", file=sys.stderr)
        return 2
    try:
        agent = RobotAgent(robot_ids[0], driver, driver.agent_settings)
        driver.attach(agent)
        agent.run(duration)
    finally:
        driver.close()
    return 0


def _run_sim(robot_ids: list[str], settings: AgentSettings, args: argparse.Namespace) -> int:
    if sim_driver is None:
        print(f"error: {SIM_MISSING}", file=sys.stderr)
        return 2
    world = sim_driver.SimWorld.from_scenario(
        args.scenario,
        robot_ids=robot_ids,
        limits=settings.robot.limits,
        lidar=settings.robot.lidar.model_copy(
            update={"rate_hz": settings.rate_hz, "range_noise_std": args.lidar_noise}
        ),
        seed=args.seed,
    )
    agents = [RobotAgent(rid, world.robot(rid), settings) for rid in robot_ids]
    with ExitStack() as stack:
        stack.enter_context(world)
        for agent in agents:
            stack.enter_context(agent)
        log.info("%d robot(s) in %s; Ctrl-C stops", len(agents), args.scenario)

        def progress() -> None:
            for agent in agents:
                _log_progress(agent, world.robot(agent.robot_id))

        _wait(args.duration, progress)
    summaries = [_summary(agent, world.robot(agent.robot_id)) for agent in agents]
    for summary in summaries:
        print(json.dumps(summary))
    if args.trajectories is not None:
        _write_trajectories(args.trajectories, args.scenario, world, summaries)
    return 0


def _write_trajectories(path: Path, scenario: str, world: SimWorld, summaries: list) -> None:
    robots = {}
    for summary in summaries:
        robot = world.robot(summary["robot_id"])
        robots[summary["robot_id"]] = {
            "summary": summary,
            "goal": None if robot.goal() is None else [robot.goal().x, robot.goal().y],
            "trajectory": [[p.t, p.x, p.y, p.yaw, p.v, p.w, p.state] for p in robot.trajectory()],
        }
    from common.grid import save_map  # OpenCV: the `sim` extra, installed with the simulator

    path.parent.mkdir(parents=True, exist_ok=True)
    world_map = save_map(world.world.grid, path.with_suffix(".map.yaml"))
    path.write_text(json.dumps({"scenario": scenario, "map": world_map.name, "robots": robots}))


def _wait(duration: float | None, progress: Callable[[], None]) -> None:
    """Sleep for `duration` s (forever if None), calling `progress` now and then; Ctrl-C ends it."""
    end = math.inf if duration is None else time.monotonic() + duration
    try:
        while (remaining := end - time.monotonic()) > 0:
            time.sleep(min(PROGRESS_INTERVAL_S, remaining))
            if time.monotonic() < end:
                progress()
    except KeyboardInterrupt:
        log.info("interrupted")


def _log_progress(agent: RobotAgent, robot: SimRobot) -> None:
    x, y, _ = robot.pose
    m = agent.metrics
    log.info(
        "robot %s: %s at (%.2f, %.2f), %d commands accepted, %d dropped, %d rejected",
        agent.robot_id,
        agent.state,
        x,
        y,
        m.accepted,
        m.dropped.total(),
        m.rejected,
    )


def _summary(agent: RobotAgent, robot: SimRobot) -> dict[str, Any]:
    x, y, yaw = robot.pose
    collision = robot.collision
    return {
        "robot_id": agent.robot_id,
        "final_state": agent.state,
        "pose": [round(x, 3), round(y, 3), round(yaw, 3)],
        "collision": None if collision is None else [round(collision.x, 3), round(collision.y, 3)],
        **agent.metrics.summary(),
    }
