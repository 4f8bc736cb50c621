"""Global planner, waypoint generator and waypoint stage: behaviour on small worlds."""

from __future__ import annotations

import numpy as np
import pytest

from common.codec import decode, encode
from common.costmap import INSCRIBED, CostmapGrid, CostmapParams, inflate
from common.grid import OccupancyGrid, empty_grid
from common.gridpath import path_length
from common.messages import Costmap, Goal, TraceEntry, Waypoint
from services.waypoint.generator import WaypointGenerator, WaypointParams, cut_waypoints
from services.waypoint.global_planner import GlobalPlanner, GlobalPlannerParams
from services.waypoint.stage import WaypointStage, WaypointStageParams
from sim.scenarios.training import FAMILIES, TrainingScenarioGenerator
from sim.scenarios.unix_maze import make_scenario, plan_path
from sim.shapes import border_walls, fill_box

RES = 0.05
WINDOW = 160  # cells: the 8 m local window


# --- builders ---


def _room(wall_top: float | None = 15.0) -> OccupancyGrid:
    """20 x 20 m room; a wall at x = 10 from the floor up to ``wall_top`` (None: no wall)."""
    grid = empty_grid(20.0, 20.0, RES)
    border_walls(grid)
    if wall_top is not None:
        fill_box(grid, 10.0, wall_top / 2, 0.2, wall_top, 0.0)
    return grid


def _local(x: float, y: float, boxes=()) -> CostmapGrid:
    """An 8 m window centred on (x, y), on the map lattice, with inflated lethal boxes."""
    ox = round((x - 4.0) / RES) * RES
    oy = round((y - 4.0) / RES) * RES
    cx = ox + (np.arange(WINDOW) + 0.5) * RES
    cy = oy + (np.arange(WINDOW) + 0.5) * RES
    gx, gy = np.meshgrid(cx, cy)
    lethal = np.zeros((WINDOW, WINDOW), bool)
    for bx, by, lx, ly in boxes:
        lethal |= (np.abs(gx - bx) <= lx / 2) & (np.abs(gy - by) <= ly / 2)
    return CostmapGrid(inflate(lethal, CostmapParams()), RES, ox, oy)


def _costmap_msg(grid: CostmapGrid, x: float, y: float, seq: int = 7) -> Costmap:
    return Costmap(
        robot_id="r1",
        seq=seq,
        stamp=100.0 + seq,
        trace=[TraceEntry(stage="costmap", t_in=1.0, t_out=1.5)],
        resolution=grid.resolution,
        origin_x=grid.origin_x,
        origin_y=grid.origin_y,
        data=grid.data,
        robot_x=x,
        robot_y=y,
        robot_yaw=0.0,
        robot_v=0.0,
        robot_w=0.0,
    )


def _goal(x: float, y: float, goal_id: int = 1) -> Goal:
    return Goal(robot_id="r1", stamp=99.0, x=x, y=y, goal_id=goal_id)


def _costs_along(grid: CostmapGrid, points: np.ndarray) -> np.ndarray:
    return grid.cost_at(points[:, 0], points[:, 1])  # outside the window: unseen, free


def _arc_to(path: np.ndarray, point) -> float:
    """Distance along ``path`` from its start to its vertex nearest ``point``."""
    path = np.asarray(path, np.float64)
    i = int(np.argmin(np.hypot(path[:, 0] - point[0], path[:, 1] - point[1])))
    return path_length(path[: i + 1])


def _straight(x0: float, x1: float, y: float = 0.0, n: int = 201) -> np.ndarray:
    return np.stack([np.linspace(x0, x1, n), np.full(n, y)], axis=-1)


# --- global planner ---


def test_plan_goes_round_the_wall_on_free_cells():
    plan = GlobalPlanner(_room()).plan((5.0, 5.0), (15.0, 5.0))
    assert plan.status == "ok"
    assert np.allclose(plan.points[0], (5.0, 5.0)) and np.allclose(plan.points[-1], (15.0, 5.0))
    assert (_costs_along(plan.costmap, plan.points) < INSCRIBED).all()
    # The only way is over the top of the wall (it ends at y = 15), not through it.
    assert plan.points[:, 1].max() > 15.0
    assert path_length(plan.points) > 2 * np.hypot(10.0 - 5.0, 15.0 - 5.0)


def test_no_path_through_a_wall_that_closes_the_room():
    plan = GlobalPlanner(_room(wall_top=20.0)).plan((5.0, 5.0), (15.0, 5.0))
    assert plan.status == "no_path"
    assert len(plan.points) == 0


