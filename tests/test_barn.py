"""The BARN worlds as maps and scenarios, BARN's score, and the `sacplanner barn` command."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from common.geometry import distance_and_bearing
from common.grid import load_map
from robot_agent.shield import SafetyShield
from sacplanner.cli import main
from sacplanner.commands.barn import outcome, parse_worlds
from services.inference.planners.base import LocalPlanner, PlannerInput, PlannerOutput
from sim.runner import ClosedLoop
from sim.scenarios.barn import (
    BarnFileMissing,
    BarnWorld,
    BarnWorlds,
    barn_score,
    optimal_path_length,
)


@pytest.fixture(scope="module")
def barn() -> BarnWorlds:
    # The worlds come with the project's shared/ folder beside the repository (CI has it):
    # without them these tests fail, naming the file, rather than pass by skipping.
    return BarnWorlds()


def open_worlds(barn: BarnWorlds, k: int) -> list[int]:
    """The ``k`` worlds with the fewest cylinders: the most open ones."""
    return sorted(barn.indices, key=lambda i: len(barn[i].cylinders))[:k]


def test_the_grid_holds_each_cylinder_where_the_file_says_and_nothing_else(barn):
    world = barn[open_worlds(barn, 1)[0]]
    grid = world.grid()
    rows, cols = grid.world_to_cell(world.cylinders[:, 0], world.cylinders[:, 1])
    assert grid.in_bounds(rows, cols).all()
    assert grid.occupied()[rows, cols].all()
    for x, y, _ in (world.start, world.goal):
        r, c = grid.world_to_cell(x, y)
        assert not grid.occupied()[r, c]
    # Every occupied cell touches some cylinder's disc (nearest point of the cell within r).
    occ_r, occ_c = np.nonzero(grid.occupied())
    cx, cy = grid.cell_to_world(occ_r, occ_c)
    nearest = np.min(
        np.hypot(
            cx[:, None] - world.cylinders[None, :, 0], cy[:, None] - world.cylinders[None, :, 1]
        ),
        axis=1,
    )
    assert nearest.max() < world.radius + grid.resolution / math.sqrt(2)


def test_the_map_leaves_free_floor_around_the_field_start_and_goal(barn):
    world = barn[0]
    grid = world.grid()
    x0, y0 = grid.origin_x, grid.origin_y
    x1, y1 = x0 + grid.width_m, y0 + grid.height_m
    xs = [*world.cylinders[:, 0], world.start[0], world.goal[0]]
    ys = [*world.cylinders[:, 1], world.start[1], world.goal[1]]
    assert x0 < min(xs) - 1.0 and max(xs) + 1.0 < x1
    assert y0 < min(ys) - 1.0 and max(ys) + 1.0 < y1


def test_the_map_round_trips_through_map_server_files(barn, tmp_path):
    world = barn[7]
    yaml_path = world.save_map(tmp_path)
    assert yaml_path.name == "barn_world_7.yaml" and yaml_path.with_suffix(".pgm").is_file()
    loaded, grid = load_map(yaml_path), world.grid()
    assert np.array_equal(loaded.data, grid.data)
    assert (loaded.origin_x, loaded.origin_y) == pytest.approx((grid.origin_x, grid.origin_y))
    assert loaded.resolution == pytest.approx(grid.resolution)


def test_a_missing_cylinders_file_is_named(tmp_path):
    missing = tmp_path / "nowhere" / "cylinders.json"
    with pytest.raises(BarnFileMissing, match=str(missing)):
        BarnWorlds(missing)
    assert main(["barn", "--cylinders", str(missing), "--worlds", "0"]) == 2


def test_an_unknown_world_is_refused(barn):
    with pytest.raises(KeyError, match="9999"):
        barn[9999]


def test_world_lists_read_as_ranges_and_comma_lists():
    assert parse_worlds("0-3") == [0, 1, 2, 3]
    assert parse_worlds("0,10,20") == [0, 10, 20]
    assert parse_worlds("5, 1-2,2") == [5, 1, 2]
    for bad in ("a", "3-1", "1-", ""):
        with pytest.raises(ValueError):
            parse_worlds(bad)


def test_the_score_is_barns_formula():
    assert barn_score(False, 30.0, 20.0) == 0.0
    assert barn_score(True, 30.0, 20.0) == pytest.approx(20.0 / 40.0)  # faster than 2 t_opt
    assert barn_score(True, 60.0, 20.0) == pytest.approx(20.0 / 60.0)
    assert barn_score(True, 500.0, 20.0) == pytest.approx(20.0 / 160.0)  # slower than 8 t_opt


def test_t_opt_path_runs_from_start_to_goal_around_the_cylinders(barn):
    world = barn[0]
    length = optimal_path_length(world)
    straight = math.dist(world.start[:2], world.goal[:2])
    assert straight <= length < 1.3 * straight


class StraightAhead(LocalPlanner):
    """Full speed at the waypoint, blind to obstacles."""

    name = "straight"

    def plan(self, inp: PlannerInput) -> PlannerOutput:
        _, bearing = distance_and_bearing(inp.x, inp.y, inp.yaw, *inp.waypoint)
        return PlannerOutput(0.5, max(-1.2, min(1.2, 2.0 * bearing)))


def cylinder_wall_world() -> BarnWorld:
    """A row of touching cylinders across the way from BARN's start to its goal."""
    xs = np.arange(-4.425, 0.0, 0.15)
    cylinders = np.stack([xs, np.full_like(xs, 6.075)], axis=-1)
    return BarnWorld(-1, cylinders, 0.075, (-2.25, 3.0, math.pi / 2), (-2.25, 13.0, math.pi / 2))


