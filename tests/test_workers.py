"""Pipeline workers that share the robots: rendezvous ownership, and on real Zenoh a worker
leaving, every robot served again by the other, with no stale command ever applied."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager

import numpy as np
import pytest
from netutil import loopback_endpoint
from waiting import wait_for

from common import keys
from common.codec import decode, encode
from common.config import AgentZenohSettings, ZenohSettings
from common.messages import Goal, LaserScan, Odometry, VelocityCommand
from common.robot import DEFAULT_ROBOT
from common.transport import open_session, open_session_retrying, run_router
from robot_agent.agent import AgentSettings, RobotAgent
from sacplanner.cli import main as cli_main
from sacplanner.commands.health import pipeline_names
from services.admission import Admission, AdmissionParams
from services.base import host_chunk
from services.costmap.stage import CostmapStage
from services.edge import SERVICE_NAMES, EdgeSettings, make_stages
from services.sharding import WORKER_SERVICE, Membership, balanced_owners, owners
from services.worker import PipelineWorker
from sim.driver import SimWorld

WAIT_S = 8.0
ROBOTS = [f"r{k}" for k in range(1, 7)]
FLEET = [f"robot-{k}" for k in range(1000)]


# -- rendezvous ownership ------------------------------------------------------------------


def test_every_robot_has_exactly_one_owner_among_the_live_workers():
    workers = ["a", "b", "c", "d"]
    share = {w: 0 for w in workers}
    for robot in FLEET:
        (owner,) = owners(robot, workers)
        share[owner] += 1
        assert [m.owns(robot) for m in map(_member(workers), workers)].count(True) == 1
    assert all(150 <= n <= 350 for n in share.values()), share  # about 250 each


def test_a_worker_leaving_moves_only_its_own_robots():
    before = {r: owners(r, ["a", "b", "c", "d"])[0] for r in FLEET}
    after = {r: owners(r, ["a", "b", "d"])[0] for r in FLEET}
    moved = {r for r in FLEET if before[r] != after[r]}
    assert moved == {r for r in FLEET if before[r] == "c"}


def test_a_worker_joining_takes_about_a_fifth_of_four_workers_robots():
    before = {r: owners(r, ["a", "b", "c", "d"])[0] for r in FLEET}
    after = {r: owners(r, ["a", "b", "c", "d", "e"])[0] for r in FLEET}
    moved = [r for r in FLEET if before[r] != after[r]]
    assert all(after[r] == "e" for r in moved)
    assert 0.15 <= len(moved) / len(FLEET) <= 0.25


def test_replicas_are_the_highest_distinct_workers_and_the_first_is_the_owner():
    for robot in FLEET[:100]:
        two = owners(robot, ["a", "b", "c"], count=2)
        assert len(set(two)) == 2 and two[0] == owners(robot, ["a", "b", "c"])[0]
    with pytest.raises(ValueError, match="replicas"):
        Membership("a", replicas=0)


def test_balanced_every_robot_has_its_owners_and_no_worker_more_than_its_share():
    robots = FLEET[:70]
    for workers in (["a", "b"], ["a", "b", "c"], ["a", "b", "c", "d"]):
        for count in (1, 2):
            assigned = balanced_owners(robots, workers, count)
            assert all(len(set(o)) == len(o) == count for o in assigned.values())
            load = Counter(w for o in assigned.values() for w in o)
            fair = len(robots) * count / len(workers)
            # One robot each: the fair share rounded up; a second each: within 10% of it.
            assert max(load.values()) <= (math.ceil(fair) if count == 1 else 1.1 * fair), load
    # Where plain rendezvous splits these 70 robots 29 / 41, balanced splits them 35 / 35.
    plain = Counter(owners(r, ["a", "b"])[0] for r in robots)
    assert sorted(plain.values()) == [29, 41]
    assert sorted(Counter(balanced_owners(robots, ["a", "b"])[r][0] for r in robots).values()) == [
        35,
        35,
    ]


def test_balanced_a_worker_leaving_moves_its_robots_and_hardly_any_other():
    for workers in (["a", "b", "c"], ["a", "b", "c", "d"]):
        before = balanced_owners(FLEET, workers)
        after = balanced_owners(FLEET, [w for w in workers if w != "c"])
        moved = {r for r in FLEET if before[r] != after[r]}
        orphans = {r for r in FLEET if before[r] == ["c"]}
        assert orphans <= moved and len(moved - orphans) <= 0.01 * len(FLEET)


def test_balanced_a_robot_arriving_or_leaving_moves_at_most_one_other_of_two_workers():
    previous = balanced_owners([], ["a", "b"])
    for k in range(1, 120):
        now = balanced_owners(FLEET[:k], ["a", "b"])
        # The assignment is a function of the robots: leaving undoes what arriving did.
        assert sum(previous[r] != now[r] for r in previous) <= 1
        previous = now


def test_a_balanced_membership_follows_the_robots_and_says_when_others_may_move():
    members = [Membership(me) for me in ("a", "b")]
    for m in members:
        m.join("a")
        m.join("b")
        assert all(m.robot_arrived(r) for r in FLEET[:70])
        assert not m.robot_arrived(FLEET[0])  # already known
    mine = [[r for r in FLEET[:70] if m.owns(r)] for m in members]
    assert sorted(map(len, mine)) == [35, 35] and not set(mine[0]) & set(mine[1])
    assert members[0].forget(FLEET[0]) and not members[0].forget(FLEET[0])
    plain = Membership("a", balanced=False)
    assert not plain.robot_arrived(FLEET[0]) and not plain.forget(FLEET[0])
    assert plain.owns(FLEET[0])  # alone: all its own


def _member(workers):
    def make(me: str) -> Membership:
        m = Membership(me)
        for w in workers:
            m.join(w)
        return m

    return make


def test_membership_follows_the_workers_tokens_on_zenoh():
    endpoint = loopback_endpoint()
    listen = ZenohSettings(listen=[endpoint])
    dial = ZenohSettings(listen=[], connect=[endpoint])
    with open_session(listen) as edge, open_session(dial) as other:
        membership = Membership("w1")
        subscriber = membership.watch(edge)
        token = other.liveliness().declare_token(keys.service_alive_key(WORKER_SERVICE, "w2"))
        assert wait_for(lambda: membership.workers == {"w1", "w2"}, WAIT_S)
        token.undeclare()
        assert wait_for(lambda: membership.workers == {"w1"}, WAIT_S)
        membership.leave("w1")  # a worker never leaves its own view
        assert membership.workers == {"w1"}
        subscriber.undeclare()


# -- two workers on real Zenoh -------------------------------------------------------------


@contextmanager
def _router(endpoint: str) -> Iterator[None]:
    stop, ready = threading.Event(), threading.Event()
    thread = threading.Thread(
        target=run_router, args=(ZenohSettings(listen=[endpoint]), stop, ready), daemon=True
    )
    thread.start()
    assert ready.wait(WAIT_S), "router did not come up"
    try:
        yield
    finally:
        stop.set()
        thread.join(WAIT_S)


@contextmanager
def _worker(
    router: str, name: str, admission: AdmissionParams | None = None, replicas: int = 1
) -> Iterator[PipelineWorker]:
    settings = EdgeSettings(
        zenoh=ZenohSettings(mode="client", listen=[], connect=[router]),
        instance=name,
        planner="sp",
        extra_planners=[],
        admission=admission or AdmissionParams(),
    )
    stages = make_stages(settings, SERVICE_NAMES)
    with open_session(settings.zenoh) as session:
        worker = PipelineWorker(
            session,
            stages["costmap"],
            stages["waypoint"],
            stages["inference"],
            settings,
            replicas,
        ).start()
        try:
            yield worker
        finally:
            worker.close()


def _owned(worker: PipelineWorker) -> set[str]:
    return set(worker.health()["owned"])


def _answers(agents: list[RobotAgent]) -> dict[str, int]:
    return {a.robot_id: a.metrics.accepted for a in agents}


@pytest.mark.timeout(120)
def test_a_leaving_workers_robots_are_served_again_by_the_other_and_none_moves_on_a_stale_command():
    endpoint = loopback_endpoint()
    with ExitStack() as stack:
        stack.enter_context(_router(endpoint))
        first = stack.enter_context(_worker(endpoint, "wa"))
        second_cm = _worker(endpoint, "wb")
        second = second_cm.__enter__()
        assert wait_for(lambda: first.membership.workers == {"wa", "wb"}, WAIT_S)
        world = stack.enter_context(SimWorld.from_scenario("open", robot_ids=ROBOTS))
        settings = AgentSettings(
            zenoh=AgentZenohSettings(mode="client", connect=[endpoint]), connect_timeout_s=WAIT_S
        )
        agents = [stack.enter_context(RobotAgent(r, world.robot(r), settings)) for r in ROBOTS]

        # Each robot is served by exactly one of the two, and both serve some.
        assert wait_for(lambda: (_owned(first) | _owned(second)) == set(ROBOTS), 20.0)
        assert not _owned(first) & _owned(second)
        assert _owned(first) and _owned(second)
        moving = _owned(second)

        second_cm.__exit__(None, None, None)  # its token goes: the first takes its robots
        left_at = time.monotonic()
        counts = _answers(agents)
        assert wait_for(lambda: all(_answers(agents)[r] > counts[r] for r in ROBOTS), 5.0)
        served_again_s = time.monotonic() - left_at
        assert wait_for(lambda: _owned(first) == set(ROBOTS), WAIT_S)
        assert served_again_s < 3.0, served_again_s  # about one tick: the token goes at once

        # Back again: its share moves back to it, and only its share.
        back = stack.enter_context(_worker(endpoint, "wb"))
        assert wait_for(
            lambda: _owned(back) == moving and _owned(first) == set(ROBOTS) - moving, 20.0
        )
        assert first.counters.snapshot()["moved_away"] >= len(moving)
        counts = _answers(agents)
        assert wait_for(lambda: all(_answers(agents)[r] > counts[r] + 3 for r in ROBOTS), 10.0)

        # Every command older than max_command_age was dropped, none applied.
        for agent in agents:
            ages = list(agent.metrics.latencies)  # of every answer to this robot's scans
            late = sum(age > settings.max_command_age for age in ages)
            assert late <= agent.metrics.dropped["stale"]
            assert agent.metrics.accepted <= len(ages) - late
        assert all(world.robot(r).collision is None for r in ROBOTS)


# -- serve --workers: processes, killed and started again -----------------------------------


def _worker_health(session) -> dict[str, dict]:
    replies = session.get(keys.service_health_wildcard(WORKER_SERVICE), timeout=2.0)
    found = {}
    for reply in replies:
        if reply.ok is not None:
            health = json.loads(reply.ok.payload.to_bytes())
            found[health["instance"]] = health
    return found


@pytest.mark.timeout(150)
def test_a_killed_worker_process_is_replaced_and_its_robots_served_meanwhile(tmp_path):
    endpoint = loopback_endpoint()
    command = [sys.executable, "-m", "sacplanner.cli", "serve", "--workers", "2"]
    command += ["--listen", endpoint, "--planner", "sp", "--instance", "edge"]
    log = (tmp_path / "serve.log").open("w")
    serve = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT)
    try:
        with ExitStack() as stack:
            dial = ZenohSettings(listen=[], connect=[endpoint])
            probe = stack.enter_context(_session_retrying(dial))
            assert wait_for(lambda: set(_worker_health(probe)) == {"edge-w0", "edge-w1"}, 60.0)
            assert cli_main(["health", "--connect", endpoint, "--timeout", "10"]) == 0
            world = stack.enter_context(SimWorld.from_scenario("open", robot_ids=ROBOTS))
            settings = AgentSettings(
                zenoh=AgentZenohSettings(connect=[endpoint]), connect_timeout_s=WAIT_S
            )
            agents = [stack.enter_context(RobotAgent(r, world.robot(r), settings)) for r in ROBOTS]
            owned = lambda: {i: set(h["owned"]) for i, h in _worker_health(probe).items()}  # noqa: E731
            assert wait_for(lambda: set().union(*owned().values()) == set(ROBOTS), 20.0)
            health = _worker_health(probe)
            victim = health["edge-w1"]
            # Each worker on a core of its own where serve has two (EdgeSettings.pin_workers).
            cores = sorted(os.sched_getaffinity(0))
            pinned = {i: sorted(os.sched_getaffinity(h["pid"])) for i, h in health.items()}
            if len(cores) == 2:
                assert pinned == {"edge-w0": [cores[0]], "edge-w1": [cores[1]]}
            else:
                assert pinned == {"edge-w0": cores, "edge-w1": cores}

            os.kill(victim["pid"], signal.SIGKILL)
            killed_at = time.monotonic()
            counts = _answers(agents)
            assert wait_for(lambda: all(_answers(agents)[r] > counts[r] for r in ROBOTS), 5.0)
            assert time.monotonic() - killed_at < 3.0

            # The supervisor starts it again (a new process) and its share moves back.
            def restarted() -> bool:
                health = _worker_health(probe)
                return "edge-w1" in health and health["edge-w1"]["pid"] != victim["pid"]

            assert wait_for(restarted, 60.0)
            assert os.sched_getaffinity(_worker_health(probe)["edge-w1"]["pid"]) == set(
                pinned["edge-w1"]
            )
            assert wait_for(lambda: owned().get("edge-w1") == set(victim["owned"]), 20.0)
            # No answer older than max_command_age was applied: each was dropped, as stale or,
            # the second answer to a seq while a robot moved between workers, as a duplicate.
            for agent in agents:
                ages = list(agent.metrics.latencies)
                late = sum(age > settings.max_command_age for age in ages)
                assert late <= sum(agent.metrics.dropped.values())
                assert agent.metrics.accepted <= len(ages) - late
    finally:
        serve.send_signal(signal.SIGTERM)
        assert serve.wait(20.0) == 0, (tmp_path / "serve.log").read_text()[-3000:]


@contextmanager
def _session_retrying(settings: ZenohSettings):
    with open_session_retrying(settings, timeout_s=60.0) as session:
        yield session


# -- admission -----------------------------------------------------------------------------


def test_admission_is_first_come_first_served_up_to_a_fixed_capacity():
    admission = Admission(AdmissionParams(max_robots=2))
    assert admission.admit("a") and admission.admit("b") and not admission.admit("c")
    assert admission.admit("a")  # admitted before: still served
    admission.release("a")
    assert admission.admit("c") and admission.admitted == ["b", "c"]
    # Asking whether a robot would be admitted takes no slot.
    assert admission.would_admit("b") and not admission.would_admit("d")
    admission.release("b")
    assert admission.would_admit("d") and admission.admitted == ["c"]


def _record_batches(
    admission: Admission, cost_s: float, seconds: float, start: float, per_second: int = 100
) -> tuple[list[str], float]:
    """Batches of one tick costing `cost_s` each, `per_second` of them for `seconds` from
    `start` (on the admission's clock); the robots they released and the time they end."""
    released: list[str] = []
    count = round(seconds * per_second)
    for k in range(1, count + 1):
        released += admission.record_cost(cost_s, 1, now=start + k / per_second)
    return released, start + count / per_second


def test_admission_capacity_follows_the_measured_cost_and_sheds_the_last_admitted():
    admission = Admission(AdmissionParams(utilisation=0.8, tick_period_s=0.2))
    robots = [f"r{k}" for k in range(20)]
    assert all(admission.admit(r) for r in robots)  # no cost measured yet: all welcome
    assert admission.record_cost(0.010 * 4, 4, now=0.0) == robots[16:]  # 0.16 s / 10 ms
    assert admission.capacity == 16 and not admission.admit("late")
    _record_batches(admission, 0.005, seconds=6.0, start=0.0)  # 5 ms a tick: room for 32
    assert admission.capacity in (31, 32) and admission.admit("late")  # the average, from above


def test_admission_counts_ticks_at_the_batches_they_came_in():
    # The cost is the batches' time per tick: batches of 4 ticks at 8 ms (a forward pass
    # shared by 4) cost 2 ms a tick, so one core's 0.16 s of a period holds 80 robots.
    admission = Admission(AdmissionParams(utilisation=0.8, tick_period_s=0.2))
    for k in range(50):
        admission.record_cost(0.008, 4, now=k * 0.01)
    assert admission.cost_s == pytest.approx(0.002) and admission.capacity == 80


def test_a_cost_that_wavers_around_the_capacity_does_not_release_robots():
    admission = Admission(AdmissionParams(utilisation=0.8, tick_period_s=0.2))
    robots = [f"r{k}" for k in range(40)]
    admission.record_cost(0.004, 1, now=0.0)  # capacity 40
    assert all(admission.admit(r) for r in robots)
    # 2.5% dearer: capacity 39, one robot "too many", within the release margin: kept, but
    # nobody new is admitted.
    kept, now = _record_batches(admission, 0.0041, seconds=40.0, start=0.0)
    assert kept == [] and admission.capacity == 39 and not admission.admit("new")
    assert admission.admitted == robots
    # Twice as dear for good: capacity 20; as the cost climbs, the robots admitted last go
    # first.
    released, _ = _record_batches(admission, 0.008, seconds=40.0, start=now)
    assert admission.capacity == 20 and admission.admitted == robots[:20]
    assert sorted(released) == sorted(robots[20:]) and set(released[:2]) == set(robots[-2:])


def test_a_burst_of_dear_batches_shorter_than_the_memory_releases_nobody():
    # A planner burst or a collection makes a fifth of a second's batches three times as
    # dear: the capacity is the last seconds' cost, so the robots stay; a rise that lasts
    # several memories does release them.
    params = AdmissionParams(utilisation=0.8, tick_period_s=0.2, cost_memory_s=5.0)
    admission = Admission(params)
    _, now = _record_batches(admission, 0.004, seconds=30.0, start=0.0, per_second=200)
    robots = [f"r{k}" for k in range(36)]
    assert admission.capacity == 40 and all(admission.admit(r) for r in robots)
    released, now = _record_batches(admission, 0.012, seconds=0.2, start=now, per_second=200)
    assert released == [] and admission.capacity >= 36 and admission.admitted == robots
    released, _ = _record_batches(admission, 0.008, seconds=30.0, start=now, per_second=200)
    assert admission.capacity == 20 and sorted(released) == sorted(robots[20:])


@pytest.mark.timeout(120)
def test_a_full_worker_refuses_the_robots_beyond_its_capacity_and_keeps_the_others_fresh():
    endpoint = loopback_endpoint()
    with ExitStack() as stack:
        stack.enter_context(_router(endpoint))
        worker = stack.enter_context(_worker(endpoint, "wa", AdmissionParams(max_robots=3)))
        world = stack.enter_context(SimWorld.from_scenario("open", robot_ids=ROBOTS))
        settings = AgentSettings(
            zenoh=AgentZenohSettings(mode="client", connect=[endpoint]), connect_timeout_s=WAIT_S
        )
        agents = {r: stack.enter_context(RobotAgent(r, world.robot(r), settings)) for r in ROBOTS}

        served = lambda: {r for r, a in agents.items() if a.metrics.accepted > 5}  # noqa: E731
        refused = lambda: {r for r, a in agents.items() if a.state == "edge_full"}  # noqa: E731
        assert wait_for(lambda: len(served()) == 3 and len(refused()) == 3, 20.0)
        assert served() == set(worker.admission.admitted)
        starts = {r: world.robot(r).pose for r in refused()}
        before = {r: agents[r].metrics.summary() for r in refused()}
        time.sleep(2.0)  # two retry periods: one refusal each, the ticks between held back
        for r in refused():
            now = agents[r].metrics.summary()
            assert agents[r].state == "edge_full" and now["accepted"] == 0
            assert 1 <= now["refusals"] - before[r]["refusals"] <= 3
            # 5 Hz ticks: about one sent a second, to ask again; the others not sent at all.
            assert now["scans_sent"] - before[r]["scans_sent"] <= 4
            assert now["scans_held"] - before[r]["scans_held"] >= 5
            assert world.robot(r).pose == starts[r]
        for r in served():  # fresh answers; any late one (a loaded machine) dropped, not applied
            ages = list(agents[r].metrics.latencies)
            late = sum(age > settings.max_command_age for age in ages)
            assert late <= agents[r].metrics.dropped["stale"] and late <= 0.2 * len(ages)

        # A served robot leaves: one refused robot takes its slot at its next ticks.
        leaving = sorted(served())[0]
        waiting = refused()
        agents[leaving].stop()
        assert wait_for(lambda: len(served() & waiting) == 1, 10.0)
        assert worker.counters.snapshot()["refused"] > 0


@pytest.mark.timeout(120)
def test_a_robot_refused_by_one_of_its_replicas_keeps_sending_to_the_other():
    # Two replicas per robot: worker "wa" takes one robot, "wb" any number. The robot that
    # "wa" refuses is still answered by "wb": its agent must not hold its scans back.
    endpoint = loopback_endpoint()
    robots = ROBOTS[:2]
    with ExitStack() as stack:
        stack.enter_context(_router(endpoint))
        full = stack.enter_context(_worker(endpoint, "wa", AdmissionParams(max_robots=1), 2))
        stack.enter_context(_worker(endpoint, "wb", None, 2))
        world = stack.enter_context(SimWorld.from_scenario("open", robot_ids=robots))
        settings = AgentSettings(
            zenoh=AgentZenohSettings(mode="client", connect=[endpoint]), connect_timeout_s=WAIT_S
        )
        agents = {r: stack.enter_context(RobotAgent(r, world.robot(r), settings)) for r in robots}
        assert wait_for(lambda: len(full.admission.admitted) == 1, 20.0)
        (refused,) = set(robots) - set(full.admission.admitted)
        metrics = agents[refused].metrics
        assert wait_for(lambda: metrics.refusals >= 1 and metrics.accepted > 5, 20.0)
        before = metrics.summary()
        time.sleep(2.0)
        now = metrics.summary()
        assert now["refusals"] > before["refusals"]  # "wa" still refuses it, once a second
        assert now["scans_held"] == before["scans_held"]
        assert now["accepted"] - before["accepted"] >= 5  # and "wb" answers its every tick


def test_the_edges_health_asks_for_its_workers_or_else_the_three_services():
    workers = {"worker/edge-w0": {}, "worker/edge-w1": {}}
    assert pipeline_names(workers) == ["worker"]
    assert pipeline_names({"costmap/a": {}}) == ["costmap", "inference", "waypoint"]
    assert pipeline_names({}) == ["costmap", "inference", "waypoint"]


def test_a_robot_that_moves_to_another_worker_frees_its_admission_slot_here():
    endpoint = loopback_endpoint()
    with _router(endpoint), _worker(endpoint, "wa", AdmissionParams(max_robots=1)) as worker:
        robot = next(r for r in FLEET if owners(r, ["wa", "wb"])[0] == "wb")
        assert worker.admission.admit(robot)  # admitted while it was this worker's alone
        worker.membership.join("wb")  # the robot's highest-weight worker arrives
        assert worker.admission.admitted == []
        assert worker.admission.admit("another")


def test_serve_with_workers_refuses_a_missing_policy_before_starting_any(tmp_path, capsys):
    missing = tmp_path / "missing.pt"
    argv = ["serve", "--workers", "2", "--policy", str(missing), "--listen", loopback_endpoint()]
    assert cli_main(argv) == 2
    assert f"SAC policy checkpoint not found: {missing}" in capsys.readouterr().err


# -- batching under load -------------------------------------------------------------------


def _open_space_scan(robot_id: str) -> LaserScan:
    lidar = DEFAULT_ROBOT.lidar
    return lidar.to_laserscan(robot_id, 1, time.time(), np.full(lidar.beams, np.inf, np.float32))


def _standing_odometry(robot_id: str) -> Odometry:
    return Odometry(robot_id=robot_id, seq=1, stamp=time.time(), x=0, y=0, yaw=0, v=0, w=0)


class _CostmapWithArrivals(CostmapStage):
    """The real costmap stage; while it prepares the first tick, `arrive` runs (the other
    robots' ticks reaching the worker meanwhile, as under load)."""

    def __init__(self, arrive, **kwargs) -> None:
        super().__init__(**kwargs)
        self.arrive = arrive

    def update(self, scan, odom):
        arrive, self.arrive = self.arrive, None
        if arrive is not None:
            arrive()
        return super().update(scan, odom)


@pytest.mark.parametrize(("budget_ms", "batches"), [(10_000.0, 1), (0.0, 2)])
def test_ticks_arriving_while_a_batch_is_prepared_share_its_forward_pass(budget_ms, batches):
    robots = ["b1", "b2", "b3"]
    endpoint = loopback_endpoint()
    settings = EdgeSettings(
        zenoh=ZenohSettings(mode="client", listen=[], connect=[endpoint]),
        instance="wg",
        planner="sp",
        extra_planners=[],
        gather_budget_ms=budget_ms,
        # A fixed capacity: the cost measured of a batch that waited for arrivals would
        # otherwise shed the late robots.
        admission=AdmissionParams(max_robots=10),
    )
    scan, odom = _open_space_scan, _standing_odometry
    with ExitStack() as stack:
        stack.enter_context(_router(endpoint))
        robot = stack.enter_context(open_session_retrying(settings.zenoh, timeout_s=WAIT_S))
        put = lambda rid, topic, message: robot.put(keys.robot_key(rid, topic), encode(message))  # noqa: E731
        commands: list[str] = []
        for rid in robots:
            stack.callback(robot.liveliness().declare_token(keys.robot_alive_key(rid)).undeclare)
            robot.declare_subscriber(
                keys.robot_key(rid, keys.Topic.CMD_VEL),
                lambda sample: commands.append(decode(sample.payload, VelocityCommand).robot_id),
            )
        worker: PipelineWorker

        def the_others_arrive() -> None:
            for rid in robots[1:]:
                put(rid, keys.Topic.ODOM, odom(rid))
                put(rid, keys.Topic.SCAN, scan(rid))
            assert wait_for(lambda: len(worker._ticks) == 2, WAIT_S)

        stages = make_stages(settings, SERVICE_NAMES)
        costmap = _CostmapWithArrivals(the_others_arrive, params=settings.costmap)
        session = stack.enter_context(open_session(settings.zenoh))
        worker = PipelineWorker(session, costmap, stages["waypoint"], stages["inference"], settings)
        stack.callback(worker.start().close)
        for rid in robots:
            goal = Goal(robot_id=rid, stamp=time.time(), x=2.0, y=0.0, goal_id=1)
            assert wait_for(
                lambda g=goal: (
                    put(g.robot_id, keys.Topic.GOAL, g)
                    or (worker.is_alive(g.robot_id) and g.robot_id in worker._goals)
                ),
                WAIT_S,
            )
        put(robots[0], keys.Topic.ODOM, odom(robots[0]))
        put(robots[0], keys.Topic.SCAN, scan(robots[0]))
        assert wait_for(lambda: len(commands) == 3, WAIT_S), worker.counters.snapshot()
        assert sorted(commands) == robots
        assert worker.counters.snapshot()["batches"] == batches, worker.counters.snapshot()


def test_a_worker_decodes_the_ticks_of_its_own_robots_only():
    """Every worker hears every robot: a malformed scan of another worker's robot is not
    even decoded here (not rejected here: its owner rejects it), one of its own is."""
    endpoint = loopback_endpoint()
    with _router(endpoint), _worker(endpoint, "wa") as worker:
        worker.membership.join("wb")
        mine = next(r for r in FLEET if owners(r, ["wa", "wb"])[0] == "wa")
        theirs = next(r for r in FLEET if owners(r, ["wa", "wb"])[0] == "wb")
        settings = ZenohSettings(mode="client", listen=[], connect=[endpoint])
        with open_session_retrying(settings, timeout_s=WAIT_S) as robot:
            tokens = [
                robot.liveliness().declare_token(keys.robot_alive_key(r)) for r in (mine, theirs)
            ]
            assert wait_for(lambda: worker.is_alive(mine) and worker.is_alive(theirs), WAIT_S)
            rejected = lambda: sum(worker.counters.snapshot()["rejected"].values())  # noqa: E731
            for rid in (mine, theirs):  # admits `mine` (the worker decides at the odometry)
                robot.put(keys.robot_key(rid, keys.Topic.ODOM), encode(_standing_odometry(rid)))
            robot.put(keys.robot_key(theirs, keys.Topic.SCAN), b"\xc1 not msgpack")
            robot.put(keys.robot_key(mine, keys.Topic.SCAN), b"\xc1 not msgpack")
            assert wait_for(lambda: rejected() == 1, WAIT_S)
            time.sleep(0.3)  # the other robot's scan, sent first, has long arrived
            assert rejected() == 1
            for token in tokens:
                token.undeclare()


def test_a_replicas_healthcheck_counts_its_own_hosts_workers_only(capsys):
    """Replicas of the edge share a mesh: `health --this-host` passes on this host's
    workers (default names <host>-<pid>...), not on another replica's."""
    endpoint = loopback_endpoint()
    ask = ["health", "--service", "worker", "--this-host", "--connect", endpoint]
    with _router(endpoint), _worker(endpoint, "another-host-123-w0"):
        assert cli_main([*ask, "--timeout", "2"]) == 1
        assert cli_main(["health", "--service", "worker", "--connect", endpoint]) == 0
        with _worker(endpoint, f"{host_chunk()}-{os.getpid()}-w0"):
            assert cli_main([*ask, "--timeout", "10"]) == 0
    out = capsys.readouterr()
    assert "worker: no answer" in out.err
