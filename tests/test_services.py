"""The three edge services on real Zenoh sessions over loopback, driven by fake robots.

One edge (all services, the sp planner by default, dwa on request, no static map) runs in a
thread for the module; each test talks to it with robot sessions and robot ids of its own.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import queue
import threading
import time
from collections.abc import Iterator

import msgpack
import numpy as np
import pytest
import zenoh
from edgeutil import edge_in_thread
from netutil import loopback_endpoint

from common import keys
from common.codec import decode, encode
from common.config import ZenohSettings
from common.keys import Topic
from common.messages import Costmap, Goal, LaserScan, Odometry, VelocityCommand
from common.transport import open_session_retrying, wait_until
from sacplanner.commands import goal as goal_command
from sacplanner.commands import health as health_command
from services.base import MAX_REJECT_REASONS, LatestPerRobot, SeqPairs, ServiceCounters
from services.costmap.stage import CostmapStage
from services.edge import EdgeSettings
from services.inference.planners.shortest_path import ShortestPathPlanner
from services.inference.stage import InferenceStage
from services.waypoint.stage import WaypointStage

pytestmark = pytest.mark.xdist_group("services")  # the module's edge, on one worker

WAIT_S = 5.0
TICK_S = 0.05
BEAMS = 360
INCREMENT = 2 * math.pi / BEAMS
STAGES = ["costmap", "waypoint", "inference"]


@pytest.fixture(scope="module")
def edge() -> Iterator[str]:
    """The endpoint of an edge serving every service, sp by default, dwa on request."""
    endpoint = loopback_endpoint()
    settings = EdgeSettings(
        zenoh=ZenohSettings(listen=[endpoint]),
        instance="test",
        planner="sp",
        extra_planners=["dwa"],
    )
    with edge_in_thread(settings, wait_s=WAIT_S):
        yield endpoint


def _robot_session(endpoint: str):
    return open_session_retrying(
        ZenohSettings(listen=[], connect=[endpoint]), timeout_s=WAIT_S, interval_s=0.1
    )


def _scan(robot_id: str, seq: int, stamp: float) -> LaserScan:
    return LaserScan(
        robot_id=robot_id,
        seq=seq,
        stamp=stamp,
        angle_min=-math.pi,
        angle_max=math.pi - INCREMENT,
        angle_increment=INCREMENT,
        range_min=0.1,
        range_max=10.0,
        ranges=np.full(BEAMS, np.inf, np.float32),  # open space
    )


class FakeRobot:
    """A robot's side of the protocol: token, odometry + scan per tick, goal, commands."""

    def __init__(self, session: zenoh.Session, robot_id: str):
        self.robot_id = robot_id
        self.token = session.liveliness().declare_token(keys.robot_alive_key(robot_id))
        self.received: queue.Queue[tuple[str, VelocityCommand]] = queue.Queue()
        session.declare_subscriber(
            keys.robot_key(robot_id, Topic.CMD_VEL),
            lambda s: self.received.put((str(s.key_expr), decode(s.payload, VelocityCommand))),
        )
        self.publishers = {
            topic: session.declare_publisher(keys.robot_key(robot_id, topic))
            for topic in (Topic.ODOM, Topic.SCAN, Topic.GOAL)
        }
        self.stamps: dict[int, float] = {}  # seq -> stamp of each tick sent
        self.next_seq = 0  # the seq of the next tick
        deadline = time.monotonic() + WAIT_S
        for publisher in self.publishers.values():
            assert wait_until(lambda p=publisher: p.matching_status.matching, deadline)

    def put(self, topic: Topic, payload: bytes) -> None:
        self.publishers[topic].put(payload)

    def odometry(self, seq: int) -> Odometry:
        stamp = 1000.0 + 0.2 * seq  # the robot's own clock, unrelated to the edge's
        return Odometry(
            robot_id=self.robot_id, seq=seq, stamp=stamp, x=0.0, y=0.0, yaw=0.0, v=0.0, w=0.0
        )

    def tick(self, seq: int | None = None) -> int:
        """Send one tick (odometry + scan), the next seq unless given; its seq."""
        seq = self.next_seq if seq is None else seq
        self.next_seq = max(self.next_seq, seq + 1)
        odom = self.odometry(seq)
        self.stamps[seq] = odom.stamp
        self.put(Topic.ODOM, encode(odom))
        self.put(Topic.SCAN, encode(_scan(self.robot_id, seq, odom.stamp)))
        return seq

    def tick_until(self, condition, timeout_s: float = WAIT_S) -> bool:
        """Tick every TICK_S, as a robot does, until `condition()` holds.

        One tick alone may never be served: the edge ignores a robot's data until it has
        seen the robot's liveliness token, and the token and the first tick race there
        (a single tick once left the waypoint service without the robot for 5 s).
        """
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.tick()
            if condition():
                return True
            time.sleep(TICK_S)
        return condition()

    def goal(self) -> Goal:
        return Goal(robot_id=self.robot_id, stamp=0.0, x=3.0, y=0.0, goal_id=1)

    def send_goal(self) -> None:
        self.put(Topic.GOAL, encode(self.goal()))

    def drive(self, commands: int, goal: bool = True) -> list:
        """Tick until `commands` commands came back; their (key, command)s."""
        got: list[tuple[str, VelocityCommand]] = []
        deadline = time.monotonic() + WAIT_S
        while len(got) < commands and time.monotonic() < deadline:
            if goal:
                self.send_goal()  # same goal_id: the waypoint stage plans once
            self.tick()
            try:
                got.append(self.received.get(timeout=TICK_S))
            except queue.Empty:
                continue
        assert len(got) >= commands, f"{self.robot_id}: {len(got)} commands in {WAIT_S} s"
        return got