def test_plan_avoids_lethal_cells_seen_by_the_local_costmap():
    room = _room(wall_top=None)
    blind = GlobalPlanner(room).plan((4.0, 10.0), (16.0, 10.0))
    assert np.abs(blind.points[:, 1] - 10.0).max() < 0.1  # straight across the empty room

    local = _local(4.0, 10.0, boxes=[(6.0, 10.0, 0.4, 1.0)])  # seen now, not on the map
    plan = GlobalPlanner(room).plan((4.0, 10.0), (16.0, 10.0), local)
    assert plan.status == "ok"
    assert (_costs_along(plan.costmap, plan.points) < INSCRIBED).all()
    near_box = np.abs(plan.points[:, 0] - 6.0) < 0.2
    assert np.abs(plan.points[near_box, 1] - 10.0).min() > 0.5 + CostmapParams().inscribed_radius


def test_blocked_goal_moves_to_the_nearest_free_cell():
    room = _room()
    goal = (10.25, 5.0)  # 0.05 m beside the wall: inside the inscribed radius
    plan = GlobalPlanner(room).plan((15.0, 5.0), goal)
    assert plan.status == "ok"
    end = plan.points[-1]
    assert plan.costmap.cost_at(end[0], end[1]) < INSCRIBED
    assert np.hypot(end[0] - goal[0], end[1] - goal[1]) < 0.3


def test_goal_inside_a_large_obstacle_is_blocked():
    room = _room()
    fill_box(room, 15.0, 15.0, 2.0, 2.0, 0.0)
    assert GlobalPlanner(room).plan((5.0, 5.0), (15.0, 15.0)).status == "goal_blocked"


def test_blocked_start_is_moved_and_the_plan_still_leaves():
    plan = GlobalPlanner(_room()).plan((9.8, 5.0), (5.0, 5.0))  # robot touching the wall
    assert plan.status == "ok"
    assert (_costs_along(plan.costmap, plan.points) < INSCRIBED).all()


def test_start_or_goal_outside_the_map():
    planner = GlobalPlanner(_room())
    assert planner.plan((-3.0, 5.0), (5.0, 5.0)).status == "start_outside_map"
    assert planner.plan((5.0, 5.0), (25.0, 5.0)).status == "goal_outside_map"


def test_plans_without_a_static_map_beyond_the_local_window():
    local = _local(0.0, 0.0, boxes=[(2.0, 0.0, 0.3, 3.0)])  # a wall across the way
    plan = GlobalPlanner(None).plan((0.0, 0.0), (12.0, 0.0), local)
    assert plan.status == "ok"
    assert np.allclose(plan.points[-1], (12.0, 0.0))
    assert (_costs_along(local, plan.points) < INSCRIBED).all()
    assert (_costs_along(plan.costmap, plan.points) < INSCRIBED).all()


def test_planning_on_a_400_by_400_map_is_a_single_search():
    room = _room()
    assert room.shape == (400, 400)
    plan = GlobalPlanner(room).plan((1.0, 1.0), (19.0, 19.0), _local(1.0, 1.0))
    assert plan.status == "ok" and plan.costmap.data.shape == (400, 400)


# --- waypoint generator ---


def test_waypoints_are_evenly_spaced_and_end_at_the_path_end():
    points, arc = cut_waypoints(_straight(0.0, 3.2), 0.5)
    gaps = np.linalg.norm(np.diff(points, axis=0), axis=1)
    assert np.allclose(gaps[:-1], 0.5) and 0 < gaps[-1] <= 0.5
    assert np.allclose(points[-1], (3.2, 0.0)) and np.allclose(arc[-1], 3.2)


def test_list_of_eight_starts_after_the_closest_waypoint():
    gen = WaypointGenerator()
    gen.set_path(_straight(0.0, 10.0))
    choice = gen.update(2.1, 0.05)
    assert choice.closest_index == 4  # the waypoint at x = 2.0
    assert len(choice.upcoming) == 8
    assert np.allclose(choice.upcoming[0], (2.5, 0.0))
    # The target is the first listed waypoint at least min_distance (1.5 m) ahead.
    assert np.allclose(choice.target, (4.0, 0.0))
    assert not choice.blocked and not choice.goal_reached


