"""Latency stress: real edge services behind the impaired link (sacplanner.link), and an
overloaded edge.

The robot agent connects to an `ImpairedLink` in front of the edge instead of the edge
itself; edge and agent run unchanged, only the TCP link between them is made worse: both
directions delayed, lossy (retransmitted), or cut off for a while.
"""

from __future__ import annotations

import queue
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass

import pytest
import zenoh
from edgeutil import edge_in_thread
from netutil import loopback_endpoint

from common import keys
from common.codec import decode
from common.config import AgentZenohSettings, ZenohSettings
from common.keys import Topic
from common.messages import Odometry, VelocityCommand
from common.transport import open_session, open_session_retrying, wait_until
from robot_agent.agent import STOPPED_STATES, AgentSettings, RobotAgent
from robot_agent.watchdog import LatencyWatchdog
from sacplanner.link.impairment import Impairment
from sacplanner.link.proxy import ImpairedLink, parse_address
from services.costmap.stage import CostmapStage
from services.edge import EdgeSettings, close_services, start_services
from services.inference.planners.base import LocalPlanner, PlannerInput, PlannerOutput
from services.inference.stage import InferenceStage
from services.waypoint.stage import WaypointStage
from sim.driver import SimRobot, SimWorld

pytestmark = [pytest.mark.timeout(30), pytest.mark.xdist_group("latency_stress")]  # one edge

WAIT_S = 8.0
SETTINGS = AgentSettings()
MAX_AGE = SETTINGS.max_command_age
# A command stops applying command_timeout after it came; the stop takes a control period to
# start and brakes from at most v_max at dec_v.
STOP_BOUND_S = (
    SETTINGS.command_timeout
    + 1.0 / SETTINGS.control_hz
    + SETTINGS.robot.limits.v_max / SETTINGS.robot.limits.dec_v
)


@pytest.fixture(scope="module")
def edge() -> Iterator[str]:
    """An edge (sp planner, no map); its endpoint."""
    endpoint = loopback_endpoint()
    settings = EdgeSettings(
        zenoh=ZenohSettings(listen=[endpoint]),
        instance="stress",
        planner="sp",
        extra_planners=[],
    )
    with edge_in_thread(settings, wait_s=WAIT_S):
        yield endpoint


def _drain(q: queue.SimpleQueue) -> list:
    """Everything in `q` now, in order."""
    return [q.get() for _ in range(q.qsize())]


class RecordingWatchdog(LatencyWatchdog):
    """The agent's own watchdog, also keeping the age of each command it accepted."""

    def __init__(self, settings: AgentSettings):
        super().__init__(settings.command_timeout, settings.max_command_age, settings.robot.limits)
        self.accepted_ages: list[float] = []

    def on_command(self, cmd: VelocityCommand, now: float) -> bool:
        accepted = super().on_command(cmd, now)
        if accepted:
            self.accepted_ages.append(now - cmd.stamp)
        return accepted


def _agent(robot: SimRobot, endpoint: str) -> tuple[RobotAgent, RecordingWatchdog]:
    settings = AgentSettings(zenoh=AgentZenohSettings(connect=[endpoint]), connect_timeout_s=WAIT_S)
    agent = RobotAgent(robot.robot_id, robot, settings)
    agent.watchdog = watchdog = RecordingWatchdog(settings)
    return agent, watchdog


@dataclass
class LinkedRobot:
    robot: SimRobot
    agent: RobotAgent
    watchdog: RecordingWatchdog
    link: ImpairedLink

    def advanced(self, metres: float, x0: float) -> bool:
        return self.robot.pose[0] >= x0 + metres


@contextmanager
def linked_robot(edge_endpoint: str, uplink: Impairment, downlink: Impairment):
    """Robot r1 alone in the open room, its agent talking to the edge through the link."""
    with ExitStack() as stack:
        link = stack.enter_context(ImpairedLink(parse_address(edge_endpoint), uplink, downlink))
        world = stack.enter_context(SimWorld.from_scenario("open", robots=1))
        agent, watchdog = _agent(world.robot("r1"), link.endpoint)
        stack.enter_context(agent)
        yield LinkedRobot(world.robot("r1"), agent, watchdog, link)


def test_a_delay_within_the_command_age_keeps_the_robot_driving(edge):
    delay = Impairment(delay_s=0.02, jitter_s=0.01)  # each way: 20..60 ms a round trip
    reported: queue.SimpleQueue[float] = queue.SimpleQueue()  # odometry's round_trip_s
    observer = AgentZenohSettings(mode="client", connect=[edge])  # the edge routes for it
    with (
        open_session_retrying(observer, timeout_s=WAIT_S) as session,
        linked_robot(edge, delay, delay) as rig,
    ):
        session.declare_subscriber(
            keys.robot_key("r1", Topic.ODOM),
            lambda sample: reported.put(decode(sample.payload, Odometry).round_trip_s),
        )
        x0 = rig.robot.pose[0]
        assert wait_until(
            lambda: rig.advanced(0.3, x0) and rig.agent.metrics.accepted >= 10,
            time.monotonic() + WAIT_S,
        )
        assert rig.agent.state == "driving"
    m = rig.agent.metrics
    round_trips = [r for r in _drain(reported) if r is not None]
    assert round_trips and min(round_trips) >= 0.02  # what the edge plans ahead by
    assert min(m.latencies) >= 0.02  # every command really came through the link, both ways
    assert max(rig.watchdog.accepted_ages) <= MAX_AGE
    assert m.dropped_stale <= m.accepted // 4  # a busy machine may push a few past the limit
    assert rig.link.stats()["connections"] >= 1


