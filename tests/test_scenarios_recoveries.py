"""`sacplanner scenarios --recoveries`: the closed loop of C1-C4 with the edge's progress
checking and recovery behaviours on, as deployed (services.goal_outcome)."""

from __future__ import annotations

import json
import math
from dataclasses import replace

from test_closed_loop import PursuitPlanner, open_room

from robot_agent.shield import SafetyShield
from sacplanner.cli import main
from services.goal_outcome import GoalParams
from sim.runner import ClosedLoop
from sim.scenarios.unix_maze import PathBox


def test_scenarios_with_recoveries_both_writes_both_rows_with_their_recoveries(tmp_path):
    out = tmp_path / "t.json"
    args = ["scenarios", "--planners", "sp", "--cases", "c3", "--runs", "1", "--shield", "on"]
    assert main([*args, "--recoveries", "both", "--json", str(out)]) == 0
    rows = json.loads(out.read_text())["table"]["c3"]
    assert set(rows) == {"sp+shield", "sp+shield+rec"}
    for row in rows.values():
        assert row["runs"] == 1 and row["recoveries_per_run"] >= 0.0
        assert row["goal_aborted"] == []
    assert rows["sp+shield"]["recoveries_per_run"] == 0.0  # no supervisor, none run


def test_a_planner_held_in_front_of_a_box_is_recovered_or_aborted_not_left_standing():
    boxed = replace(open_room(), unexpected_static=[PathBox(fraction=0.5)])

    def run(recoveries):
        loop = ClosedLoop(
            boxed,
            PursuitPlanner(),
            seed=0,
            max_time=90,
            shield=SafetyShield(),
            recoveries=recoveries,
        )
        return loop.run()

    held = run(None)
    assert held.aborted == "timeout" and not held.reached  # it stands there for good
    params = GoalParams()
    result = run(params)
    # Pursuit is no SAC: no SP hand-off, the other four recoveries in order, then aborted.
    assert result.recoveries == params.recoveries_for("pursuit")
    assert result.aborted == "goal_aborted"
    assert result.goal_reason == f"stuck after {len(result.recoveries)} recoveries"
    assert result.collisions == []
    # From when it came to stand (its last 0.5 m) to the abort: within the computed bound.
    end = (result.ticks[-1].x, result.ticks[-1].y)
    far = [k.t for k in result.ticks if math.dist((k.x, k.y), end) >= 0.5]
    assert result.time - max(far) <= params.abort_bound_s("pursuit") + 0.2
