"""The training teacher: the shortest-path planner passing on the left and seeing where
pedestrians walk; and the training env's pedestrians, which see the robot."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from costmaputil import boxes_costmap

from common.costmap import CostmapGrid
from sacplanner.cli import main
from services.inference.planners.shortest_path import ShortestPathParams, ShortestPathPlanner
from sim.world import MovingObstacle
from training.demos import Expert, ExpertParams
from training.env import EnvParams, PolarNavEnv

RES = 0.05
SIZE = 120  # 6 m window, origin (0, 0)


def _costmap(boxes=()) -> CostmapGrid:
    return boxes_costmap(boxes, SIZE, RES)


def _path_side(keep_left: float, box) -> float:
    """Mean lateral offset (+ left) of the path from (1, 3) to (5, 3) round ``box``."""
    sp = ShortestPathPlanner(params=ShortestPathParams(keep_left=keep_left))
    path = sp.local_path(_costmap([box]), 1.0, 3.0, 5.0, 3.0)
    assert len(path) > 2
    return float(np.mean(path[:, 1] - 3.0))


def test_an_obstacle_on_the_line_is_passed_on_the_left_when_asked():
    centred = (2.8, 3.2, 2.8, 3.2)
    assert _path_side(0.25, centred) > 0.2
    # Shifted a little to the left, the plain shortest path goes right; keep-left still left.
    nudged = (2.8, 3.2, 2.85, 3.25)
    assert _path_side(0.0, nudged) < -0.2
    assert _path_side(0.25, nudged) > 0.2
    # Far to the left, the right is clearly shorter: then it goes right after all.
    left_heavy = (2.8, 3.2, 3.0, 4.2)
    assert _path_side(0.25, left_heavy) < -0.1


def test_keep_left_leaves_a_free_straight_line_alone():
    sp = ShortestPathPlanner(params=ShortestPathParams(keep_left=0.25))
    path = sp.local_path(_costmap(), 1.0, 3.0, 5.0, 3.0)
    assert np.abs(path[:, 1] - 3.0).max() <= RES


def test_a_pedestrian_velocity_is_its_walk_and_zero_while_it_stands():
    ped = MovingObstacle(0.0, 0.0, speed=0.5, waypoints=[(3.0, 4.0)], start_delay=1.0)
    assert ped.velocity([]) == (0.0, 0.0)  # not started
    ped.step(1.0, [])
    vx, vy = ped.velocity([])
    assert (vx, vy) == pytest.approx((0.3, 0.4))
    x0, y0 = ped.x, ped.y
    ped.step(0.2, [])
    assert (ped.x - x0, ped.y - y0) == pytest.approx((vx * 0.2, vy * 0.2))
    held = MovingObstacle(0.0, 0.0, speed=0.5, waypoints=[(5.0, 0.0)], stop_distance=1.0)
    assert held.velocity([(0.8, 0.0)]) == (0.0, 0.0)  # a robot just in front of it
    assert held.velocity([(-0.8, 0.0)]) == pytest.approx((0.5, 0.0))  # one behind it


def _env_with(family: str, name: str | None = None) -> PolarNavEnv:
    """A training env at the first eval episode of ``family`` (with a ``name``d pedestrian)."""
    env = PolarNavEnv(EnvParams(split="eval", family=family))
    for index in range(50):
        env.reset(seed=3, options={"index": index})
        if name is None or env.episode.world.obstacles[0].name == name:
            return env
    raise AssertionError(f"no {name} episode")


def test_a_head_on_pedestrian_stops_in_front_of_the_training_robot():
    env = _env_with("moving_obstacle", "head_on")
    ped = env.episode.world.obstacles[0]
    for _ in range(60):  # 12 s standing still: it walks up and waits
        _, _, terminated, _, info = env.step(np.zeros(2))
        assert info["outcome"] != "collision"
    r = env.robot
    assert math.hypot(ped.x - r.x, ped.y - r.y) < ped.stop_distance
    assert ped.velocity([(r.x, r.y)]) == (0.0, 0.0)


def test_the_lidar_does_not_see_its_own_robot():
    env = _env_with("open")
    ranges = env.last_ranges[np.isfinite(env.last_ranges)]
    assert ranges.min() > math.hypot(0.42, 0.33) / 2


def _crossing_ahead(env: PolarNavEnv) -> MovingObstacle:
    """A pedestrian 0.8 m along the line to the waypoint and 1.6 m to its left, walking
    across it at 0.4 m/s: in the way when the robot gets there."""
    r = env.robot
    wx, wy = env.episode.waypoint
    h = math.atan2(wy - r.y, wx - r.x)
    cx, cy = r.x + 0.8 * math.cos(h), r.y + 0.8 * math.sin(h)
    lx, ly = -math.sin(h), math.cos(h)
    ped = MovingObstacle(cx + 1.6 * lx, cy + 1.6 * ly, 0.25, 0.4, [(cx - 3 * lx, cy - 3 * ly)])
    env.episode.world.obstacles = [ped]
    return ped


def test_the_teacher_foresees_a_walk_and_waits_only_while_its_path_crosses_it():
    env = _env_with("open")
    ped = _crossing_ahead(env)
    expert = Expert(env.params.limits, ExpertParams(predict_s=4.0, yield_distance=1.5))
    ((pos, reach),) = expert.walks(env)
    vx, vy = ped.velocity([])
    np.testing.assert_allclose(pos[-1], [ped.x + 4.0 * vx, ped.y + 4.0 * vy])
    assert reach == pytest.approx(0.25 + env.params.costmap.circumscribed_radius)
    r = env.robot
    wx, wy = env.episode.waypoint
    towards = np.linspace([r.x, r.y], [wx, wy], 60)  # straight through the crossing
    away = np.linspace([r.x, r.y], [2 * r.x - wx, 2 * r.y - wy], 60)
    assert expert.must_yield(env, towards)
    assert not expert.must_yield(env, away)
    assert Expert(env.params.limits).walks(env) == []  # not asked to foresee
    ped.speed = 0.0
    assert expert.walks(env) == [] and not expert.must_yield(env, towards)  # none walks


def test_the_teacher_does_not_wait_where_the_walk_comes_over_the_robot():
    env = _env_with("open")
    r = env.robot
    wx, wy = env.episode.waypoint
    h = math.atan2(wy - r.y, wx - r.x)
    side = (r.x - 1.0 * math.sin(h), r.y + 1.0 * math.cos(h))
    ped = MovingObstacle(*side, 0.25, 0.5, [(r.x + math.sin(h), r.y - math.cos(h))])
    env.episode.world.obstacles = [ped]
    expert = Expert(env.params.limits, ExpertParams(predict_s=2.5))
    towards = np.linspace([r.x, r.y], [wx, wy], 60)
    assert not expert.must_yield(env, towards)


def _drive(env: PolarNavEnv, expert: Expert, steps: int = 60) -> tuple[str, float, int]:
    """Outcome, the closest approach (centre to centre) to the pedestrian and the ticks
    the expert stood still."""
    ped = env.episode.world.obstacles[0]
    closest, still = math.inf, 0
    for _ in range(steps):
        action = expert.action(env)
        still += int(not action.any())
        _, _, terminated, truncated, info = env.step(action)
        closest = min(closest, math.hypot(ped.x - env.robot.x, ped.y - env.robot.y))
        if terminated or truncated:
            break
    return info["outcome"], closest, still


def test_the_teacher_that_foresees_the_walk_lets_a_crossing_pedestrian_pass():
    results = {}
    for name, params in (("plain", ExpertParams()), ("foresees", ExpertParams(predict_s=2.5))):
        env = _env_with("open")
        _crossing_ahead(env)
        results[name] = _drive(env, Expert(env.params.limits, params))
    assert results["plain"][0] == "collision" and results["plain"][2] == 0
    outcome, closest, still = results["foresees"]
    assert outcome == "goal" and closest > 0.6 and still > 0


def test_eval_scores_the_teacher_with_its_options(tmp_path):
    reports = {}
    for name, extra in (("plain", ["--predict-s", "0"]), ("preset", [])):
        out = tmp_path / f"{name}.json"
        args = ["eval", "--planner", "teacher", "--family", "moving_obstacle", "--episodes"]
        assert main([*args, "12", "--envs", "4", "--seed", "1", "--json", str(out), *extra]) == 0
        reports[name] = json.loads(out.read_text())
    for rep in reports.values():
        assert rep["policy"] == "teacher" and list(rep["per_family"]) == ["moving_obstacle"]
        assert rep["overall"]["episodes"] == 12
    # Foreseeing the pedestrians changes what the teacher does in some episode.
    returns = [[e["return"] for e in r["episodes_detail"]] for r in reports.values()]
    assert returns[0] != returns[1]


def test_the_escaping_teacher_stands_off_a_pedestrian_the_plain_one_drives_into():
    # A held-out episode where the crossing pedestrian's walk comes over the robot on its
    # way: driving on as planned meets it, the escape (stand or back off) lets it pass.
    outcomes = {}
    for escape in (False, True):
        env = PolarNavEnv(EnvParams(split="eval", family="moving_obstacle"))
        env.reset(seed=2, options={"index": 58})
        params = ExpertParams(keep_left=0.25, predict_s=2.5, escape=escape)
        expert = Expert(env.params.limits, params)
        for _ in range(env.max_steps):
            _, _, terminated, truncated, info = env.step(expert.action(env))
            if terminated or truncated:
                break
        outcomes[escape] = info["outcome"]
    assert outcomes == {False: "collision", True: "goal"}
