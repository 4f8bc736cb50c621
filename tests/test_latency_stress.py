"""Latency stress: real edge services behind a delaying, lossy Zenoh relay, and an overloaded edge.

The edge serves under the key prefix "edge" while the robot agent speaks the default "sacp"
and connects to a relay instead of the edge. The relay is a Zenoh session that mirrors the
robot's liveliness token and topics from "sacp" to "edge", and the edge's commands and
inference token back; each command is held for a delay (plus jitter) or dropped with a given
probability. Edge and agent run unchanged: only the link between them is made worse.
"""

from __future__ import annotations

import heapq
import itertools
import queue
import threading
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass

import numpy as np
import pytest
import zenoh
from edgeutil import edge_in_thread
from netutil import loopback_endpoint

from common import keys
from common.codec import decode
from common.config import AgentZenohSettings, ZenohSettings
from common.keys import Topic
from common.messages import Status, VelocityCommand
from common.transport import open_session, open_session_retrying, wait_until
from robot_agent.agent import AgentSettings, RobotAgent
from robot_agent.watchdog import LatencyWatchdog
from services.base import COMMAND_QOS
from services.costmap.stage import CostmapStage
from services.edge import EdgeSettings, close_services, start_services
from services.inference.planners.base import LocalPlanner, PlannerInput, PlannerOutput
from services.inference.stage import InferenceStage
from services.waypoint.stage import WaypointStage
from sim.driver import SimRobot, SimWorld

pytestmark = [pytest.mark.timeout(20), pytest.mark.xdist_group("latency_stress")]  # one edge

WAIT_S = 8.0
EDGE_PREFIX = "edge"
ROBOT_PREFIX = keys.DEFAULT_PREFIX  # what the agent always uses
UPLINK_TOPICS = (Topic.ODOM, Topic.SCAN, Topic.GOAL, Topic.PLANNER, Topic.STATUS)
MAX_AGE = AgentSettings().max_command_age


@pytest.fixture(scope="module")
def edge() -> Iterator[str]:
    """An edge (sp planner, no map) serving under the "edge" prefix; its endpoint."""
    endpoint = loopback_endpoint()
    settings = EdgeSettings(
        zenoh=ZenohSettings(listen=[endpoint]),
        instance="stress",
        planner="sp",
        extra_planners=[],
        key_prefix=EDGE_PREFIX,
    )
    with edge_in_thread(settings, wait_s=WAIT_S):
        yield endpoint


def _swap_prefix(key: str, old: str, new: str) -> str:
    assert key.startswith(old + "/"), key
    return new + key[len(old) :]


@dataclass(frozen=True)
class Impairment:
    """What the relay does to each command: hold it delay_s + U(0, jitter_s), or lose it."""

    delay_s: float = 0.0
    jitter_s: float = 0.0
    loss: float = 0.0


class DelayLine:
    """Puts each (key, payload) on the session once its due time has come, from one thread."""

    def __init__(self, session: zenoh.Session):
        self._session = session
        self._due: list[tuple[float, int, str, bytes]] = []
        self._order = itertools.count()  # ties keep arrival order
        self._changed = threading.Condition()
        self._closed = False
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def push(self, due: float, key: str, payload: bytes) -> None:
        with self._changed:
            heapq.heappush(self._due, (due, next(self._order), key, payload))
            self._changed.notify()

    def _run(self) -> None:
        while True:
            with self._changed:
                while not self._closed and (not self._due or self._due[0][0] > time.monotonic()):
                    timeout = self._due[0][0] - time.monotonic() if self._due else None
                    self._changed.wait(timeout)
                if self._closed:
                    return
                _, _, key, payload = heapq.heappop(self._due)
            self._session.put(
                key,
                payload,
                priority=COMMAND_QOS.priority,
                express=COMMAND_QOS.express,
                congestion_control=COMMAND_QOS.congestion_control,
            )

    def close(self) -> None:
        with self._changed:
            self._closed = True
            self._changed.notify()
        self._thread.join(WAIT_S)