def test_a_delay_beyond_the_command_age_never_moves_the_robot(edge):
    delay = Impairment(delay_s=MAX_AGE)  # each way: twice the age limit a round trip
    with linked_robot(edge, delay, delay) as rig:
        assert wait_until(lambda: rig.agent.metrics.dropped_stale >= 5, time.monotonic() + WAIT_S)
        assert rig.agent.state == "stopped_stale"
    m = rig.agent.metrics
    assert m.accepted == 0 and rig.watchdog.accepted_ages == []
    assert min(m.latencies) >= 2 * MAX_AGE
    trajectory = rig.robot.trajectory()
    assert trajectory and all(p.v == 0.0 and p.w == 0.0 for p in trajectory)  # from the start


def test_lost_and_retransmitted_commands_come_too_late_but_the_robot_keeps_going(edge):
    # A lost command comes a 0.2 s retransmission timeout late: stale, dropped; the robot
    # brakes until the next fresh one.
    lossy = Impairment(loss=0.3)
    with linked_robot(edge, Impairment(), lossy) as rig:
        x0 = rig.robot.pose[0]
        assert wait_until(lambda: rig.agent.metrics.dropped_stale >= 3, time.monotonic() + WAIT_S)
        assert wait_until(lambda: rig.advanced(0.3, x0), time.monotonic() + WAIT_S)
    assert rig.link.stats()["downlink"]["retransmissions"] >= 3
    states = [p.state for p in rig.robot.trajectory()]
    first_stop = next(k for k, state in enumerate(states) if state in STOPPED_STATES)
    assert "driving" in states[first_stop:]  # the next fresh command resumes the drive
    assert rig.watchdog.accepted_ages and max(rig.watchdog.accepted_ages) <= MAX_AGE


def test_through_a_partition_the_robot_stops_within_the_watchdog_bound_and_resumes(edge):
    cut = Impairment(partition_s=1.0, partition_every_s=4.0)  # down 3-4 s, 7-8 s, ...
    with linked_robot(edge, cut, cut) as rig:
        link = rig.link
        assert wait_until(lambda: link.now() > 4.8, link.started_at + WAIT_S)
    down, up = link.started_at + 3.0, link.started_at + 4.0
    points = rig.robot.trajectory()
    before = [p for p in points if down - 0.6 <= p.t < down]
    assert before and all(p.state == "driving" for p in before)  # it drove into the outage
    stopped = [p for p in points if down + STOP_BOUND_S <= p.t < up]
    assert stopped and all(p.state in STOPPED_STATES and p.v == 0.0 for p in stopped)
    assert any(p.state == "driving" and p.v > 0 for p in points if p.t >= up)  # resumed
    assert max(rig.watchdog.accepted_ages) <= MAX_AGE  # nothing the outage held was applied
    x_at_stop = next(p.x for p in stopped)
    assert rig.robot.pose[0] > x_at_stop + 0.05  # and drove on


# -- an overloaded edge --------------------------------------------------------------------------


class SlowForwardPlanner(LocalPlanner):
    """Drives straight ahead, but takes `seconds` per robot, as a saturated planner would;
    sleeping rather than computing keeps the machine's CPU for the rest of the test."""

    name = "slow"

    def __init__(self, seconds: float):
        self.seconds = seconds

    def plan(self, inp: PlannerInput) -> PlannerOutput:
        time.sleep(self.seconds)
        return PlannerOutput(0.2, 0.0)


@contextmanager
def overloaded_edge(plan_s: float, max_batch: int) -> Iterator[tuple[str, zenoh.Session]]:
    """The three real services on one session, with the slow planner; endpoint and session."""
    endpoint = loopback_endpoint()
    settings = EdgeSettings(zenoh=ZenohSettings(listen=[endpoint]), instance="overload")
    settings = settings.model_copy(update={"max_batch": max_batch})
    stages = {
        "costmap": CostmapStage(),
        "waypoint": WaypointStage(clock=time.time),
        "inference": InferenceStage({"slow": SlowForwardPlanner(plan_s)}, "slow"),
    }
    with open_session(settings.zenoh) as session:
        services = start_services(session, settings, stages)
        try:
            yield endpoint, session
        finally:
            close_services(services)


def test_an_overloaded_edge_never_gets_a_stale_command_accepted():
    robots = 12
    # 12 robots' scans land together every 0.2 s; batches of 3 take 90 ms: 360 ms of planning
    # per 200 ms tick, so answers queue up and many arrive older than max_command_age.
    with overloaded_edge(plan_s=0.03, max_batch=3) as (endpoint, _), ExitStack() as stack:
        world = stack.enter_context(SimWorld.from_scenario("open", robots=robots, physics_hz=10.0))
        rigs = [_agent(robot, endpoint) for robot in world.robots.values()]
        for agent, _ in rigs:
            stack.enter_context(agent)
        agents = [agent for agent, _ in rigs]

        def judged() -> int:
            return sum(len(a.metrics.latencies) for a in agents)

        assert wait_until(lambda: judged() >= 10 * robots, time.monotonic() + WAIT_S)
    stale = sum(a.metrics.dropped_stale for a in agents)
    accepted_ages = [age for _, watchdog in rigs for age in watchdog.accepted_ages]
    assert stale > 0, "the edge was not overloaded"
    assert accepted_ages, "no command at all was fresh enough"
    assert max(accepted_ages) <= MAX_AGE