def test_a_blind_planner_hits_the_known_cylinders_and_the_shield_holds_it_back():
    scenario = cylinder_wall_world().scenario()
    alone = ClosedLoop(scenario, StraightAhead(), seed=0, max_time=20).run()
    assert outcome(alone) == "collision" and alone.collisions[0][2] == "map"
    held = ClosedLoop(scenario, StraightAhead(), seed=0, max_time=20, shield=SafetyShield()).run()
    assert outcome(held) == "timeout" and not held.collisions


def test_barn_command_runs_three_open_worlds_end_to_end(barn, tmp_path):
    worlds = open_worlds(barn, 3)
    out, figures = tmp_path / "barn.json", tmp_path / "figs"
    code = main(
        [
            "barn",
            "--planners",
            "sp",
            "--worlds",
            ",".join(map(str, worlds)),
            "--time-limit",
            "45",
            "--json",
            str(out),
            "--figures",
            str(figures),
        ]
    )
    assert code == 0
    report = json.loads(out.read_text())
    assert set(report["planners"]) == {"sp"}
    sp = report["planners"]["sp"]
    assert set(sp) == {
        "worlds",
        "success",
        "collision",
        "timeout",
        "aborted",
        "mean_time_s",
        "mean_score",
        "recoveries_per_run",
    }
    assert sp["worlds"] == 3
    rates = [sp[k] for k in ("success", "collision", "timeout", "aborted")]
    assert all(0.0 <= r <= 1.0 for r in rates) and sum(rates) == pytest.approx(1.0)
    assert sp["success"] > 0  # open worlds: the shortest-path planner gets through
    assert 0.0 < sp["mean_time_s"] <= 45.0
    assert 0.0 < sp["mean_score"] <= 0.5  # the score's ceiling: t capped below at 2 t_opt
    assert sp["recoveries_per_run"] == 0.0
    assert sorted(r["world"] for r in report["runs"]) == sorted(worlds)
    assert all(r["t_opt_s"] > 0 for r in report["runs"])
    assert (figures / "barn_sp.png").stat().st_size > 5000