def test_target_skips_waypoints_near_an_obstacle_seen_after_planning():
    gen = WaypointGenerator()
    gen.set_path(_straight(0.0, 10.0))
    clear = gen.update(2.1, 0.0, _local(2.1, 0.0))
    assert np.allclose(clear.target, (4.0, 0.0))

    local = _local(2.1, 0.0, boxes=[(4.0, 0.0, 0.3, 0.5)])  # C2: a cutout dropped on the path
    choice = gen.update(2.1, 0.0, local)
    assert choice.target[0] > 4.15  # beyond the obstacle
    assert local.cost_at(*choice.target) < INSCRIBED
    assert not choice.blocked


def test_every_listed_waypoint_blocked_reports_a_stale_plan():
    gen = WaypointGenerator()
    gen.set_path(_straight(0.0, 10.0))
    local = _local(2.1, 0.0, boxes=[(4.5, 0.0, 5.0, 0.3)])  # lies along the path for 5 m
    choice = gen.update(2.1, 0.0, local)
    assert choice.blocked
    assert np.allclose(choice.target, choice.upcoming[-1])


def test_progress_is_monotone_when_the_robot_wiggles_and_backs_up():
    # Out along y = 0 and back along y = 1: the second leg passes close to the first.
    path = np.concatenate([_straight(0.0, 5.0), [[5.0, 0.5], [5.0, 1.0]], _straight(5.0, 0.0, 1.0)])
    gen = WaypointGenerator()
    gen.set_path(path)
    xs = np.concatenate([np.linspace(0.0, 3.0, 31), np.linspace(3.0, 2.4, 7), [2.6, 3.5]])
    ys = 0.35 * np.sin(np.arange(len(xs)))  # side to side
    closest, targets = [], []
    for x, y in zip(xs, ys, strict=True):
        choice = gen.update(float(x), float(y))
        closest.append(choice.closest_index)
        targets.append(choice.target_index)
    assert np.all(np.diff(closest) >= 0)
    assert closest[-1] > closest[0]
    # Nearer to the return leg than to the first, yet progress stays on the first leg.
    fresh = WaypointGenerator()
    fresh.set_path(path)
    choice = fresh.update(1.0, 0.55)
    assert fresh.waypoints[choice.closest_index] == pytest.approx((1.0, 0.0))


def test_goal_reached_within_tolerance_and_latched():
    gen = WaypointGenerator(WaypointParams(goal_tolerance=0.3))
    gen.set_path(_straight(0.0, 3.0))
    assert not gen.update(2.5, 0.0).goal_reached
    near = gen.update(2.8, 0.1)
    assert near.goal_reached and np.allclose(near.target, (3.0, 0.0))
    assert gen.update(2.5, 0.0).goal_reached  # stays reached until the next plan


# --- stage ---


def test_stage_emits_a_valid_waypoint_echoing_the_costmap_header():
    clock = iter([10.0, 10.25])
    stage = WaypointStage(_room(), clock=lambda: next(clock))
    msg = _costmap_msg(_local(5.0, 5.0), 5.0, 5.0, seq=7)
    wp = stage.update(msg, _goal(15.0, 5.0))
    assert isinstance(wp, Waypoint)
    assert (wp.robot_id, wp.seq, wp.stamp) == ("r1", 7, 107.0)
    assert [t.stage for t in wp.trace] == ["costmap", "waypoint"]
    assert (wp.trace[-1].t_in, wp.trace[-1].t_out) == (10.0, 10.25)
    assert wp.plan_ok and not wp.goal_reached
    assert (wp.goal_x, wp.goal_y, wp.goal_id) == (15.0, 5.0, 1)
    assert np.allclose(wp.path[0], (5.0, 5.0)) and np.allclose(wp.path[-1], (15.0, 5.0))
    assert len(wp.waypoints) == 8
    assert np.any(np.all(np.isclose(wp.waypoints, (wp.x, wp.y), atol=1e-4), axis=1))
    assert 1.5 <= _arc_to(wp.path, (wp.x, wp.y)) <= 2.0 + 0.05
    assert decode(encode(wp), Waypoint) == wp


def test_stage_waits_for_a_first_goal():
    stage = WaypointStage(_room())
    assert stage.update(_costmap_msg(_local(5.0, 5.0), 5.0, 5.0), None) is None


def test_stage_replans_on_a_new_goal_id_only():
    stage = WaypointStage(_room())
    msg = _costmap_msg(_local(5.0, 5.0), 5.0, 5.0)
    first = stage.update(msg, _goal(15.0, 5.0, goal_id=1))
    same_id = stage.update(msg, _goal(5.0, 15.0, goal_id=1))
    assert np.array_equal(same_id.path, first.path)
    new = stage.update(msg, _goal(5.0, 15.0, goal_id=2))
    assert new.goal_id == 2 and np.allclose(new.path[-1], (5.0, 15.0))
    assert stage.update(msg, None).goal_id == 2  # the current goal is kept


