"""The whole system on real Zenoh over loopback: a router, the edge services (the
inference service apart, so it can be killed), simulated robots with their agents."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager

import pytest
from netutil import loopback_endpoint
from waiting import wait_for

from common import keys
from common.codec import decode, encode
from common.config import AgentZenohSettings, ZenohSettings
from common.messages import Status, VelocityCommand, Waypoint
from common.transport import open_session_retrying, run_router
from robot_agent.agent import AgentSettings, RobotAgent
from services.edge import EdgeSettings, run_edge
from sim.driver import SimWorld

WAIT_S = 8.0
# How late the threads of this test, the agent and the simulator may wake on a loaded 2-core
# machine running three test workers (make test). A stop bound here only has to tell the
# watchdog's stop from none; its exact timing is asserted on an injected clock in
# test_watchdog.py. Stop times are read from the robot's own record, not when a test looked.
SCHEDULING_SLACK = 0.5


@contextmanager
def _thread(target, *args) -> Iterator[None]:
    stop, ready = threading.Event(), threading.Event()
    t = threading.Thread(target=target, args=(*args, stop, ready), daemon=True)
    t.start()
    try:
        assert ready.wait(WAIT_S), f"{target.__name__} did not come up"
        yield
    finally:
        stop.set()
        t.join(WAIT_S)


def _edge(router: str, only: list[str]):
    settings = EdgeSettings(
        zenoh=ZenohSettings(mode="client", listen=[], connect=[router]),
        instance="-".join(only),
        planner="sp",
        extra_planners=[],
    )
    return _thread(run_edge, settings, only)


@pytest.fixture
def router() -> Iterator[str]:
    endpoint = loopback_endpoint()
    with _thread(run_router, ZenohSettings(listen=[endpoint])):
        yield endpoint


def _agent_settings(router: str) -> AgentSettings:
    return AgentSettings(
        zenoh=AgentZenohSettings(mode="client", connect=[router]), connect_timeout_s=WAIT_S
    )


def _distance_to_goal(robot) -> float:
    x, y, _ = robot.pose
    g = robot.goal()
    return math.hypot(g.x - x, g.y - y)


@pytest.mark.timeout(150)
def test_a_robot_reaches_its_goal_in_c1_through_the_three_services(router):
    with ExitStack() as stack:
        stack.enter_context(_edge(router, ["costmap", "waypoint"]))
        stack.enter_context(_edge(router, ["inference"]))
        sim = stack.enter_context(SimWorld.from_scenario("c1", robots=1))
        robot = sim.robot("r1")
        agent = stack.enter_context(RobotAgent("r1", robot, _agent_settings(router)))
        assert wait_for(lambda: agent.state == "goal_reached", 110, 0.2), (
            f"state {agent.state}, {_distance_to_goal(robot):.2f} m from the goal"
        )
        assert robot.collision is None
        assert agent.metrics.accepted > 50


@pytest.mark.timeout(150)
def test_killing_inference_stops_the_robot_and_restarting_it_resumes_to_the_goal(router):
    statuses: list[Status] = []
    with ExitStack() as stack:
        stack.enter_context(_edge(router, ["costmap", "waypoint"]))
        sim = stack.enter_context(SimWorld.from_scenario("open", robots=1))
        robot = sim.robot("r1")
        settings = _agent_settings(router)
        agent = stack.enter_context(RobotAgent("r1", robot, settings))
        watcher = stack.enter_context(
            open_session_retrying(
                ZenohSettings(mode="client", listen=[], connect=[router]), timeout_s=WAIT_S
            )
        )
        watcher.declare_subscriber(
            keys.robot_key("r1", keys.Topic.STATUS),
            lambda s: statuses.append(decode(s.payload, Status)),
        )
        with _edge(router, ["inference"]):
            assert wait_for(lambda: robot.velocity[0] > 0.2, 30), "never drove"
            start_x = robot.pose[0]
        killed = time.monotonic()  # the service has closed: its token is gone
        v0 = 0.5  # the fastest the robot can go: the longest braking
        bound = settings.command_timeout + 1.0 / settings.rate_hz + v0 / settings.robot.limits.dec_v
        assert wait_for(lambda: robot.velocity == (0.0, 0.0), bound + SCHEDULING_SLACK)
        rest = next(p.t for p in robot.trajectory() if p.t >= killed and p.v == 0.0 and p.w == 0.0)
        assert rest - killed <= bound + SCHEDULING_SLACK
        assert wait_for(lambda: any(s.state.startswith("stopped") for s in statuses[-3:]), 2.0)
        stopped_x = robot.pose[0]
        time.sleep(1.0)
        assert robot.pose[0] == pytest.approx(stopped_x, abs=1e-6)  # and it stays stopped
        with _edge(router, ["inference"]):
            assert wait_for(lambda: agent.state == "goal_reached", 60, 0.2), agent.state
        assert robot.pose[0] > start_x + 3.0 and robot.collision is None


@pytest.mark.timeout(60)
def test_the_shield_stops_the_robot_before_a_wall_the_edge_ignores(router):
    """An edge that always says full speed ahead, towards the open room's far wall."""
    with ExitStack() as stack:
        sim = stack.enter_context(SimWorld.from_scenario("open", robots=1))
        robot = sim.robot("r1")
        session = stack.enter_context(
            open_session_retrying(
                ZenohSettings(mode="client", listen=[], connect=[router]), timeout_s=WAIT_S
            )
        )
        token = session.liveliness().declare_token(keys.service_alive_key("inference", "blind"))
        from common.messages import LaserScan

        def reckless(sample) -> None:
            scan = decode(sample.payload, LaserScan)
            cmd = VelocityCommand(**scan.derived_header(), v=0.5, w=0.0, planner="blind")
            session.put(keys.robot_key(scan.robot_id, keys.Topic.CMD_VEL), encode(cmd))

        session.declare_subscriber(keys.robot_wildcard(keys.Topic.SCAN), reckless)
        agent = stack.enter_context(RobotAgent("r1", robot, _agent_settings(router)))
        assert wait_for(lambda: robot.velocity[0] > 0.3, 20), "never drove"
        assert wait_for(lambda: robot.velocity == (0.0, 0.0) and agent.state == "shield_stop", 40)
        time.sleep(1.0)
        assert robot.collision is None
        assert robot.velocity == (0.0, 0.0)
        del token


