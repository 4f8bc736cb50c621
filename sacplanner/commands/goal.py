"""``sacplanner goal r1 X Y [YAW] [--wait S]``: send a navigation goal (map frame) to one
robot; ``sacplanner goal --cancel --robot r1 [--goal-id N]``: cancel its goal.

The goal goes to the edge (its pipeline workers, or the waypoint service) like a robot
agent's own; the edge acts on it only while the robot is connected (holds its liveliness
token). goal_id is the time in ms, so a later goal always counts as new. With ``--wait``
the command waits for the edge's verdict (GoalResult) and prints it: exit 0 when the goal
is reached, 1 when it is aborted, cancelled or still active at the end of the wait.

A cancel goes to the edge and to the robot's agent (which stops at once). Without
``--goal-id`` the goal is the one the robot reports in its status. The command waits for
the edge's or the robot's word that the goal is cancelled.
"""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Callable

import zenoh

from common import keys
from common.codec import MessageError, decode, encode
from common.keys import Topic
from common.messages import Goal, GoalCancel, GoalResult, Status
from common.transport import open_session_retrying, wait_until
from sacplanner.edge_options import add_connect_option, client_settings


def register(sub) -> None:
    p = sub.add_parser("goal", help="send a navigation goal to a robot, or cancel its goal")
    p.add_argument("robot_id", nargs="?", help="robot id, e.g. r1")
    p.add_argument("x", type=float, nargs="?", help="goal x, m (map frame)")
    p.add_argument("y", type=float, nargs="?", help="goal y, m (map frame)")
    p.add_argument("yaw", type=float, nargs="?", default=0.0, help="goal heading, rad")
    p.add_argument("--cancel", action="store_true", help="cancel the robot's goal instead")
    p.add_argument("--robot", metavar="ID", help="the robot (with --cancel)")
    p.add_argument("--goal-id", type=int, help="the goal to cancel (default: the robot's own)")
    p.add_argument(
        "--wait",
        type=float,
        metavar="S",
        help="wait up to S seconds for the goal's outcome and print it (exit 0 if reached)",
    )
    add_connect_option(p)
    p.add_argument("--timeout", type=float, default=5.0, help="seconds to reach the edge")
    p.set_defaults(func=run)


def make_goal(robot_id: str, x: float, y: float, yaw: float = 0.0) -> Goal:
    now = time.time()
    return Goal(robot_id=robot_id, stamp=now, x=x, y=y, yaw=yaw, goal_id=int(now * 1000))


def send_goal(session: zenoh.Session, goal: Goal, timeout_s: float) -> bool:
    """Publish `goal` once the edge (a worker or the waypoint service) subscribes to it;
    False if none did in time."""
    return _publish_once(session, goal.robot_id, Topic.GOAL, goal, timeout_s)


def send_cancel(session: zenoh.Session, cancel: GoalCancel, timeout_s: float) -> bool:
    """Publish `cancel` once the edge or the robot subscribes to it; False if none did."""
    return _publish_once(session, cancel.robot_id, Topic.CANCEL, cancel, timeout_s)


def _publish_once(session, robot_id: str, topic: Topic, message, timeout_s: float) -> bool:
    # Reliable and blocking: unlike a tick's data, a dropped goal or cancel is not replaced.
    publisher = session.declare_publisher(
        keys.robot_key(robot_id, topic, prefix=keys.prefix_from_env()),
        congestion_control=zenoh.CongestionControl.BLOCK,
    )
    try:
        deadline = time.monotonic() + timeout_s
        if not wait_until(lambda: publisher.matching_status.matching, deadline):
            return False
        publisher.put(encode(message))
        return True
    finally:
        publisher.undeclare()


class Watch:
    """The newest message of one robot topic that satisfies `wanted`, from a subscriber."""

    def __init__(self, session, robot_id: str, topic: Topic, model, wanted: Callable) -> None:
        self._wanted, self._model = wanted, model
        self._found = threading.Event()
        self.message = None
        self._sub = session.declare_subscriber(
            keys.robot_key(robot_id, topic, prefix=keys.prefix_from_env()), self._on_sample
        )

    def _on_sample(self, sample) -> None:
        try:
            message = decode(sample.payload, self._model)
        except MessageError:
            return
        if self._wanted(message):
            self.message = message
            self._found.set()

    def wait(self, timeout_s: float):
        self._found.wait(timeout_s)
        return self.message

    def close(self) -> None:
        self._sub.undeclare()


