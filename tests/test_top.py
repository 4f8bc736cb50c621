"""`sacplanner top` and the fleet view behind it, on real Zenoh over loopback: one pipeline
worker, two simulated robots with their agents; an operator's goal that sticks."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator

import pytest
from edgeutil import served_sim_fleet
from netutil import loopback_endpoint
from rich.console import Console
from waiting import wait_for

from common.config import AgentZenohSettings, ZenohSettings
from common.messages import STATUS_STATES
from common.transport import open_session_retrying
from sacplanner.commands.goal import make_goal, send_goal
from sacplanner.commands.top import render
from sacplanner.fleet_view import FleetView
from sim.driver import SimWorld

WAIT_S = 15.0
ROBOTS = ("r1", "r2")
pytestmark = pytest.mark.xdist_group("top")


@pytest.fixture(scope="module")
def fleet() -> Iterator[tuple[str, SimWorld]]:
    """A worker serving two simulated robots; the edge's endpoint and the world."""
    endpoint = loopback_endpoint()
    with served_sim_fleet(endpoint, "top-w0", ROBOTS, WAIT_S) as (sim, _):
        yield endpoint, sim


@pytest.fixture
def view(fleet) -> Iterator[FleetView]:
    endpoint, _ = fleet
    settings = ZenohSettings(mode="client", listen=[], connect=[endpoint])
    with open_session_retrying(settings, timeout_s=WAIT_S) as session, FleetView(session) as v:
        yield v


def _complete(view: FleetView) -> bool:
    robots = view.robots()
    return (
        set(ROBOTS) <= set(robots)
        and all(r.status is not None and r.pose and r.plan for r in robots.values())
        and any(key.startswith("worker/") for key in view.services())
    )


def test_the_view_holds_every_robots_status_pose_plan_and_the_workers_health(view):
    assert wait_for(lambda: _complete(view), WAIT_S, 0.1), view.robots()
    robots = view.robots()
    for robot in robots.values():
        assert robot.status.round_trip is not None and robot.status.round_trip_p99 is not None
        assert robot.goal is not None and robot.waypoint is not None
        assert len(robot.trail) >= 1
    worker = view.services()["worker/top-w0"]
    assert sorted(worker["robots"]) == list(ROBOTS)
    assert view.rejected == 0


def test_top_renders_the_fleet_in_100_columns(view):
    assert wait_for(lambda: _complete(view), WAIT_S, 0.1)
    console = Console(record=True, width=100, force_terminal=False)
    console.print(render(view, sort="robot"))
    text = console.export_text()
    lines = text.splitlines()
    assert max(len(line) for line in lines) <= 100
    r1 = next(line for line in lines if line.strip().startswith("r1 "))
    r2 = next(line for line in lines if line.strip().startswith("r2 "))
    assert lines.index(r1) < lines.index(r2)  # sorted by robot
    assert any(f" {state} " in r1 for state in STATUS_STATES)
    assert "rtt p99" in text and "worker/top-w0" in text
    console = Console(record=True, width=100)
    console.print(render(view, sort="robot", reverse=True))
    lines = console.export_text().splitlines()
    first = [line.strip()[:2] for line in lines if line.strip()[:2] in ROBOTS]
    assert first == ["r2", "r1"]


def test_top_once_prints_the_fleet_from_the_command_line(fleet):
    endpoint, _ = fleet
    done = subprocess.run(
        [sys.executable, "-m", "sacplanner.cli", "top", "--once", "--wait", "3",
         "--connect", endpoint],
        capture_output=True,
        text=True,
        timeout=60,
        env={"COLUMNS": "100", "PATH": "/usr/bin:/bin"},
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    assert all(robot in done.stdout for robot in ROBOTS)
    assert "worker/top-w0" in done.stdout
    assert max(len(line) for line in done.stdout.splitlines()) <= 100


def test_an_operators_goal_replaces_the_robots_own_and_stays(fleet, view):
    endpoint, _ = fleet
    assert wait_for(lambda: _complete(view), WAIT_S, 0.1)
    goal = make_goal("r2", 6.0, 6.5)
    settings = AgentZenohSettings(mode="client", connect=[endpoint])
    with open_session_retrying(settings, timeout_s=WAIT_S) as session:
        assert send_goal(session, goal, WAIT_S)

    def planned_to_it() -> bool:
        robot = view.robots()["r2"]
        return robot.goal == pytest.approx((6.0, 6.5)) and robot.status.goal_id == goal.goal_id

    assert wait_for(planned_to_it, WAIT_S, 0.1)
    # The agent re-sends its goal every second: now the operator's, not the first one.
    assert not wait_for(lambda: not planned_to_it(), 2.5, 0.1), view.robots()["r2"].goal
