"""The in-process pipeline and the distributed one give the same commands for the same inputs.

Ten ticks of robot r1 in case C2 (the UNIX maze, with its unexpected box on the plan) are
recorded from the simulator while the in-process pipeline drives the robot, so the scans and
poses change from tick to tick. The recorded (LaserScan, Odometry, Goal) sequence then goes
(i) through the stages as ``sim.runner.ClosedLoop`` composes them and (ii) over Zenoh on
loopback through the real edge, one tick at a time so that no tick is dropped as stale:
the three services (Zenoh hops between the stages) and a pipeline worker (the stages
handing over in memory); the commands must agree tick for tick.
"""

from __future__ import annotations

import queue
import time
from collections.abc import Iterator
from contextlib import contextmanager

import msgpack
import pytest
import zenoh
from edgeutil import edge_in_thread, worker_in_thread
from netutil import loopback_endpoint

from common import keys
from common.codec import decode, encode
from common.config import ZenohSettings
from common.keys import Topic
from common.messages import Goal, LaserScan, Odometry, VelocityCommand
from common.transport import open_session_retrying, wait_until
from robot_agent.drivers.base import SensorFrame
from sacplanner.commands.health import query_health
from services.edge import SERVICE_NAMES, EdgeSettings
from services.inference.registry import make_planner
from sim.driver import SimWorld
from sim.runner import ClosedLoop
from sim.scenarios.unix_maze import SHIPPED_MAP, make_scenario

pytestmark = [pytest.mark.timeout(20), pytest.mark.xdist_group("equivalence")]  # one edge

WAIT_S = 10.0  # loading the policy and the first forward pass on a busy machine
TICKS = 10
TICK_S = 0.2
SCENARIO = "c2"
ROBOT = "r1"
INSTANCE = "equivalence"

Tick = tuple[LaserScan, Odometry]


def _messages(frame: SensorFrame, seq: int) -> Tick:
    """The scan and odometry a robot agent sends for one sensor frame."""
    o = frame.odom
    scan = frame.geometry.to_laserscan(ROBOT, seq, frame.stamp, frame.ranges)
    odom = Odometry(
        robot_id=ROBOT, seq=seq, stamp=frame.stamp, x=o.x, y=o.y, yaw=o.yaw, v=o.v, w=o.w
    )
    return scan, odom


class InProcessPipeline:
    """costmap -> waypoint -> inference, composed by the simulator's closed loop."""

    def __init__(self, planner: str):
        loop = ClosedLoop(make_scenario(SCENARIO), make_planner(planner))
        self.stages = (loop.costmap_stage, loop.waypoint_stage, loop.inference)

    def command(self, scan: LaserScan, odom: Odometry, goal: Goal) -> VelocityCommand:
        costmaps, waypoints, inference = self.stages
        costmap = costmaps.update(scan, odom)
        return inference.plan(costmap, waypoints.update(costmap, goal))


@pytest.fixture(scope="module")
def recording() -> tuple[Goal, list[Tick]]:
    """The goal and TICKS (scan, odometry) of r1, driven in real kinematics by sp in-process."""
    sim = SimWorld.from_scenario(SCENARIO, robots=1)
    robot = sim.robot(ROBOT)
    target = robot.goal()
    goal = Goal(robot_id=ROBOT, stamp=0.0, x=target.x, y=target.y, yaw=target.yaw, goal_id=1)
    driver = InProcessPipeline("sp")
    ticks: list[Tick] = []
    for seq in range(TICKS):
        sim.step(TICK_S if seq else 0.0, now=seq * TICK_S)  # each step takes one scan
        frame = robot.read_scan(timeout=0.0)
        assert frame is not None
        ticks.append(_messages(frame, seq))
        command = driver.command(*ticks[-1], goal)
        robot.apply(command.v, command.w, "driving")
    assert ticks[-1][1].x != ticks[0][1].x  # the robot moved: the ticks differ
    return goal, ticks


EDGES = {"services": len(SERVICE_NAMES), "worker": 1}  # edge kind -> services that answer


