"""The RL state image: polar geometry, waypoint square, lost sight, Cartesian variants."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.costmap import LETHAL, UNKNOWN, CostmapGrid
from common.polar import ARROW_VALUE, WAYPOINT_VALUE, StateBuilder, StateParams

RES = 0.05
N = 32  # default n_angle = n_range = cart_size
MID = N // 2


def costmap_with(*boxes, origin=(-4.0, -4.0), shape=(160, 160)) -> CostmapGrid:
    """A hand-made costmap; each box is (x0, x1, y0, y1, value) in world metres, filling
    the cells whose centres lie inside."""
    data = np.zeros(shape, np.uint8)
    grid = CostmapGrid(data, RES, *origin)
    rows, cols = np.indices(shape)
    cx, cy = grid.cell_to_world(rows, cols)
    for x0, x1, y0, y1, value in boxes:
        data[(cx > x0) & (cx < x1) & (cy > y0) & (cy < y1)] = value
    return grid


def lit(channel: np.ndarray, value: int | None = None) -> set[tuple[int, int]]:
    mask = channel > 0 if value is None else channel == value
    return {(int(r), int(c)) for r, c in np.argwhere(mask)}


# The geometry the expected pixels assume, pinned against changes of the defaults.
GEOMETRY = {
    "n_range": N,
    "n_angle": N,
    "cart_size": N,
    "max_range": 4.0,
    "supersample": 4,
    "waypoint_half_size": 1,
}


def builder(kind="polar") -> StateBuilder:
    return StateBuilder(StateParams(kind=kind, **GEOMETRY))


def build(kind="polar", grid=None, pose=(0.0, 0.0, 0.0), waypoint=(1.0, 0.0)):
    sb = builder(kind)
    return sb.build(grid if grid is not None else costmap_with(), *pose, *waypoint)


# -- polar geometry --------------------------------------------------------------------


def test_obstacle_straight_ahead_lands_in_the_middle_row_at_its_distance_column():
    # Cells x in [2.0, 2.05], |y| < 0.05: distance 2 m, bearing 0.
    grid = costmap_with((2.0, 2.05, -0.05, 0.05, LETHAL))
    state = build(grid=grid)
    assert state.image.shape == (2, N, N)
    assert lit(state.image[0]) == {(MID, int(2.0 / 4.0 * N))}  # row 16, column 16
    assert state.image[0, MID, 16] == LETHAL


@pytest.mark.parametrize(
    ("obstacle", "yaw", "row"),
    [
        ((-0.05, 0.05, 2.0, 2.05), 0.0, MID + N // 4),  # +y, robot facing +x: left
        ((-0.05, 0.05, -2.05, -2.0), 0.0, MID - N // 4),  # -y: right
        ((-2.05, -2.0, -0.05, 0.05), math.pi / 2, MID + N // 4),  # facing +y, -x is left
        ((-0.05, 0.05, 2.0, 2.05), math.pi / 2, MID),  # facing +y: straight ahead
        ((-2.05, -2.0, -0.05, 0.05), 0.0, 0),  # behind: +-180 deg is row 0
    ],
)
def test_rows_increase_counter_clockwise_relative_to_the_yaw(obstacle, yaw, row):
    grid = costmap_with((*obstacle, LETHAL))
    assert lit(build(grid=grid, pose=(0.0, 0.0, yaw)).image[0]) == {(row, 16)}


def test_each_pixel_holds_the_maximum_cost_of_its_patch():
    # Column 16 of the middle row holds a 100 and a 200 cell; column 24 only a 100 cell.
    grid = costmap_with(
        (2.0, 2.05, -0.05, 0.0, 100),
        (2.05, 2.1, 0.0, 0.05, 200),
        (3.0, 3.05, -0.05, 0.05, 100),
    )
    image = build(grid=grid).image[0]
    assert image[MID, 16] == 200
    assert image[MID, 24] == 100
    assert lit(image) == {(MID, 16), (MID, 24)}


def test_unknown_space_is_drawn_as_an_obstacle():
    grid = costmap_with((1.0, 1.05, -0.05, 0.05, UNKNOWN))
    image = build(grid=grid).image[0]
    assert lit(image) == {(MID, 8)}
    assert image[MID, 8] == LETHAL


@pytest.mark.parametrize("yaw", [0.0, 0.01, 0.03, 0.05, -0.07])
def test_a_one_cell_obstacle_at_the_edge_of_range_is_not_lost_between_samples(yaw):
    # At 3.9 m one angular bin spans 0.77 m, fifteen cells: only dense enough samples see
    # a single 5 cm cell there.
    grid = costmap_with((3.9, 3.95, 0.0, 0.05, LETHAL))
    assert lit(build(grid=grid, pose=(0.0, 0.0, yaw)).image[0]) == {(MID, 31)}


def _pixels_touching_cell(x0: float, y0: float, yaw: float) -> set[tuple[int, int]]:
    """Polar pixels of a dense set of points covering the cell [x0, x0+RES] x [y0, y0+RES]."""
    t = np.linspace(0.0, RES, 41)
    px, py = np.meshgrid(x0 + t, y0 + t)
    rho = np.hypot(px, py).ravel()
    phi = np.arctan2(py, px).ravel() - yaw
    dphi = 2 * math.pi / N
    rows = np.floor(phi / dphi + 0.5).astype(int) % N + MID
    cols = np.floor(rho / 4.0 * N).astype(int)
    keep = cols < N
    return {(int(r) % N, int(c)) for r, c in zip(rows[keep], cols[keep], strict=True)}


def test_any_single_cell_appears_and_only_in_pixels_it_overlaps():
    rng = np.random.default_rng(7)
    sb = builder()
    checked = 0
    while checked < 120:
        row, col = rng.integers(0, 160, 2)
        x0, y0 = -4.0 + col * RES, -4.0 + row * RES
        corners = [math.hypot(x0 + a, y0 + b) for a in (0, RES) for b in (0, RES)]
        if max(corners) >= 3.99 or min(corners) < 0.1:
            continue
        yaw = float(rng.uniform(-math.pi, math.pi))
        data = np.zeros((160, 160), np.uint8)
        data[row, col] = LETHAL
        got = lit(sb.build(CostmapGrid(data, RES, -4.0, -4.0), 0.0, 0.0, yaw, 1.0, 0.0).image[0])
        assert got, (row, col, yaw)
        assert got <= _pixels_touching_cell(x0, y0, yaw), (row, col, yaw)
        checked += 1


def test_the_image_does_not_depend_on_where_the_costmap_window_starts():
    box = (1.2, 1.5, 0.4, 0.9, LETHAL)
    a = build(grid=costmap_with(box), pose=(0.1, -0.2, 0.7)).image
    b = build(grid=costmap_with(box, origin=(-4.35, -3.65)), pose=(0.1, -0.2, 0.7)).image
    assert a[0].any()
    np.testing.assert_array_equal(a, b)


# -- waypoint --------------------------------------------------------------------------


def test_waypoint_square_is_drawn_around_its_polar_pixel():
    state = build(waypoint=(1.0, 0.0))  # 1 m ahead: column int(1 / 4 * 32) = 8
    assert state.waypoint_pixel == (MID, 8)
    assert not state.lost_sight
    assert lit(state.image[1], WAYPOINT_VALUE) == {(r, c) for r in (15, 16, 17) for c in (7, 8, 9)}
    assert lit(state.image[1]) == lit(state.image[1], WAYPOINT_VALUE)


def test_waypoint_at_45_degrees_and_3_m():
    wx, wy = 3.0 * math.cos(math.pi / 4), 3.0 * math.sin(math.pi / 4)
    state = build(waypoint=(wx, wy))
    assert state.waypoint_pixel == (MID + 4, 24)  # pi/4 is 4 bins of 2*pi/32


def test_waypoint_square_wraps_around_the_angle_rows_and_clips_at_the_robot():
    state = build(pose=(0.0, 0.0, 0.0), waypoint=(-0.05, 0.0))  # behind, 5 cm away
    assert state.waypoint_pixel == (0, 0)
    assert lit(state.image[1]) == {(r, c) for r in (31, 0, 1) for c in (0, 1)}


def test_lost_sight_once_the_waypoint_is_beyond_max_range():
    inside = build(waypoint=(3.99, 0.0))
    assert not inside.lost_sight
    assert inside.waypoint_pixel == (MID, 31)
    for far in ((4.0, 0.0), (0.0, -6.0)):
        state = build(waypoint=far)
        assert state.lost_sight
        assert state.waypoint_pixel is None
        assert not state.image[1].any()


# -- Cartesian variants ----------------------------------------------------------------


def _disc_box(cx: float, cy: float, half: float = 0.06):
    return (cx - half, cx + half, cy - half, cy + half, LETHAL)


@pytest.mark.parametrize("yaw", [0.0, 0.6, math.pi / 2, 2.5, -2.0])
def test_cart_rotated_shows_an_obstacle_ahead_above_the_centre_whatever_the_yaw(yaw):
    # 2 m ahead is up by 2 m: rows floor((4 - 2 -+ 0.06) / 0.25) = 7, 8; columns 15, 16.
    grid = costmap_with(_disc_box(2.0 * math.cos(yaw), 2.0 * math.sin(yaw)))
    got = lit(build("cart_rotated", grid=grid, pose=(0.0, 0.0, yaw)).image[0])
    assert got
    assert got <= {(7, 15), (7, 16), (8, 15), (8, 16)}


@pytest.mark.parametrize("kind", ["cart_arrow", "cart_channel"])
@pytest.mark.parametrize("yaw", [0.0, 1.0, -2.5])
def test_world_aligned_variants_keep_world_east_to_the_right(kind, yaw):
    grid = costmap_with(_disc_box(2.0, 0.0))
    got = lit(build(kind, grid=grid, pose=(0.0, 0.0, yaw)).image[0])
    assert got
    assert got <= {(15, 23), (15, 24), (16, 23), (16, 24)}


def test_cart_rotated_waypoint_ahead_is_straight_up():
    state = build("cart_rotated", pose=(0.0, 0.0, math.pi / 2), waypoint=(0.1, 2.1))
    assert state.waypoint_pixel == (7, 16)  # 0.1 m to the right: column 16; 2.1 m up: row 7
    state = build("cart_rotated", pose=(0.0, 0.0, 0.0), waypoint=(0.0, 4.5))
    assert state.lost_sight


def test_cart_arrow_points_along_the_yaw():
    east = lit(build("cart_arrow", waypoint=(9.0, 9.0)).image[1], ARROW_VALUE)
    assert {(16, 16), (16, 25)} <= east  # centre to centre + 0.3 * 32 px
    assert all(c >= 16 and 12 <= r <= 20 for r, c in east)
    north = lit(build("cart_arrow", pose=(0.0, 0.0, math.pi / 2), waypoint=(9.0, 9.0)).image[1])
    assert {(16, 16), (6, 16)} <= north  # image up is world +y
    assert all(r <= 16 and 12 <= c <= 20 for r, c in north)


@pytest.mark.parametrize(
    ("yaw", "value"),
    # round((yaw + pi) / (2 pi) * 255), yaw wrapped first
    [(0.0, 128), (math.pi / 2, 191), (-math.pi / 2, 64), (0.5 + 2 * math.pi, 148)],
)
def test_cart_channel_orientation_channel_encodes_the_yaw(yaw, value):
    state = build("cart_channel", pose=(0.0, 0.0, yaw))
    assert state.image.shape == (3, N, N)
    assert (state.image[2] == value).all()


def test_cartesian_one_cell_obstacle_is_seen_at_a_corner_of_the_window():
    grid = costmap_with((3.7, 3.75, 3.7, 3.75, LETHAL))
    assert lit(build("cart_arrow", grid=grid).image[0]) == {(1, 30)}


def test_cost_gamma_spreads_inflated_costs_and_keeps_free_inscribed_and_lethal():
    # An inflation gradient (212..252) beside an inscribed and a lethal cell block.
    grid = costmap_with(
        (0.5, 1.0, -0.2, 0.2, 212),
        (1.0, 1.5, -0.2, 0.2, 252),
        (1.5, 2.0, -0.2, 0.2, 253),
        (2.0, 2.5, -0.2, 0.2, LETHAL),
        (-1.5, -1.0, -0.2, 0.2, UNKNOWN),
    )
    plain = StateBuilder(StateParams()).obstacle_channel(grid, 0.0, 0.0, 0.0)
    steep = StateBuilder(StateParams(cost_gamma=10.0)).obstacle_channel(grid, 0.0, 0.0, 0.0)
    assert set(np.unique(plain)) == {0, 212, 252, 253, LETHAL}
    expected = {0: 0, 212: round(252 * (212 / 252) ** 10), 252: 252, 253: 253, LETHAL: LETHAL}
    for value, mapped in expected.items():
        assert (steep[plain == value] == mapped).all(), value
    assert expected[212] < 60  # 0.33 m beyond the inscribed radius reads well below 253