def test_stage_replans_on_request_around_a_new_obstacle():
    room = _room(wall_top=None)
    stage = WaypointStage(room, WaypointStageParams(replan_after_ticks=0))
    start = _costmap_msg(_local(4.0, 10.0), 4.0, 10.0)
    before = stage.update(start, _goal(16.0, 10.0))
    seen = _local(4.0, 10.0, boxes=[(6.0, 10.0, 0.4, 1.0)])
    msg = _costmap_msg(seen, 4.0, 10.0)
    assert np.array_equal(stage.update(msg, None).path, before.path)  # no replan by itself
    stage.request_replan("r1")
    after = stage.update(msg, None)
    assert not np.array_equal(after.path, before.path)
    assert (_costs_along(seen, after.path.astype(np.float64)) < INSCRIBED).all()


def test_stage_replans_after_the_list_stays_blocked():
    room = _room(wall_top=None)
    stage = WaypointStage(room, WaypointStageParams(replan_after_ticks=3))
    before = stage.update(_costmap_msg(_local(2.0, 10.0), 2.0, 10.0), _goal(18.0, 10.0))
    seen = _local(2.0, 10.0, boxes=[(5.0, 10.0, 5.0, 0.3)])  # lies along the path
    msg = _costmap_msg(seen, 2.0, 10.0)
    paths = [stage.update(msg, None).path for _ in range(4)]
    assert all(np.array_equal(p, before.path) for p in paths[:3])
    assert not np.array_equal(paths[3], before.path)
    assert (_costs_along(seen, paths[3].astype(np.float64)) < INSCRIBED).all()


def test_stage_without_a_plan_holds_the_robot_still():
    stage = WaypointStage(_room(wall_top=20.0))
    wp = stage.update(_costmap_msg(_local(5.0, 5.0), 5.0, 5.0), _goal(15.0, 5.0))
    assert not wp.plan_ok
    assert (wp.x, wp.y) == (5.0, 5.0)
    assert len(wp.path) == 0 and len(wp.waypoints) == 0


def test_a_search_stopped_at_the_goal_gives_the_full_search_path():
    from common.gridpath import PotentialField, navfn_costs, shortest_path

    grid = _room()
    costs = navfn_costs(inflate(grid.occupied(), CostmapParams()))
    start, goal = (20, 20), (150, 40)
    full = PotentialField(costs, start)
    early = PotentialField(costs, start, ends=[goal])
    assert early.potential[goal] == full.potential[goal]
    np.testing.assert_array_equal(shortest_path(costs, start, goal), full.path_to(goal))
    assert np.isfinite(early.potential).sum() < np.isfinite(full.potential).sum()


# --- one global planner: the stage's, the scenarios' and the training generator's ---


def _raw_stage(grid: OccupancyGrid) -> WaypointStage:
    """The waypoint stage with exact end points and no smoothing: the raw cell-centre path."""
    raw = GlobalPlannerParams(endpoint_tolerance=0.0, smoothing_window=1)
    return WaypointStage(grid, WaypointStageParams(planner=raw))


def test_scenario_plans_are_the_waypoint_stages_paths():
    sc = make_scenario("c1")
    (sx, sy, _), (gx, gy, _) = sc.start, sc.goal
    scenario_path = plan_path(sc.map, sc.start, sc.goal)

    raw = _raw_stage(sc.map).set_goal(_goal(gx, gy), _local(sx, sy), sx, sy)
    np.testing.assert_array_equal(raw.points, scenario_path)

    # The stage's own plan smooths that path: the same cells, each point moved by under 2 cells.
    smooth = WaypointStage(sc.map).set_goal(_goal(gx, gy), _local(sx, sy), sx, sy)
    assert smooth.points.shape == scenario_path.shape
    assert np.hypot(*(smooth.points - scenario_path).T).max() < 2 * RES


@pytest.mark.parametrize("family", FAMILIES)
def test_training_episode_paths_are_the_waypoint_stages_paths(family):
    gen = TrainingScenarioGenerator()
    for index in range(3):
        ep = gen.sample("eval", 0, index, family)
        (sx, sy, _), (gx, gy) = ep.start, ep.path[-1]
        plan = _raw_stage(ep.known_map).set_goal(_goal(gx, gy), _local(sx, sy), sx, sy)
        np.testing.assert_array_equal(plan.points.astype(np.float32), ep.path)