def _health(session: zenoh.Session) -> dict[str, dict]:
    """Health of each service of the test edge, by service name."""
    answers = health_command.query_health(session, ["costmap", "waypoint", "inference"], WAIT_S)
    return {h["service"]: h for key, h in answers.items() if key.endswith("/test")}


def _cli(module, *argv: str) -> int:
    parser = argparse.ArgumentParser()
    module.register(parser.add_subparsers())
    args = parser.parse_args(argv)
    return args.func(args)


def test_each_robot_gets_its_own_commands_echoing_its_ticks(edge):
    with _robot_session(edge) as s1, _robot_session(edge) as s2:
        r1, r2 = FakeRobot(s1, "r1"), FakeRobot(s2, "r2")
        for robot in (r1, r2):
            for key, command in robot.drive(3):
                assert key == keys.robot_key(robot.robot_id, Topic.CMD_VEL)
                assert command.robot_id == robot.robot_id
                assert command.stamp == robot.stamps[command.seq]  # echoed, for its age
                assert [entry.stage for entry in command.trace] == STAGES
                assert all(e.t_in <= e.t_out for e in command.trace)
                assert command.planner == "sp"
            assert command.v > 0.0  # open space, goal 3 m ahead: it drives
            # The same stages composed in-process give the same command for the same tick.
            seq = command.seq
            costmap = CostmapStage().update(
                _scan(robot.robot_id, seq, command.stamp), robot.odometry(seq)
            )
            waypoint = WaypointStage().update(costmap, robot.goal())
            local = InferenceStage({"sp": ShortestPathPlanner()}, "sp").plan(costmap, waypoint)
            assert (local.v, local.w) == (command.v, command.w)


def test_a_malformed_scan_is_rejected_and_counted_while_others_are_served(edge):
    with _robot_session(edge) as good_session, _robot_session(edge) as bad_session:
        good, bad = FakeRobot(good_session, "good"), FakeRobot(bad_session, "bad")
        before = _health(good_session)["costmap"]["rejected"]
        short = _scan("bad", 0, 1.0).model_copy(update={"ranges": np.ones(10, np.float32)})
        bad.put(Topic.SCAN, encode(short))  # 10 beams where the angles give 360
        bad.put(Topic.SCAN, b"\xc1 not msgpack")
        bad.put(Topic.SCAN, encode(_scan("good", 0, 1.0)))  # a valid scan, but not its own
        good.drive(3)
        reasons = ("scan:ranges", "scan:<payload>", "scan:robot_id")

        def counted() -> bool:
            now = _health(good_session)["costmap"]["rejected"]
            return all(now.get(k, 0) > before.get(k, 0) for k in reasons)

        assert wait_until(counted, time.monotonic() + WAIT_S)
        health = _health(good_session)
        assert health["costmap"]["serving"]
        assert "bad" not in health["costmap"]["robots"]  # nothing valid came from it


def test_health_command_answers_for_every_service(edge, capsys):
    assert _cli(health_command, "health", "--connect", edge, "--timeout", "5") == 0
    replies = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert sorted(h["service"] for h in replies if h["instance"] == "test") == sorted(STAGES)
    assert all(h["serving"] is True for h in replies)


def test_health_command_fails_when_nothing_answers():
    nobody = loopback_endpoint()
    assert _cli(health_command, "health", "--connect", nobody, "--timeout", "0.5") == 1


def test_each_robot_chooses_its_planner_at_run_time(edge):
    with _robot_session(edge) as session:
        robot = FakeRobot(session, "r8")
        choice = session.declare_publisher(keys.robot_key("r8", Topic.PLANNER))
        assert wait_until(lambda: choice.matching_status.matching, time.monotonic() + WAIT_S)
        before = _health(session)["inference"]["rejected"].get("planner:planner", 0)
        choice.put(msgpack.packb({"planner": "teb"}))  # not loaded here: rejected
        choice.put(msgpack.packb({"planner": "dwa"}))
        _, command = robot.drive(2)[-1]  # the choice holds from the next tick planned
        assert command.planner == "dwa"
        rejected = _health(session)["inference"]["rejected"]
        assert rejected["planner:planner"] == before + 1


def test_goal_command_sets_the_goal_of_a_connected_robot(edge):
    with _robot_session(edge) as session:
        robot = FakeRobot(session, "r5")
        served = robot.tick_until(lambda: "r5" in _health(session)["waypoint"]["robots"])
        assert served, _health(session)
        assert robot.received.empty()  # served, but without a goal no command comes
        assert _cli(goal_command, "goal", "r5", "3.0", "0.0", "0.0", "--connect", edge) == 0
        _, command = robot.drive(1, goal=False)[0]
        assert command.planner == "sp" and command.v > 0.0


