"""The UNIX maze facility and cases C1-C4, and the ``sacplanner render`` command."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from common.geometry import wrap_angle
from common.grid import OccupancyGrid, load_map
from common.gridpath import PotentialField, path_length
from sacplanner.cli import main
from sacplanner.commands.render import WORLD_SCALE
from sim.render import ROBOT
from sim.scenarios.unix_maze import (
    CASES,
    DOORS,
    LETTER_CENTRES,
    NOMINAL_SPEED,
    ROOMS,
    SHIPPED_MAP,
    add_unexpected,
    build_unix_maze,
    make_scenario,
    plan_path,
    save_maze_map,
)
from sim.world import World

ROBOT_CLEARANCE = 0.2  # a point path this far from obstacles fits the 0.42 x 0.33 Jackal
DT = 0.2


def clear_path(grid: OccupancyGrid, occupied: np.ndarray, start, goal) -> np.ndarray:
    """Shortest path (N, 2) keeping ROBOT_CLEARANCE from every occupied cell; empty if none."""
    free = np.where(occupied, 0, 1).astype(np.uint8)
    dist = cv2.distanceTransform(free, cv2.DIST_L2, cv2.DIST_MASK_PRECISE) * grid.resolution
    costs = np.where(dist < ROBOT_CLEARANCE, np.inf, 1.0)
    cell = lambda p: tuple(int(v) for v in grid.world_to_cell(p[0], p[1]))  # noqa: E731
    cells = PotentialField(costs, cell(start)).path_to(cell(goal))
    return np.stack(grid.cell_to_world(cells[:, 0], cells[:, 1]), axis=-1)


def occupied_at(grid: OccupancyGrid, x: float, y: float) -> bool:
    row, col = grid.world_to_cell(x, y)
    return bool(grid.occupied()[row, col])


def heading(points: np.ndarray) -> float:
    d = points[-1] - points[0]
    return math.atan2(d[1], d[0])


@pytest.fixture(scope="module")
def maze() -> OccupancyGrid:
    return build_unix_maze()


# Points relative to each letter's centre that its strokes cover, and that its shape leaves open.
LETTER_SHAPES = {
    "U": ([(-0.7, 0.0), (0.7, 0.0), (0.0, -1.0)], [(0.0, 0.0), (0.0, 0.9)]),
    "N": ([(-0.7, 0.0), (0.7, 0.0), (0.0, 0.0)], [(0.35, 0.6), (-0.35, -0.6)]),
    "I": ([(0.0, 0.0), (0.4, 1.0), (-0.4, -1.0)], [(0.4, 0.0), (-0.4, 0.0)]),
    "X": ([(0.0, 0.0), (0.5, 0.71), (-0.5, -0.71)], [(0.0, 0.7), (0.6, 0.0)]),
}


@pytest.mark.parametrize("letter", sorted(LETTER_SHAPES))
def test_each_room_holds_its_letter(maze, letter):
    cx, cy = LETTER_CENTRES[letter]
    assert ROOMS[letter].contains(cx, cy)
    solid, open_ = LETTER_SHAPES[letter]
    assert all(occupied_at(maze, cx + dx, cy + dy) for dx, dy in solid)
    assert not any(occupied_at(maze, cx + dx, cy + dy) for dx, dy in open_)
    rows, cols = maze.world_to_cell(np.array([cx - 0.9, cx + 0.9]), np.array([cy - 1.2, cy + 1.2]))
    strokes = maze.occupied()[rows[0] : rows[1], cols[0] : cols[1]].sum() * maze.resolution**2
    assert 0.5 < strokes < 1.6  # m^2: ~2-3 strokes of 2 m x 0.2 m


@pytest.mark.parametrize("name", sorted(DOORS))
def test_doorways_are_passable_but_narrow(maze, name):
    door = DOORS[name]
    along = np.arange(-1.0, 1.0, maze.resolution / 2)
    xs = np.full_like(along, door.x) if door.vertical_wall else door.x + along
    ys = door.y + along if door.vertical_wall else np.full_like(along, door.y)
    free = ~maze.occupied()[maze.world_to_cell(xs, ys)]
    width = free.sum() * maze.resolution / 2
    assert free[len(along) // 2] and not free[0] and not free[-1]
    assert 0.75 < width < 1.0
    world = World(maze)
    through = 0.0 if door.vertical_wall else math.pi / 2
    assert not world.collides(door.x, door.y, through)
    shift = (0.0, 0.3) if door.vertical_wall else (0.3, 0.0)  # 0.3 m off centre: no room
    assert world.collides(door.x + shift[0], door.y + shift[1], through)


@pytest.mark.parametrize("name", CASES)
@pytest.mark.parametrize("swap", [False, True])
def test_every_case_is_feasible_for_the_robot(name, swap):
    sc = make_scenario(name, swap)
    world = sc.world_factory()
    assert not world.collides(*sc.start) and not world.collides(*sc.goal)
    assert len(clear_path(sc.map, world.occupancy(), sc.start, sc.goal)) > 0
    assert path_length(plan_path(sc.map, sc.start, sc.goal)) > 5.0


@pytest.mark.parametrize("swap", [False, True])
def test_c1_goes_from_room_i_to_room_n_through_the_doorway_turning_around(swap):
    sc = make_scenario("c1", swap)
    first, second = ("I", "N") if not swap else ("N", "I")
    assert ROOMS[first].contains(*sc.start[:2]) and ROOMS[second].contains(*sc.goal[:2])
    path = clear_path(sc.map, sc.map.occupied(), sc.start, sc.goal)
    door = DOORS["N-I"]
    assert np.hypot(path[:, 0] - door.x, path[:, 1] - door.y).min() < door.width / 2
    n = int(1.0 / sc.map.resolution)  # about the first and last metre
    turn = wrap_angle(heading(path[-n:]) - heading(path[:n]))
    assert abs(turn) > math.radians(150)
    assert abs(wrap_angle(sc.goal[2] - sc.start[2])) == pytest.approx(math.pi)


@pytest.mark.parametrize("swap", [False, True])
def test_c2_box_lands_on_the_plan_in_the_world_only_and_can_be_passed(swap):
    sc = make_scenario("c2", swap)
    first, second = ("I", "X") if not swap else ("X", "I")
    assert ROOMS[first].contains(*sc.start[:2]) and ROOMS[second].contains(*sc.goal[:2])
    plan = plan_path(sc.map, sc.start, sc.goal)
    world = sc.world_factory()
    assert not any(world.collides(x, y, 0.0) for x, y in plan)  # the path runs along +-x
    [(bx, by, _)] = add_unexpected(world, sc, plan)

    assert np.hypot(plan[:, 0] - bx, plan[:, 1] - by).min() < 0.05
    assert occupied_at(world.grid, bx, by) and world.static[world.grid.world_to_cell(bx, by)]
    assert not occupied_at(sc.map, bx, by)  # the known map never learns of it
    assert ROOMS["X"].contains(bx, by)  # the same spot whichever way the robot goes
    assert min(math.hypot(bx - d.x, by - d.y) for d in DOORS.values()) > 1.0
    assert any(world.collides(x, y, 0.0) for x, y in plan)
    detour = clear_path(sc.map, world.occupancy(), sc.start, sc.goal)
    assert len(detour) > 0
    assert np.hypot(detour[:, 0] - bx, detour[:, 1] - by).min() > 0.2 + 0.2


@pytest.mark.parametrize("swap", [False, True])
def test_c3_pedestrian_walks_head_on_and_stops_in_front_of_a_robot_standing_still(swap):
    sc = make_scenario("c3", swap)
    assert sc.map.occupied()[sc.map.world_to_cell(*sc.start[:2])] == 0
    assert math.dist(sc.start[:2], sc.goal[:2]) == pytest.approx(8.0)
    world = sc.world_factory()
    world.robots["robot"] = sc.start
    [ped] = world.obstacles
    x, y, yaw = sc.start
    track = []
    for _ in range(int(40 / DT)):
        world.step(DT)
        track.append((ped.x, ped.y))
    track = np.array(track)
    gaps = np.hypot(track[:, 0] - x, track[:, 1] - y)
    assert gaps[0] > 7.0 and np.diff(gaps[: int(5 / DT)]).max() < 0  # walks towards the robot
    ahead = (ped.x - x) * math.cos(yaw) + (ped.y - y) * math.sin(yaw)
    assert 0.8 < gaps[-1] < 1.0 and ahead == pytest.approx(gaps[-1], abs=0.05)
    assert np.ptp(track[-int(10 / DT) :], axis=0).max() == 0.0  # and stays there
    assert not world.collides(x, y, yaw)
    around = clear_path(sc.map, world.occupancy(exclude_robot="robot"), sc.start, sc.goal)
    assert len(around) > 0


@pytest.mark.parametrize("swap", [False, True])
def test_c4_pedestrian_crosses_the_path_where_a_cruising_robot_would_be(swap):
    sc = make_scenario("c4", swap)
    world = sc.world_factory()
    [ped] = world.obstacles
    (sx, sy, _), (gx, gy, _) = sc.start, sc.goal
    length = math.hypot(gx - sx, gy - sy)
    ux, uy = (gx - sx) / length, (gy - sy) / length
    lateral, along, gaps = [], [], []
    for k in range(int(25 / DT)):
        s = min(NOMINAL_SPEED * k * DT, length)
        rx, ry = sx + s * ux, sy + s * uy
        lateral.append(-(ped.x - sx) * uy + (ped.y - sy) * ux)
        along.append((ped.x - sx) * ux + (ped.y - sy) * uy)
        gaps.append(math.hypot(ped.x - rx, ped.y - ry))
        world.step(DT)
    lateral = np.array(lateral)
    assert lateral[0] == pytest.approx(-2.5, abs=0.1) and lateral[-1] > 2.0
    assert np.ptp(along) < 1e-6 and along[0] == pytest.approx(0.4 * length, abs=0.1)
    assert 0.5 <= ped.speed <= 0.6
    assert min(gaps) < ped.radius + 0.27  # on a collision course with a cruising robot


@pytest.mark.parametrize("name", CASES)
def test_swap_exchanges_start_and_goal(name):
    forward, back = make_scenario(name), make_scenario(name, swap=True)
    assert back.start[:2] == forward.goal[:2] and back.goal[:2] == forward.start[:2]
    assert back.swapped and not forward.swapped
    assert wrap_angle(back.start[2] - forward.goal[2]) == pytest.approx(math.pi)


def test_unknown_case_is_rejected():
    with pytest.raises(ValueError, match="c5"):
        make_scenario("c5")


def test_shipped_map_files_equal_a_fresh_build(tmp_path, maze):
    fresh = save_maze_map(tmp_path)
    assert fresh.read_text() == SHIPPED_MAP.read_text()
    assert fresh.with_suffix(".pgm").read_bytes() == SHIPPED_MAP.with_suffix(".pgm").read_bytes()
    shipped = load_map(SHIPPED_MAP)
    assert np.array_equal(shipped.data, maze.data)
    assert (shipped.resolution, shipped.origin_x, shipped.origin_y) == (0.05, 0.0, 0.0)


@pytest.mark.parametrize("scenario", ["c2", "train"])
def test_render_writes_sane_pngs(tmp_path, capsys, scenario):
    assert main(["render", "--scenario", scenario, "--steps", "2", "--out", str(tmp_path)]) == 0
    names = ("world", "costmap", "polar", "overview")
    printed = capsys.readouterr().out.split()
    assert printed == [str(tmp_path / f"{n}.png") for n in names]
    images = {n: cv2.imread(str(tmp_path / f"{n}.png")) for n in names}
    for img in images.values():
        assert img is not None and img.std() > 10  # not blank
    assert images["costmap"].shape == (640, 640, 3)  # 8 m at 0.05 m, 4 px per cell
    assert images["polar"].shape == (256, 256, 3)  # 32 x 32 at 8 px
    world = images["world"]
    assert images["overview"].shape[1] > world.shape[1] * 0.8 + 2 * 480
    if scenario == "c2":
        sc = make_scenario("c2")
        assert world.shape == (12 * WORLD_SCALE, 20 * WORLD_SCALE, 3)
        col, row = int(sc.start[0] * WORLD_SCALE), int((12 - sc.start[1]) * WORLD_SCALE)
        patch = world[row - 3 : row + 4, col - 8 : col - 2].reshape(-1, 3)  # behind the arrow
        assert (patch == ROBOT[::-1]).all(axis=1).any()  # BGR on disk