@pytest.mark.timeout(90)
def test_one_robots_new_goal_does_not_change_the_others_plan(router):
    waypoints: dict[str, list[Waypoint]] = {"r1": [], "r2": []}
    with ExitStack() as stack:
        stack.enter_context(_edge(router, ["costmap", "waypoint"]))
        stack.enter_context(_edge(router, ["inference"]))
        sim = stack.enter_context(SimWorld.from_scenario("open", robots=2))
        watcher = stack.enter_context(
            open_session_retrying(
                ZenohSettings(mode="client", listen=[], connect=[router]), timeout_s=WAIT_S
            )
        )
        for rid in waypoints:
            watcher.declare_subscriber(
                keys.robot_key(rid, keys.Topic.WAYPOINT),
                lambda s, rid=rid: waypoints[rid].append(decode(s.payload, Waypoint)),
            )
        agents = [
            stack.enter_context(RobotAgent(r, sim.robot(r), _agent_settings(router)))
            for r in ("r1", "r2")
        ]
        assert wait_for(lambda: all(len(w) > 5 for w in waypoints.values()), 20)
        r1_goal = (waypoints["r1"][-1].goal_x, waypoints["r1"][-1].goal_y)
        r2_first = waypoints["r2"][-1].goal_id
        from common.messages import Goal

        new = Goal(
            robot_id="r2", stamp=time.monotonic(), x=6.0, y=6.0, yaw=0.0, goal_id=r2_first + 1000
        )
        for _ in range(3):  # the agent re-sends its own goal at 1 Hz: ours is newer
            watcher.put(keys.robot_key("r2", keys.Topic.GOAL), encode(new))
            time.sleep(0.1)
        assert wait_for(lambda: any(w.goal_id == new.goal_id for w in waypoints["r2"]), 5)
        n = len(waypoints["r1"])
        assert wait_for(lambda: len(waypoints["r1"]) >= n + 5, WAIT_S)  # a second of r1's ticks
        later = waypoints["r1"][n:]
        assert later and all((w.goal_x, w.goal_y) == r1_goal for w in later)
        assert all(w.robot_id == "r1" for w in waypoints["r1"])
        del agents