def test_services_drop_a_robot_whose_session_closes(edge):
    with _robot_session(edge) as observer:
        with _robot_session(edge) as session:
            FakeRobot(session, "r6").drive(1)
            assert all("r6" in h["robots"] for h in _health(observer).values())

        def dropped() -> bool:
            return all("r6" not in h["robots"] for h in _health(observer).values())

        assert wait_until(dropped, time.monotonic() + WAIT_S)


def test_a_burst_of_scans_is_answered_latest_only(edge):
    costmaps: queue.Queue[Costmap] = queue.Queue()
    with _robot_session(edge) as session:
        robot = FakeRobot(session, "r7")
        session.declare_subscriber(
            keys.robot_key("r7", Topic.COSTMAP), lambda s: costmaps.put(decode(s.payload, Costmap))
        )
        # No goal: only costmaps come back. Ticks until one is answered with nothing older
        # still to come (the newest tick's own answer), so the burst's answers stand alone.
        assert robot.tick_until(lambda: _drain(costmaps)[-1:] == [robot.next_seq - 1])
        before = _health(session)["costmap"]
        first = robot.next_seq
        burst = [_tick_payloads(robot, seq) for seq in range(first, first + 20)]  # encoded first
        for odom, scan in burst:
            robot.put(Topic.ODOM, odom)
            robot.put(Topic.SCAN, scan)
        answered = []
        while not answered or answered[-1] != first + 19:
            answered.append(costmaps.get(timeout=WAIT_S).seq)
        after = _health(session)["costmap"]
    assert len(answered) < 10, answered
    assert answered == sorted(answered)
    # Every tick not answered was dropped and counted: as stale, or as halves left unpaired.
    dropped = sum(after[k] - before[k] for k in ("dropped_stale", "unpaired"))
    assert dropped >= 20 - len(answered), (answered, after)


def _drain(costmaps: queue.Queue[Costmap], wait_s: float = TICK_S) -> list[int]:
    """The seqs of the costmaps that came back within `wait_s` and since."""
    seqs = []
    with contextlib.suppress(queue.Empty):
        seqs.append(costmaps.get(timeout=wait_s).seq)
        while True:
            seqs.append(costmaps.get_nowait().seq)
    return seqs


def _tick_payloads(robot: FakeRobot, seq: int) -> tuple[bytes, bytes]:
    odom = robot.odometry(seq)
    return encode(odom), encode(_scan(robot.robot_id, seq, odom.stamp))


# --- the shared machinery, without a network ---


def test_latest_slot_keeps_the_newest_item_per_robot_in_arrival_order():
    slot: LatestPerRobot[int] = LatestPerRobot()
    assert slot.put("r1", 1) is False
    assert slot.put("r2", 10) is False
    assert slot.put("r1", 2) is True  # r1's 1 was never taken: stale
    assert [(robot, item) for robot, _, item in slot.take()] == [("r1", 2), ("r2", 10)]
    assert slot.take(timeout_s=0.01) == []


def test_latest_slot_waits_a_window_for_a_fuller_batch_and_wakes_on_close():
    slot: LatestPerRobot[int] = LatestPerRobot()
    slot.put("r1", 1)
    threading.Timer(0.05, slot.put, args=("r2", 2)).start()
    batch = slot.take(max_items=2, window_s=2.0)
    assert [robot for robot, _, _ in batch] == ["r1", "r2"]  # did not wait the whole window
    threading.Timer(0.05, slot.close).start()
    started = time.monotonic()
    assert slot.take(timeout_s=2.0) == []
    assert time.monotonic() - started < 1.0


def test_seq_pairs_match_halves_in_either_order_and_drop_older_incomplete_ones():
    counters = ServiceCounters(("unpaired",))
    pairs: SeqPairs[str, str] = SeqPairs(counters, window=3)
    assert pairs.add_second("r1", 5, "scan5") is None  # the scan came first
    assert pairs.add_first("r1", 4, "odom4") is None
    assert pairs.add_first("r1", 5, "odom5") == ("odom5", "scan5")
    assert counters.events["unpaired"] == 1  # odom4 can no longer be of use
    for seq in range(6, 10):  # only the newest 3 incomplete seqs wait
        pairs.add_first("r1", seq, f"odom{seq}")
    assert counters.events["unpaired"] == 2
    assert pairs.add_second("r1", 6, "scan6") is None  # 6 was the one dropped
    assert pairs.add_second("r1", 9, "scan9") == ("odom9", "scan9")
    assert pairs.add_second("r2", 9, "scan9") is None  # robots never mix


def test_rejection_reasons_are_bounded_whatever_the_sender_names():
    counters = ServiceCounters()
    for i in range(MAX_REJECT_REASONS + 10):
        counters.reject(f"scan:extra_field_{i}")
    rejected = counters.snapshot()["rejected"]
    assert len(rejected) == MAX_REJECT_REASONS + 1
    assert rejected["other"] == 10
