"""The layered costmap: inflation, marking, ray-trace clearing, rolling, static and unknown."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from common.costmap import (
    INSCRIBED,
    LETHAL,
    UNKNOWN,
    CostmapGrid,
    CostmapParams,
    LayeredCostmap,
    inflate,
)
from common.grid import OCCUPIED, OccupancyGrid
from common.grid import UNKNOWN as MAP_UNKNOWN

RES = 0.05
BEAMS = 720
ANGLE_MIN = -math.pi
INC = 2 * math.pi / BEAMS
AHEAD = BEAMS // 2  # angle 0
X0 = Y0 = 0.025  # a cell centre: the robot sits in window cell (80, 80), origin (-4, -4)

# The values the hand computations assume, pinned against changes of the defaults.
BASE = {
    "width_m": 8.0,
    "height_m": 8.0,
    "resolution": RES,
    "footprint_length": 0.42,
    "footprint_width": 0.33,  # r_inscribed = 0.165
    "inflation_radius": 0.5,
    "cost_scaling_factor": 0.5,
    "obstacle_range": 4.0,
    "raytrace_range": 4.5,
    "inf_is_valid": True,
    "track_unknown_space": False,
}
# No inflation (inscribed radius below a cell): the master grid shows the raw layers.
RAW = {"footprint_length": 0.01, "footprint_width": 0.01, "inflation_radius": 0.0}


def params(**overrides) -> CostmapParams:
    return CostmapParams(**{**BASE, **overrides})


def beam(angle: float) -> int:
    return int(round((angle - ANGLE_MIN) / INC)) % BEAMS


def scan(fill: float = math.inf, **by_index: float) -> np.ndarray:
    """A 720-beam full-circle scan; keyword ``b<i>`` sets beam i."""
    ranges = np.full(BEAMS, fill, np.float64)
    for key, value in by_index.items():
        ranges[int(key[1:])] = value
    return ranges


def update(cm: LayeredCostmap, ranges, x=X0, y=Y0, yaw=0.0):
    return cm.update(ranges, ANGLE_MIN, INC, 0.05, 8.0, x, y, yaw)


def lethal_cells(grid) -> set[tuple[int, int]]:
    return {(int(r), int(c)) for r, c in np.argwhere(grid.data == LETHAL)}


# -- inflation -------------------------------------------------------------------------


@pytest.mark.parametrize("k", [0.5, 10.0])
def test_inflation_follows_the_costmap_2d_formula(k):
    p = params(cost_scaling_factor=k)
    lethal = np.zeros((41, 41), bool)
    lethal[20, 20] = True
    cost = inflate(lethal, p)
    assert cost[20, 20] == LETHAL
    for dr, dc in [(0, 1), (2, 0), (0, -3), (2, 2)]:  # 0.05 .. 0.15 m, all <= 0.165 m
        assert cost[20 + dr, 20 + dc] == INSCRIBED
    for dr, dc in [(0, 4), (-5, 0), (3, 4), (0, 6), (6, 6), (0, 9), (7, 7)]:
        d = math.hypot(dr, dc) * RES  # 0.2 .. 0.495 m
        expected = 252 * math.exp(-k * (d - p.inscribed_radius))
        assert abs(int(cost[20 + dr, 20 + dc]) - math.floor(expected)) <= 1, (dr, dc)
    for dr, dc in [(0, 11), (8, 7), (12, 0), (20, 20)]:  # beyond 0.5 m
        assert cost[20 + dr, 20 + dc] == 0


def test_inflation_hand_computed_values():
    lethal = np.zeros((41, 41), bool)
    lethal[20, 20] = True
    sharp = inflate(lethal, params(cost_scaling_factor=10.0))
    assert sharp[20, 24] == 177  # 252 * exp(-10 * 0.035) = 177.58
    assert sharp[20, 26] == 65  # 252 * exp(-10 * 0.135) = 65.33
    assert sharp[17, 24] == 107  # d = 0.25: 252 * exp(-0.85) = 107.7
    assert inflate(lethal, params())[20, 24] == 247  # k = 0.5: 247.63


def test_inflation_takes_the_nearest_obstacle():
    lethal = np.zeros((41, 41), bool)
    lethal[20, 9] = lethal[20, 31] = True
    cost = inflate(lethal, params(cost_scaling_factor=10.0))
    assert cost[20, 13] == cost[20, 27] == 177  # 0.2 m from the nearer one
    assert cost[20, 20] == 0  # 0.55 m from both
    assert not inflate(np.zeros((5, 5), bool), params()).any()


def euclidean_inflation(lethal: np.ndarray, p: CostmapParams) -> np.ndarray:
    """costmap_2d's inflation from the exact Euclidean distance of every cell, cell by
    cell: the definition the fast inflation must reproduce."""
    free = (~lethal).astype(np.uint8)
    if free.all():
        return np.zeros(lethal.shape, np.uint8)
    cells = cv2.distanceTransform(free, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)  # float32
    r_ins, r_inf = p.inscribed_radius, p.inflation_radius
    d = np.floor(cells * np.float32(16)).astype(np.float64) / 16 * p.resolution  # 1/16 cells
    decay = np.floor(252 * np.exp(-p.cost_scaling_factor * np.maximum(d - r_ins, 0.0)))
    cost = np.where(d <= r_inf, decay, 0.0)
    cost[d > max(r_inf, r_ins)] = 0
    cost[d <= r_ins] = INSCRIBED
    cost[lethal] = LETHAL
    return cost.astype(np.uint8)


@pytest.mark.parametrize(
    ("inflation_radius", "resolution", "k"),
    [(0.5, 0.05, 0.5), (0.5, 0.05, 10.0), (0.3, 0.1, 3.0), (0.8, 0.05, 0.5), (1.2, 0.025, 1.0)],
)
def test_inflation_equals_the_euclidean_definition_on_random_grids(inflation_radius, resolution, k):
    """Within reach of a few dozen cells inflation is computed from bounded squared
    distances, beyond that (1.2 m at 2.5 cm) from the full distance transform: both give
    the costs of the exact Euclidean distance, cell for cell."""
    p = params(inflation_radius=inflation_radius, resolution=resolution, cost_scaling_factor=k)
    rng = np.random.default_rng(7)
    for _ in range(20):
        shape = (int(rng.integers(1, 120)), int(rng.integers(1, 120)))
        lethal = rng.random(shape) < rng.choice([0.001, 0.02, 0.3])
        if rng.random() < 0.5:  # a wall, as scans mark them
            lethal[int(rng.integers(shape[0])), :] = True
        np.testing.assert_array_equal(inflate(lethal, p), euclidean_inflation(lethal, p))


# -- marking ---------------------------------------------------------------------------


def test_hits_are_marked_within_obstacle_range_and_not_beyond():
    cm = LayeredCostmap(params(obstacle_range=2.5, **RAW))
    left = beam(math.pi / 2)
    grid = update(cm, scan(b360=2.42, b180=2.62, **{f"b{left}": 1.0}))
    assert cm.origin == pytest.approx((-4.0, -4.0))
    # Ahead at 2.42 m: x = 2.445 -> column floor(6.445 / 0.05) = 128. Right (beam 180) at
    # 2.62 m is beyond 2.5 m: cleared up to it but not marked. Left at 1 m: row 100.
    assert lethal_cells(grid) == {(80, 128), (100, 80)}
    assert grid.cost_at(X0 + 2.42, Y0) == LETHAL


def test_marked_obstacle_is_inflated_in_the_master_grid():
    cm = LayeredCostmap(params())
    grid = update(cm, scan(b360=2.02))  # hit cell (80, 120)
    assert grid.data[80, 120] == LETHAL
    assert grid.data[80, 117] == INSCRIBED  # 0.15 m
    assert grid.data[80, 116] == 247  # 0.2 m, k = 0.5
    assert grid.data[80, 109] == 0  # 0.55 m


# -- clearing --------------------------------------------------------------------------


def test_a_later_ray_through_a_marked_cell_clears_it():
    cm = LayeredCostmap(params(**RAW))
    diag = beam(math.pi / 4)
    grid = update(cm, scan(b360=2.02, **{f"b{diag}": 1.5}))
    ahead, oblique = (80, 120), (101, 101)  # 1.5 m at 45 deg: 1.06 m = 21 cells each way
    assert lethal_cells(grid) == {ahead, oblique}
    grid = update(cm, scan(b360=3.02, **{f"b{diag}": 3.0}))
    assert grid.data[ahead] == 0
    assert grid.data[oblique] == 0
    assert lethal_cells(grid) == {(80, 140), (122, 122)}


def test_a_cell_behind_a_hit_is_not_cleared():
    cm = LayeredCostmap(params(**RAW))
    ten = beam(math.radians(10))
    grid = update(cm, scan(b360=3.02, **{f"b{ten}": 1.5}))
    behind, in_front = (80, 140), (85, 110)  # 1.5 m at 10 deg: (0.285, 1.502) from -4
    assert lethal_cells(grid) == {behind, in_front}
    # A wall at x = 2.0 m (robot frame) over +-30 deg hides the obstacle behind it.
    wall = scan()
    for i in range(beam(-math.pi / 6), beam(math.pi / 6) + 1):
        wall[i] = 2.0 / math.cos(ANGLE_MIN + i * INC)
    grid = update(cm, wall)
    assert grid.data[behind] == LETHAL
    assert grid.data[in_front] == 0
    assert grid.data[80, 120] == LETHAL  # the wall: x = 2.025 -> column 120


def test_clearing_reaches_the_cell_before_each_hit_symmetrically():
    # Unknown tracking shows exactly which cells the rays swept (the rest stays 255).
    cm = LayeredCostmap(params(track_unknown_space=True, **RAW))
    grid = update(cm, scan(1.0))  # a ring at 1 m = 20 cells from the robot's cell centre
    for hit in [(80, 100), (80, 60), (100, 80), (60, 80)]:
        assert grid.data[hit] == LETHAL
    for before in [(80, 99), (80, 61), (99, 80), (61, 80)]:  # as costmap_2d: up to the hit
        assert grid.data[before] == 0
    for outside in [(80, 102), (80, 58), (102, 80), (58, 80), (0, 0)]:
        assert grid.data[outside] == UNKNOWN
    swept = grid.data == 0
    # Mirror about the robot's cell (80): cell i <-> 160 - i.
    mirrored = np.zeros_like(swept)
    mirrored[1:, 1:] = swept[1:, 1:][::-1, ::-1]
    np.testing.assert_array_equal(swept, mirrored)
    np.testing.assert_array_equal(swept, swept.T)


def test_nan_beams_neither_mark_nor_clear():
    cm = LayeredCostmap(params(**RAW))
    update(cm, scan(b360=2.02))
    grid = update(cm, scan(math.nan))
    assert lethal_cells(grid) == {(80, 120)}
    # NaNs over +-10 deg ahead, free space elsewhere: the obstacle ahead survives.
    ranges = scan()
    ranges[beam(-0.17) : beam(0.17) + 1] = math.nan
    grid = update(cm, ranges)
    assert lethal_cells(grid) == {(80, 120)}


@pytest.mark.parametrize(("inf_is_valid", "survives"), [(True, False), (False, True)])
def test_inf_beams_clear_only_when_inf_is_valid(inf_is_valid, survives):
    cm = LayeredCostmap(params(inf_is_valid=inf_is_valid, **RAW))
    update(cm, scan(b360=2.02))
    grid = update(cm, scan(math.inf))
    assert (grid.data[80, 120] == LETHAL) == survives
    assert lethal_cells(grid) == ({(80, 120)} if survives else set())


def test_raytrace_range_limits_clearing():
    cm = LayeredCostmap(params(raytrace_range=1.5, **RAW))
    update(cm, scan(b360=2.02))
    grid = update(cm, scan(math.inf))  # clears to 1.45 m only
    assert grid.data[80, 120] == LETHAL


def test_out_of_range_readings_are_not_marked():
    cm = LayeredCostmap(params(**RAW))
    grid = update(cm, scan(b360=0.01, b180=9.0))  # below range_min, above range_max
    assert lethal_cells(grid) == set()


# -- rolling window --------------------------------------------------------------------


def test_rolling_keeps_an_obstacle_at_its_world_position():
    cm = LayeredCostmap(params(**RAW))
    grid = update(cm, scan(b360=2.02))  # world (2.045, 0.025)
    assert lethal_cells(grid) == {(80, 120)}
    x, y = X0 + 0.37, Y0 - 0.23  # 7.4 cells right, 4.6 cells down
    grid = update(cm, scan(math.nan), x=x, y=y, yaw=1.0)
    # The window's lower-left cell moved by (floor(-0.205 / 0.05), floor(0.395 / 0.05)).
    assert cm.origin == pytest.approx((-4.0 + 7 * RES, -4.0 - 5 * RES))
    assert lethal_cells(grid) == {(85, 113)}
    assert grid.cost_at(2.045, 0.025) == LETHAL
    row, col = grid.world_to_cell(2.045, 0.025)
    assert (int(row), int(col)) == (85, 113)


def test_an_obstacle_that_left_the_window_is_forgotten():
    cm = LayeredCostmap(params(**RAW))
    update(cm, scan(b360=2.02))
    update(cm, scan(math.nan), x=-5.0)  # 2.045 m is now 7 m away, outside the 8 m window
    grid = update(cm, scan(math.nan))
    assert lethal_cells(grid) == set()


def test_cells_rolled_in_are_unknown_when_tracking_unknown():
    cm = LayeredCostmap(params(track_unknown_space=True, **RAW))
    update(cm, scan(1.0))
    grid = update(cm, scan(math.nan), x=X0 + 1.0)  # 20 cells to the right
    assert grid.data[80, 40] == LETHAL  # the ring's left end (was column 60)
    assert grid.data[80, 41] == 0  # swept before (was column 61)
    assert (grid.data[:, 140:] == UNKNOWN).all()  # new columns


# -- static layer ----------------------------------------------------------------------


def _map(origin=(-5.02, -4.97), fill=0) -> OccupancyGrid:
    data = np.full((200, 200), fill, np.int8)
    return OccupancyGrid(data, RES, *origin)


def test_static_map_obstacles_are_lethal_inflated_and_not_cleared_by_rays():
    static = _map()
    static.data[110:114, 120:124] = OCCUPIED  # a 0.2 m box
    box_x, box_y = static.cell_to_world(*np.nonzero(static.data == OCCUPIED))
    cm = LayeredCostmap(params(), static)
    grid = update(cm, scan(math.inf))  # every ray clears the obstacle layer
    # The window snaps to the map's lattice: its origin is a whole number of cells away.
    offset = (np.array(cm.origin) - (static.origin_x, static.origin_y)) / RES
    np.testing.assert_allclose(offset, np.round(offset), atol=1e-9)
    assert (grid.cost_at(box_x, box_y) == LETHAL).all()
    assert int((grid.data == LETHAL).sum()) == 16
    ex, ey = static.cell_to_world(111, 126)  # 3 cells right of the box: 0.15 m
    assert grid.cost_at(ex, ey) == INSCRIBED
    ex, ey = static.cell_to_world(111, 136)  # 13 cells: 0.65 m
    assert grid.cost_at(ex, ey) == 0


def test_static_occupancy_threshold():
    static = _map()
    static.data[100, 100] = 64
    static.data[100, 110] = 65
    grid = update(LayeredCostmap(params(**RAW), static), scan(math.nan))
    assert int((grid.data == LETHAL).sum()) == 1
    assert grid.cost_at(*static.cell_to_world(100, 110)) == LETHAL


# -- unknown space ---------------------------------------------------------------------


def test_untracked_unknown_is_free():
    cm = LayeredCostmap(params(**RAW))
    assert not update(cm, scan(math.nan)).data.any()
    static = _map(fill=MAP_UNKNOWN)
    grid = update(LayeredCostmap(params(**RAW), static), scan(math.nan))
    assert not grid.data.any()


def test_tracked_unknown_without_a_map_is_revealed_by_the_scan_only():
    cm = LayeredCostmap(params(track_unknown_space=True))
    grid = update(cm, scan(math.nan))
    assert (grid.data == UNKNOWN).mean() > 0.99  # nothing seen yet
    grid = update(cm, scan(1.0))
    assert grid.data[80, 80] == 0
    assert grid.data[80, 100] == LETHAL
    assert grid.data[80, 102] == INSCRIBED  # inflation >= inscribed shows through unknown
    assert grid.data[80, 104] == UNKNOWN  # 0.2 m: would be 247 but was never seen
    assert abs(int(grid.data[80, 94]) - 235) <= 1  # inside: 252 * exp(-0.5 * 0.135) = 235.5
    reset = LayeredCostmap(params(track_unknown_space=True))
    update(reset, scan(1.0))
    reset.reset()
    assert (update(reset, scan(math.nan)).data == UNKNOWN).mean() > 0.99


def test_tracked_unknown_with_a_map_merges_as_costmap_2d():
    static = _map(origin=(-5.0, -5.0))
    static.data[:, 100:] = MAP_UNKNOWN  # x >= 0 is unmapped
    cm = LayeredCostmap(params(track_unknown_space=True, **RAW), static)
    grid = update(cm, scan(math.nan))  # nothing seen: the map alone
    assert grid.cost_at(-1.0, 0.0) == 0  # mapped free, though unseen by the scan
    assert grid.cost_at(1.0, 0.0) == UNKNOWN
    grid = update(cm, scan(2.0))  # the scan reveals the unmapped half up to 2 m
    assert grid.cost_at(1.0, 0.0) == 0
    assert grid.cost_at(3.0, 0.0) == UNKNOWN
    assert grid.cost_at(-3.0, 0.0) == 0


def test_cost_at_reads_cells_inside_and_the_outside_value_beyond_every_edge():
    data = np.arange(12, dtype=np.uint8).reshape(3, 4)
    grid = CostmapGrid(data, 0.5, -1.0, 2.0)
    xs, ys = grid.cell_to_world(np.array([0, 2, 1]), np.array([0, 3, 2]))
    np.testing.assert_array_equal(grid.cost_at(xs, ys), [0, 11, 6])
    beyond_x = [-1.01, 1.0, -50.0, 50.0, 0.0, 0.0]  # left, right (x = 1.0 is cell 4), far
    beyond_y = [2.5, 2.5, 2.5, 2.5, 1.99, 3.5]  # and below, above (y = 3.5 is row 3)
    out = grid.cost_at(np.array(beyond_x), np.array(beyond_y), outside=UNKNOWN)
    np.testing.assert_array_equal(out, [UNKNOWN] * 6)
    assert grid.cost_at(np.zeros((2, 3)) - 0.9, np.full((2, 3), 2.1)).shape == (2, 3)
