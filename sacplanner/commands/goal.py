"""``sacplanner goal r1 X Y [YAW]``: send a navigation goal (map frame) to one robot.

The goal goes to the edge (its pipeline workers, or the waypoint service) like a robot
agent's own; the edge acts on it only while the robot is connected (holds its liveliness
token). goal_id is the time in ms, so a later goal always counts as new.
"""

from __future__ import annotations

import os
import sys
import time

import zenoh

from common import keys
from common.codec import encode
from common.config import AgentZenohSettings
from common.keys import Topic
from common.messages import Goal
from common.transport import open_session_retrying, wait_until


def register(sub) -> None:
    p = sub.add_parser("goal", help="send a navigation goal to a robot")
    p.add_argument("robot_id", help="robot id, e.g. r1")
    p.add_argument("x", type=float, help="goal x, m (map frame)")
    p.add_argument("y", type=float, help="goal y, m (map frame)")
    p.add_argument("yaw", type=float, nargs="?", default=0.0, help="goal heading, rad")
    p.add_argument(
        "--connect",
        action="append",
        metavar="EP",
        help="edge or router endpoint (repeatable; default tcp/127.0.0.1:7447)",
    )
    p.add_argument("--timeout", type=float, default=5.0, help="seconds to reach the edge")
    p.set_defaults(func=run)


def make_goal(robot_id: str, x: float, y: float, yaw: float = 0.0) -> Goal:
    now = time.time()
    return Goal(robot_id=robot_id, stamp=now, x=x, y=y, yaw=yaw, goal_id=int(now * 1000))


def send_goal(session: zenoh.Session, goal: Goal, timeout_s: float) -> bool:
    """Publish `goal` once the edge (a worker or the waypoint service) subscribes to it;
    False if none did in time."""
    # Reliable and blocking: unlike a tick's data, a dropped goal is not replaced by the next.
    publisher = session.declare_publisher(
        keys.robot_key(goal.robot_id, Topic.GOAL, prefix=_prefix()),
        congestion_control=zenoh.CongestionControl.BLOCK,
    )
    try:
        deadline = time.monotonic() + timeout_s
        if not wait_until(lambda: publisher.matching_status.matching, deadline):
            return False
        publisher.put(encode(goal))
        return True
    finally:
        publisher.undeclare()


def run(args) -> int:
    try:
        goal = make_goal(args.robot_id, args.x, args.y, args.yaw)
    except ValueError as err:
        print(f"sacplanner goal: {err}", file=sys.stderr)
        return 2
    settings = AgentZenohSettings(connect=args.connect) if args.connect else AgentZenohSettings()
    try:
        with open_session_retrying(settings, timeout_s=args.timeout) as session:
            sent = send_goal(session, goal, args.timeout)
    except TimeoutError as err:
        print(f"sacplanner goal: {err}", file=sys.stderr)
        return 1
    if not sent:
        key = keys.robot_key(goal.robot_id, Topic.GOAL, prefix=_prefix())
        print(
            f"sacplanner goal: nobody subscribes to {key} (is the edge running: "
            "`sacplanner serve`?)",
            file=sys.stderr,
        )
        return 1
    print(f"goal {goal.goal_id} for {goal.robot_id}: x={goal.x} y={goal.y} yaw={goal.yaw:.3f}")
    return 0


def _prefix() -> str:
    """The deployment's key prefix: SACP_KEY_PREFIX, as the services read it."""
    return os.environ.get("SACP_KEY_PREFIX", keys.DEFAULT_PREFIX)