SUBSCRIBED = {
    "costmap": ["odom", "scan"],
    "waypoint": ["goal", "cancel", "costmap", "odom"],
    "inference": ["costmap", "waypoint", "planner"],
}


def _health(session, service: str, instance: str) -> dict:
    import json

    replies = session.get(keys.service_health_key(service, instance), timeout=3.0)
    for reply in replies:
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())
    raise AssertionError(f"no health answer from {service}/{instance}")


@pytest.mark.timeout(90)
def test_a_malformed_payload_on_every_subscribed_key_is_counted_and_others_are_served(router):
    with ExitStack() as stack:
        stack.enter_context(_edge(router, ["costmap", "waypoint"]))
        stack.enter_context(_edge(router, ["inference"]))
        sim = stack.enter_context(SimWorld.from_scenario("open", robots=1))
        agent = stack.enter_context(RobotAgent("r1", sim.robot("r1"), _agent_settings(router)))
        bad = stack.enter_context(
            open_session_retrying(
                ZenohSettings(mode="client", listen=[], connect=[router]), timeout_s=WAIT_S
            )
        )
        token = bad.liveliness().declare_token(keys.robot_alive_key("r9"))
        assert wait_for(lambda: agent.metrics.accepted > 5, 20), "r1 is not being served"
        topics = sorted({t for ts in SUBSCRIBED.values() for t in ts})
        before = agent.metrics.accepted
        instances = {
            "costmap": "costmap-waypoint",
            "waypoint": "costmap-waypoint",
            "inference": "inference",
        }

        def all_counted() -> bool:
            # Sent again at each look: whenever the services have seen r9's token and the
            # router its session's declarations, the next round reaches every subscriber.
            for topic in topics:
                bad.put(keys.robot_key("r9", keys.Topic(topic)), b"\xc1 not msgpack")
            for service, subscribed in SUBSCRIBED.items():
                rejected = _health(bad, service, instances[service])["rejected"]
                if not all(any(k.startswith(f"{t}:") for k in rejected) for t in subscribed):
                    return False
            return True

        assert wait_for(all_counted, 10, 0.3)
        assert wait_for(lambda: agent.metrics.accepted > before + 10, 10), "r1 stopped being served"
        for service in SUBSCRIBED:
            assert _health(bad, service, instances[service])["serving"] is True
        del token


@pytest.mark.timeout(120)
def test_demo_runs_the_edge_and_a_fleet_as_processes_and_reports_each_robot(tmp_path):
    """The default scene (robots crossing in one room), with its dashboard up meanwhile."""
    import json
    import subprocess
    import sys
    import urllib.request

    from netutil import free_tcp_port

    out = tmp_path / "demo"
    demo = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "sacplanner.cli",
            "demo",
            "--robots",
            "2",
            "--planner",
            "sp",
            "--duration",
            "40",
            "--port",
            str(free_tcp_port()),
            "--dashboard-port",
            str(free_tcp_port()),
            "--out",
            str(out),
            "--json",
            str(out / "outcome.json"),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        first = demo.stdout.readline()
        assert first.startswith("dashboard: http://127.0.0.1:"), first
        url = first.split()[1]
        with urllib.request.urlopen(url + "api/map", timeout=10) as reply:
            assert json.loads(reply.read())["extent"] == [0.0, 12.0, 0.0, 8.0]  # the scene's room
        stdout, stderr = demo.communicate(timeout=100)
    finally:
        if demo.poll() is None:
            demo.kill()
            demo.wait()
    assert demo.returncode == 0, stderr[-2000:]
    robots = json.loads((out / "outcome.json").read_text())["robots"]
    assert sorted(robots) == ["r1", "r2"]
    assert all(r["accepted"] > 20 and r["collision"] is None for r in robots.values())
    assert sum(r["final_state"] == "goal_reached" for r in robots.values()) >= 1
    assert (out / "fleet_crossing_sp.png").stat().st_size > 5000
    with pytest.raises(OSError):  # the dashboard went with the demo
        urllib.request.urlopen(url, timeout=5)
