"""The in-process closed loop over the deployment stages, and the scenarios command."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest

from common.geometry import distance_and_bearing
from robot_agent.shield import SafetyShield
from sacplanner.cli import main
from services.inference.planners.base import LocalPlanner, PlannerInput, PlannerOutput
from services.inference.registry import make_planner
from sim.runner import ClosedLoop
from sim.scenarios.unix_maze import PathBox, make_scenario
from sim.world import World


def open_room():
    """C3's straight 8 m path without its pedestrian: an open-room run."""
    c3 = make_scenario("c3")
    return replace(c3, name="open", world_factory=lambda: World(c3.map.copy()))


@pytest.mark.parametrize("planner", ["sp", "dwa", "sac"])
def test_each_planner_reaches_the_goal_of_an_open_room(planner):
    result = ClosedLoop(open_room(), make_planner(planner), seed=0, max_time=80).run()
    m = result.metrics(0.2)
    assert m["reached"] and m["aborted"] is None and m["collisions"] == 0
    assert 7.5 < m["distance"] < 12.0  # an 8 m straight path, no wild detours
    assert 0.1 < m["speed"] <= 0.5 + 1e-6


def test_the_closed_loop_is_deterministic_for_a_seed():
    runs = [
        ClosedLoop(make_scenario("c2"), make_planner("sp"), seed=4, max_time=40).run()
        for _ in range(2)
    ]
    a, b = ([(t.x, t.y, t.v, t.w) for t in r.ticks] for r in runs)
    assert a == b and len(a) > 20
    other = ClosedLoop(make_scenario("c2"), make_planner("sp"), seed=5, max_time=40).run()
    assert [(t.x, t.y) for t in other.ticks] != [(x, y) for x, y, _, _ in a]


def test_c2_drops_its_box_on_the_plan_and_a_collision_removes_it():
    result = ClosedLoop(make_scenario("c2"), make_planner("sp"), seed=0, max_time=90).run()
    assert len(result.unexpected) == 1
    assert result.reached
    assert all(what != "map" for _, _, what in result.collisions)


def test_scenarios_command_writes_the_table_and_figures(tmp_path):
    out = tmp_path / "t.json"
    code = main(
        [
            "scenarios",
            "--planners",
            "sp",
            "--cases",
            "c3",
            "--runs",
            "1",
            "--json",
            str(out),
            "--figures",
            str(tmp_path / "figs"),
        ]
    )
    assert code == 0
    row = json.loads(out.read_text())["table"]["c3"]["sp"]
    assert row["runs"] == 1 and row["time"] > 10 and 0 <= row["collision_rate"] <= 1
    assert (tmp_path / "figs" / "c3_sp.png").stat().st_size > 5000


class PursuitPlanner(LocalPlanner):
    """Full speed at the waypoint, blind to obstacles: a planner the shield must stop."""

    name = "pursuit"

    def plan(self, inp: PlannerInput) -> PlannerOutput:
        _, bearing = distance_and_bearing(inp.x, inp.y, inp.yaw, *inp.waypoint)
        return PlannerOutput(0.5, max(-1.2, min(1.2, 2.0 * bearing)))


def test_the_shield_in_the_loop_stops_a_planner_that_drives_into_an_unexpected_box():
    boxed = replace(open_room(), unexpected_static=[PathBox(fraction=0.5)])
    alone = ClosedLoop(boxed, PursuitPlanner(), seed=0, max_time=30).run()
    assert alone.collisions and alone.collisions[0][2] == "unexpected_static"
    assert alone.shield_ticks == 0

    shielded = ClosedLoop(boxed, PursuitPlanner(), seed=0, max_time=30, shield=SafetyShield())
    result = shielded.run()
    assert result.collisions == [] and not result.reached  # held in front of the box
    assert result.metrics(0.2)["shield_s"] > 5.0
    # It drove up to the box first: the shield slows and stops, it does not freeze the robot.
    assert result.distance > 2.0 and max(t.v for t in result.ticks) > 0.4


def test_scenarios_command_with_shield_both_writes_both_rows(tmp_path):
    out = tmp_path / "t.json"
    args = ["scenarios", "--planners", "sp", "--cases", "c3", "--runs", "1", "--shield", "both"]
    assert main([*args, "--json", str(out)]) == 0
    rows = json.loads(out.read_text())["table"]["c3"]
    assert set(rows) == {"sp", "sp+shield"}
    assert rows["sp"]["shield_s"] == 0.0 and rows["sp+shield"]["runs"] == 1