@pytest.fixture(scope="module", params=sorted(EDGES))
def edge(request) -> Iterator[tuple[str, int]]:
    """The three services, or one pipeline worker, with the C2 map, sp by default and sac on
    request; (endpoint, how many services hold the robot)."""
    endpoint = loopback_endpoint()
    settings = EdgeSettings(
        zenoh=ZenohSettings(listen=[endpoint]),
        instance=INSTANCE,
        map_path=SHIPPED_MAP,
        planner="sp",
        extra_planners=["sac"],
        pair_deadline_ms=60_000.0,  # a slow first forward pass must not drop tick 0
        # Planned in the tick, as in process: with a planner process the first ticks of a
        # goal are answered `stop:planning` (tests/test_background_planning.py).
        background_planning=False,
    )
    serving = edge_in_thread if request.param == "services" else worker_in_thread
    with serving(settings, wait_s=WAIT_S):
        yield endpoint, EDGES[request.param]


def _robots_seen(session: zenoh.Session) -> dict[str, list[str]]:
    answers = query_health(session, [], timeout_s=WAIT_S)
    return {h["service"]: h["robots"] for key, h in answers.items() if key.endswith(INSTANCE)}


@contextmanager
def _robot_session(endpoint: str) -> Iterator[zenoh.Session]:
    """A session for r1; on exit, waits until every service has forgotten r1."""
    settings = ZenohSettings(listen=[], connect=[endpoint])
    with open_session_retrying(settings, timeout_s=WAIT_S, interval_s=0.1) as observer:
        with open_session_retrying(settings, timeout_s=WAIT_S, interval_s=0.1) as session:
            yield session

        def forgotten() -> bool:
            return all(ROBOT not in robots for robots in _robots_seen(observer).values())

        assert wait_until(forgotten, time.monotonic() + WAIT_S)  # the next test starts clean


def _distributed_commands(
    edge: tuple[str, int], planner: str, goal: Goal, ticks: list[Tick]
) -> list[VelocityCommand]:
    """Publish the ticks as r1 one at a time, each once the previous one was answered."""
    endpoint, services = edge
    received: queue.Queue[VelocityCommand] = queue.Queue()
    with _robot_session(endpoint) as session:
        token = session.liveliness().declare_token(keys.robot_alive_key(ROBOT))
        session.declare_subscriber(
            keys.robot_key(ROBOT, Topic.CMD_VEL),
            lambda sample: received.put(decode(sample.payload, VelocityCommand)),
        )
        put = {
            topic: session.declare_publisher(keys.robot_key(ROBOT, topic)).put
            for topic in (Topic.ODOM, Topic.SCAN, Topic.GOAL, Topic.PLANNER)
        }
        odom0, choice = ticks[0][1], msgpack.packb({"planner": planner})

        def intent() -> None:
            """Goal and planner choice, re-sent before every tick as the agent does: a
            service drops what comes before it has seen r1's token, so one copy may be lost."""
            put[Topic.GOAL](encode(goal))
            put[Topic.PLANNER](choice)

        def primed() -> bool:  # until every service holds r1 as alive, no scan is sent
            intent()
            put[Topic.ODOM](encode(odom0))
            seen = _robots_seen(session)
            return len(seen) == services and all(ROBOT in r for r in seen.values())

        assert wait_until(primed, time.monotonic() + WAIT_S)
        commands = []
        for scan, odom in ticks:
            intent()
            if scan.seq:
                put[Topic.ODOM](encode(odom))
            put[Topic.SCAN](encode(scan))
            commands.append(received.get(timeout=WAIT_S))
        token.undeclare()
    return commands


@pytest.mark.parametrize("planner", ["sp", "sac"])
def test_in_process_and_distributed_pipelines_give_the_same_commands(edge, recording, planner):
    goal, ticks = recording
    pipeline = InProcessPipeline(planner)
    local = [pipeline.command(scan, odom, goal) for scan, odom in ticks]
    remote = _distributed_commands(edge, planner, goal, ticks)
    assert [c.seq for c in remote] == [c.seq for c in local] == list(range(TICKS))
    assert [c.planner for c in remote] == [c.planner for c in local] == [planner] * TICKS
    for mine, theirs in zip(local, remote, strict=True):
        assert theirs.v == pytest.approx(mine.v, abs=1e-6), mine.seq
        assert theirs.w == pytest.approx(mine.w, abs=1e-6), mine.seq
        assert theirs.stamp == mine.stamp
    assert any(abs(c.v) > 0.05 for c in local)  # real commands, not a row of stops