def describe(result: GoalResult) -> str:
    text = f"goal {result.goal_id} of {result.robot_id}: {result.outcome}"
    if result.reason:
        text += f" ({result.reason})"
    if result.recoveries:
        text += f", {result.recoveries} recoveries"
    return text


def run(args) -> int:
    settings = client_settings(args)
    try:
        if args.cancel:
            work = _cancel_work(args)
        else:
            if args.robot_id is None or args.x is None or args.y is None:
                raise ValueError("give ROBOT_ID X Y [YAW], or --cancel --robot ID")
            work = _goal_work(args, make_goal(args.robot_id, args.x, args.y, args.yaw))
    except ValueError as err:
        print(f"sacplanner goal: {err}", file=sys.stderr)
        return 2
    try:
        with open_session_retrying(settings, timeout_s=args.timeout) as session:
            return work(session)
    except TimeoutError as err:
        print(f"sacplanner goal: {err}", file=sys.stderr)
        return 1


def _goal_work(args, goal: Goal) -> Callable[[zenoh.Session], int]:
    def work(session: zenoh.Session) -> int:
        watch = None
        if args.wait is not None:
            watch = Watch(
                session,
                goal.robot_id,
                Topic.GOAL_RESULT,
                GoalResult,
                lambda r: r.goal_id == goal.goal_id and r.outcome != "active",
            )
        try:
            if not send_goal(session, goal, args.timeout):
                _nobody(goal.robot_id, Topic.GOAL)
                return 1
            print(
                f"goal {goal.goal_id} for {goal.robot_id}: x={goal.x} y={goal.y} yaw={goal.yaw:.3f}"
            )
            if watch is None:
                return 0
            result = watch.wait(args.wait)
        finally:
            if watch is not None:
                watch.close()
        if result is None:
            print(f"goal {goal.goal_id} of {goal.robot_id}: still active after {args.wait} s")
            return 1
        print(describe(result))
        return 0 if result.outcome == "reached" else 1

    return work


def _cancel_work(args) -> Callable[[zenoh.Session], int]:
    robot_id = args.robot or args.robot_id
    if robot_id is None:
        raise ValueError("--cancel needs --robot ID")
    keys.validate_robot_id(robot_id)

    def work(session: zenoh.Session) -> int:
        goal_id = args.goal_id
        if goal_id is None:
            status = Watch(session, robot_id, Topic.STATUS, Status, lambda s: s.goal_id is not None)
            found = status.wait(args.timeout)
            status.close()
            if found is None:
                print(
                    f"sacplanner goal: no status with a goal from {robot_id} in {args.timeout} s "
                    "(is its agent running? or give --goal-id)",
                    file=sys.stderr,
                )
                return 1
            goal_id = found.goal_id
        confirmed = [
            Watch(session, robot_id, Topic.GOAL_RESULT, GoalResult, _cancelled_result(goal_id)),
            Watch(session, robot_id, Topic.STATUS, Status, _cancelled_status(goal_id)),
        ]
        try:
            cancel = GoalCancel(robot_id=robot_id, stamp=time.time(), goal_id=goal_id)
            if not send_cancel(session, cancel, args.timeout):
                _nobody(robot_id, Topic.CANCEL)
                return 1
            deadline = time.monotonic() + args.timeout
            wait_until(lambda: any(w.message is not None for w in confirmed), deadline)
        finally:
            for watch in confirmed:
                watch.close()
        if all(w.message is None for w in confirmed):
            print(f"goal {goal_id} of {robot_id}: cancel sent, not confirmed in {args.timeout} s")
            return 1
        print(f"goal {goal_id} of {robot_id}: cancelled")
        return 0

    return work


def _cancelled_result(goal_id: int) -> Callable[[GoalResult], bool]:
    return lambda r: r.goal_id == goal_id and r.outcome == "cancelled"


def _cancelled_status(goal_id: int) -> Callable[[Status], bool]:
    return lambda s: s.goal_id == goal_id and s.goal_outcome == "cancelled"


def _nobody(robot_id: str, topic: Topic) -> None:
    key = keys.robot_key(robot_id, topic, prefix=keys.prefix_from_env())
    print(
        f"sacplanner goal: nobody subscribes to {key} (is the edge running: `sacplanner serve`?)",
        file=sys.stderr,
    )
