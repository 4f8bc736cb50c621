"""The demo's default scene: robots whose paths cross in one room, a pedestrian across."""

from __future__ import annotations

import math

import pytest

from sim.driver import SCENARIOS, SimWorld
from sim.scenarios.crossing import PATHS


def _segments_cross(a, b) -> bool:
    (p, q), (r, s) = a, b

    def side(o, u, v) -> float:
        return (u[0] - o[0]) * (v[1] - o[1]) - (u[1] - o[1]) * (v[0] - o[0])

    return side(p, q, r) * side(p, q, s) < 0 and side(r, s, p) * side(r, s, q) < 0


@pytest.mark.parametrize("robots", [1, 2, 3, 4])
def test_each_robot_starts_clear_with_a_goal_on_the_far_side(robots):
    sim = SimWorld.from_scenario("crossing", robots=robots)
    assert "crossing" in SCENARIOS
    assert sorted(sim.robots) == [f"r{k + 1}" for k in range(robots)]
    for robot_id, robot in sim.robots.items():
        x, y, yaw = robot.pose
        goal = robot.goal()
        others = sim.world.occupancy(exclude_robot=robot_id)  # walls and the other robots
        assert not sim.world.collides(x, y, yaw, others)
        assert not sim.world.collides(goal.x, goal.y, goal.yaw, sim.world.static)
        assert math.hypot(goal.x - x, goal.y - y) >= 6.0
    assert len(sim.world.obstacles) == 1  # the pedestrian


def test_the_paths_cross_one_another_and_the_pedestrians_walk():
    lines = [((s[0], s[1]), (g[0], g[1])) for s, g in PATHS[:3]]
    assert all(_segments_cross(a, b) for i, a in enumerate(lines) for b in lines[i + 1 :])
    walk = ((8.0, 0.6), (8.0, 7.4))
    assert sum(_segments_cross(line, walk) for line in lines) >= 2


def test_more_robots_than_the_scene_holds_are_refused():
    with pytest.raises(ValueError, match="1 to 4 robots"):
        SimWorld.from_scenario("crossing", robots=5)