class ImpairedRelay:
    """A Zenoh peer between robots ("sacp", they connect to `endpoint`) and the edge ("edge")."""

    def __init__(self, edge_endpoint: str, impairment: Impairment, seed: int = 0):
        self.endpoint = loopback_endpoint()
        self.impairment = impairment
        self.forwarded = 0
        self.lost = 0
        self._rng = np.random.default_rng(seed)
        self._tokens: dict[str, zenoh.LivelinessToken] = {}
        self._exit = ExitStack()
        settings = ZenohSettings(listen=[self.endpoint], connect=[edge_endpoint])
        self.session = self._exit.enter_context(open_session_retrying(settings, timeout_s=WAIT_S))
        self._delay_line = DelayLine(self.session)
        self._exit.callback(self._delay_line.close)
        s = self.session
        for topic in UPLINK_TOPICS:
            s.declare_subscriber(keys.robot_wildcard(topic), self._uplink)
        s.declare_subscriber(keys.robot_wildcard(Topic.CMD_VEL, prefix=EDGE_PREFIX), self._downlink)
        # Tokens both ways: the edge serves only robots it sees alive, the agent moves only
        # while it sees an inference service.
        for wildcard, old, new in (
            (keys.robot_alive_wildcard(), ROBOT_PREFIX, EDGE_PREFIX),
            (
                keys.service_alive_wildcard("inference", prefix=EDGE_PREFIX),
                EDGE_PREFIX,
                ROBOT_PREFIX,
            ),
        ):
            s.liveliness().declare_subscriber(
                wildcard, lambda sample, o=old, n=new: self._mirror(sample, o, n), history=True
            )

    def _uplink(self, sample: zenoh.Sample) -> None:
        key = _swap_prefix(str(sample.key_expr), ROBOT_PREFIX, EDGE_PREFIX)
        self.session.put(key, sample.payload, priority=sample.priority, express=True)

    def _downlink(self, sample: zenoh.Sample) -> None:
        imp = self.impairment
        if self._rng.random() < imp.loss:
            self.lost += 1
            return
        self.forwarded += 1
        due = time.monotonic() + imp.delay_s + self._rng.uniform(0.0, imp.jitter_s)
        key = _swap_prefix(str(sample.key_expr), EDGE_PREFIX, ROBOT_PREFIX)
        self._delay_line.push(due, key, sample.payload.to_bytes())

    def _mirror(self, sample: zenoh.Sample, old: str, new: str) -> None:
        key = _swap_prefix(str(sample.key_expr), old, new)
        if sample.kind == zenoh.SampleKind.PUT:
            self._tokens[key] = self.session.liveliness().declare_token(key)
        elif (token := self._tokens.pop(key, None)) is not None:
            token.undeclare()

    def close(self) -> None:
        self._exit.close()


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
class RelayedRobot:
    robot: SimRobot
    agent: RobotAgent
    watchdog: RecordingWatchdog
    relay: ImpairedRelay
    statuses: queue.Queue[Status]  # as the edge side receives them, through the relay

    def advanced(self, metres: float, x0: float) -> bool:
        return self.robot.pose[0] >= x0 + metres


@contextmanager
def relayed_robot(edge_endpoint: str, impairment: Impairment) -> Iterator[RelayedRobot]:
    """Robot r1 alone in the open room, its agent talking to the edge through a relay."""
    with ExitStack() as stack:
        relay = ImpairedRelay(edge_endpoint, impairment)
        stack.callback(relay.close)
        statuses: queue.Queue[Status] = queue.Queue()
        relay.session.declare_subscriber(
            keys.robot_key("r1", Topic.STATUS, prefix=EDGE_PREFIX),
            lambda sample: statuses.put(decode(sample.payload, Status)),
        )
        world = stack.enter_context(SimWorld.from_scenario("open", robots=1))
        agent, watchdog = _agent(world.robot("r1"), relay.endpoint)
        stack.enter_context(agent)
        yield RelayedRobot(world.robot("r1"), agent, watchdog, relay, statuses)


def _reported(statuses: queue.Queue[Status], state: str) -> bool:
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline:
        try:
            if statuses.get(timeout=0.1).state == state:
                return True
        except queue.Empty:
            pass
    return False


def test_a_delay_within_the_command_age_keeps_the_robot_driving(edge):
    delay = 0.04
    with relayed_robot(edge, Impairment(delay_s=delay, jitter_s=0.02)) as rig:
        x0 = rig.robot.pose[0]
        assert wait_until(
            lambda: rig.advanced(0.3, x0) and rig.agent.metrics.accepted >= 10,
            time.monotonic() + WAIT_S,
        )
        assert _reported(rig.statuses, "driving")
    m = rig.agent.metrics
    assert min(m.latencies) >= delay  # every command really came through the delay
    assert max(rig.watchdog.accepted_ages) <= MAX_AGE
    assert m.dropped_stale <= m.accepted // 4  # a busy machine may push a few past the limit


def test_a_delay_beyond_the_command_age_never_moves_the_robot(edge):
    delay = 2 * MAX_AGE
    with relayed_robot(edge, Impairment(delay_s=delay)) as rig:
        assert wait_until(lambda: rig.agent.metrics.dropped_stale >= 5, time.monotonic() + WAIT_S)
        assert _reported(rig.statuses, "stopped_stale")
        assert rig.agent.state == "stopped_stale"
    m = rig.agent.metrics
    assert m.accepted == 0 and rig.watchdog.accepted_ages == []
    assert min(m.latencies) >= delay
    trajectory = rig.robot.trajectory()
    assert trajectory and all(p.v == 0.0 and p.w == 0.0 for p in trajectory)  # from the start


def test_losing_a_third_of_the_commands_slows_the_robot_but_it_keeps_going(edge):
    with relayed_robot(edge, Impairment(loss=0.3)) as rig:
        x0 = rig.robot.pose[0]
        relay = rig.relay
        assert wait_until(lambda: relay.forwarded + relay.lost >= 25, time.monotonic() + WAIT_S)
        assert wait_until(lambda: rig.advanced(0.3, x0), time.monotonic() + WAIT_S)
    relay = rig.relay
    assert 0.15 <= relay.lost / (relay.forwarded + relay.lost) <= 0.45
    states = [p.state for p in rig.robot.trajectory()]
    first_stop = states.index("stopped_timeout")  # a lost command outlives command_timeout...
    assert "driving" in states[first_stop:]  # ...and the next fresh one resumes the drive
    assert rig.watchdog.accepted_ages and max(rig.watchdog.accepted_ages) <= MAX_AGE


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
