"""DWA local planner: heads for the goal, stays inside the dynamic window, never into walls."""

from __future__ import annotations

import math

import numpy as np
import pytest
from costmaputil import boxes_costmap

from common.costmap import INSCRIBED, LETHAL, CostmapGrid
from common.geometry import rectangle_points, to_world_frame
from common.robot import DriveLimits
from services.inference.planners.base import PlannerInput
from services.inference.planners.dwa import DWAParams, DWAPlanner
from sim.kinematics import RobotState, step

RES = 0.05
SIZE = 160  # 8 m window, origin (0, 0): the robot at its centre is at (4, 4)


def _costmap(boxes=()) -> CostmapGrid:
    return boxes_costmap(boxes, SIZE, RES)


def _line(a, b, n: int = 100) -> np.ndarray:
    return np.linspace(a, b, n)


def _input(costmap, x=4.0, y=4.0, yaw=0.0, v=0.0, w=0.0, goal=(6.0, 4.0)) -> PlannerInput:
    return PlannerInput(costmap, x, y, yaw, v, w, goal, _line((x, y), goal), goal)


@pytest.mark.parametrize("side", [1.0, -1.0])
def test_drives_towards_a_goal_in_free_space(side):
    out = DWAPlanner().plan(_input(_costmap(), v=0.2, goal=(6.0, 4.0 + side * 1.5)))
    assert out.info["status"] == "ok"
    assert out.v > 0.0
    assert np.sign(out.w) == side  # turns towards the goal


def test_speeds_up_straight_at_a_goal_dead_ahead():
    out = DWAPlanner().plan(_input(_costmap(), v=0.2, goal=(7.5, 4.0)))
    assert out.v == pytest.approx(0.2 + DriveLimits().acc_v * DWAParams().sim_period)
    assert abs(out.w) < 0.1


@pytest.mark.parametrize(
    ("v0", "w0"), [(0.0, 0.0), (0.25, 0.5), (0.5, -1.2), (0.1, 1.0), (-0.2, 0.0)]
)
def test_commands_stay_inside_the_dynamic_window(v0, w0):
    lim, dt = DriveLimits(), DWAParams().sim_period
    planner = DWAPlanner(lim)
    v, w = planner.velocity_samples(v0, w0)
    rise, fall = (lim.acc_v, lim.dec_v) if v0 >= 0 else (lim.dec_v, lim.acc_v)
    assert (v - v0 <= rise * dt + 1e-9).all() and (v0 - v <= fall * dt + 1e-9).all()
    assert (np.abs(w - w0) <= lim.acc_w * dt + 1e-9).all()
    assert (v >= 0.0).all() and (v <= lim.v_max).all() and (np.abs(w) <= lim.w_max).all()
    for goal in [(6.0, 4.0), (2.0, 4.0), (4.0, 6.5)]:
        out = planner.plan(_input(_costmap(), v=v0, w=w0, goal=goal))
        assert v.min() - 1e-9 <= out.v <= v.max() + 1e-9
        assert w.min() - 1e-9 <= out.w <= w.max() + 1e-9


def test_never_drives_into_a_wall_across_the_plan():
    """Closed loop: the plan runs straight through a wall; DWA must stop short of it."""
    wall = (4.6, 4.8, 2.0, 6.0)
    grid = _costmap([wall])
    planner, lim = DWAPlanner(), DriveLimits()
    state = RobotState(4.0, 4.0, 0.0, 0.5, 0.0)
    footprint = rectangle_points(0.42, 0.33, RES / 2)
    for _ in range(40):
        out = planner.plan(_input(grid, state.x, state.y, state.yaw, state.v, state.w, (7.5, 4.0)))
        if out.info["status"] == "ok":
            path = out.info["trajectory"]
            assert (grid.cost_at(path[:, 0], path[:, 1]) < INSCRIBED).all()
        for s in step(state, out.v, out.w, 0.2, lim):
            body = to_world_frame(footprint, s.x, s.y, s.yaw)
            assert grid.cost_at(s.x, s.y) < INSCRIBED
            assert (grid.cost_at(body[:, 0], body[:, 1]) < LETHAL).all()
        state = s
    assert state.x < wall[0]


def test_stops_when_every_trajectory_collides():
    # Fast towards a wall 0.3 m ahead: braking within the window cannot keep clear of it.
    grid = _costmap([(4.3, 4.5, 1.0, 7.0)])
    out = DWAPlanner().plan(_input(grid, v=0.5, goal=(7.0, 4.0)))
    assert (out.v, out.w) == (0.0, 0.0)
    assert out.info["status"] == "no_valid_trajectory" and out.info["n_valid"] == 0


def test_follows_the_plan_round_an_obstacle():
    """The plan bends left round a box in front; DWA keeps to it rather than to the goal line."""
    grid = _costmap([(4.6, 5.0, 3.6, 4.4)])
    path = np.concatenate([_line((4.0, 4.0), (4.4, 5.0), 30), _line((4.4, 5.0), (7.0, 5.0), 60)])
    inp = PlannerInput(grid, 4.0, 4.0, 0.0, 0.2, 0.0, (6.0, 5.0), path, (7.0, 5.0))
    out = DWAPlanner().plan(inp)
    assert out.info["status"] == "ok" and out.w > 0.0
    end = out.info["trajectory"][-1]
    assert math.atan2(end[1] - 4.0, end[0] - 4.0) > 0.0


def _search_grids():
    """A window with a wall and a blocked box; the plan crosses the box (blocked seeds)."""
    grid = _costmap([(5.0, 5.2, 2.0, 6.5), (2.0, 2.4, 5.0, 5.4)])
    passable = grid.data < INSCRIBED
    return grid, passable


@pytest.mark.parametrize(
    "targets",
    [np.array([[7.0, 7.0]]), _line((1.0, 5.2), (7.5, 5.2), 80)],  # free goal; a plan over a box
    ids=["free_seed", "blocked_seeds"],
)
def test_map_grid_searches_that_stop_early_agree_with_full_ones_where_read(targets):
    from services.inference.planners.dwa import _MapGrid

    grid, passable = _search_grids()
    full = _MapGrid(grid, passable).distances(targets)
    rng = np.random.default_rng(0)
    rows, cols = np.nonzero(passable)
    pick = rng.choice(len(rows), 40, replace=False)
    ends = [(int(rows[i]), int(cols[i])) for i in pick]
    shared = _MapGrid(grid, passable, ends)
    first = shared.distances(targets)
    again = shared.distances(targets)  # the reused search object gives the same answer
    for r, c in ends:
        assert first[r, c] == full[r, c] == again[r, c]
    assert np.isfinite(full).sum() > np.isfinite(first).sum()  # it did stop early
