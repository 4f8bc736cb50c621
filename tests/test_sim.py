"""The simulator: LiDAR ray casting, drive kinematics, collisions, moving obstacles, maps."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.grid import FREE, OCCUPIED, UNKNOWN, MapFormatError, OccupancyGrid, load_map, save_map
from common.robot import DriveLimits, Footprint, LidarParams
from sim.kinematics import RobotState, integrate_arc, step
from sim.lidar import Lidar
from sim.shapes import fill_disc
from sim.world import MovingObstacle, World

# Parameters the hand computations assume, pinned against changes of the defaults.
SENSOR = {"fov": 2 * math.pi, "range_min": 0.05, "range_max": 8.0, "range_noise_std": 0.0}
LIMITS = DriveLimits(v_max=0.5, v_min=-0.3, w_max=1.2, acc_v=1.0, acc_w=3.0, dec_v=1.5)
JACKAL = Footprint(length=0.42, width=0.33)


def lidar_params(**overrides) -> LidarParams:
    return LidarParams(**{**SENSOR, **overrides})


# -- LiDAR -----------------------------------------------------------------------------


def boxes_grid(boxes, size=10.0, res=0.05) -> np.ndarray:
    """Boolean grid (origin 0, 0) with cell-aligned boxes (x0, x1, y0, y1) filled."""
    n = int(round(size / res))
    occ = np.zeros((n, n), bool)
    for x0, x1, y0, y1 in boxes:
        occ[
            int(round(y0 / res)) : int(round(y1 / res)), int(round(x0 / res)) : int(round(x1 / res))
        ] = True
    return occ


def ray_box_distance(sx, sy, angle, boxes) -> float:
    """Nearest intersection of a ray with axis-aligned boxes (slab method); inf if none."""
    dx, dy = math.cos(angle), math.sin(angle)
    best = math.inf
    for x0, x1, y0, y1 in boxes:
        t_near, t_far = -math.inf, math.inf
        for s, d, lo, hi in ((sx, dx, x0, x1), (sy, dy, y0, y1)):
            if abs(d) < 1e-12:
                if not lo <= s <= hi:
                    break
                continue
            a, b = (lo - s) / d, (hi - s) / d
            t_near, t_far = max(t_near, min(a, b)), min(t_far, max(a, b))
        else:
            if t_near <= t_far and t_far > 0:
                best = min(best, max(t_near, 0.0))
    return best


def test_lidar_matches_analytic_distances_to_walls_and_corners():
    # An inner corner (walls x >= 7, y >= 8) and a box whose convex corner faces the sensor.
    boxes = [(7.0, 10.0, 0.0, 10.0), (0.0, 10.0, 8.0, 10.0), (4.0, 5.0, 2.0, 3.0)]
    occ = boxes_grid(boxes)
    lidar = Lidar(lidar_params(beams=720))
    sx, sy, yaw = 5.52, 5.03, 0.3
    ranges = lidar.cast(occ, 0.05, (0.0, 0.0), sx, sy, yaw)

    # Rays that graze a silhouette corner are left out: a raster can miss a 1 mm clip.
    def analytic(a):
        d = ray_box_distance(sx, sy, yaw + a, boxes)
        return np.inf if d > 8.0 else d

    expected = np.array([analytic(a) for a in lidar.angles])
    near = np.array([[analytic(a - 0.004), analytic(a + 0.004)] for a in lidar.angles])
    smooth = np.isclose(near, expected[:, None], rtol=0.0, atol=0.05).all(axis=1)
    assert smooth.sum() > 680
    finite = np.isfinite(expected) & smooth
    np.testing.assert_array_equal(np.isfinite(ranges[smooth]), finite[smooth])
    np.testing.assert_allclose(ranges[finite], expected[finite], atol=0.01)
    # Spot checks by hand: the wall ahead (x = 7) and the inner corner (7, 8).
    ahead = int(np.argmin(np.abs(lidar.angles + yaw)))  # world angle 0
    assert ranges[ahead] == pytest.approx(7.0 - sx, abs=0.01)
    to_corner = math.atan2(8.0 - sy, 7.0 - sx) - yaw
    i = int(np.argmin(np.abs(lidar.angles - to_corner)))
    assert ranges[i] == pytest.approx(math.hypot(7.0 - sx, 8.0 - sy), abs=0.02)


def test_lidar_matches_the_analytic_distance_to_a_disc():
    res, size = 0.005, 6.0  # a fine grid, so the rasterised disc is within 5 mm of round
    n = int(size / res)
    grid = OccupancyGrid(np.zeros((n, n), np.int8), res)
    cx, cy, r = 4.0, 3.0, 0.8
    fill_disc(grid, cx, cy, r)
    lidar = Lidar(lidar_params(beams=360, range_max=5.0))
    sx, sy = 1.5, 3.2
    ranges = lidar.cast(grid.occupied(), res, (0.0, 0.0), sx, sy, 0.0)
    dist = math.hypot(cx - sx, cy - sy)
    bearing = math.atan2(cy - sy, cx - sx)
    checked = 0
    for a, got in zip(lidar.angles, ranges, strict=True):
        off = math.sin(a - bearing) * dist
        if math.cos(a - bearing) <= 0 or abs(off) > r - 0.05:  # misses, or grazes the rim
            continue
        expected = dist * math.cos(a - bearing) - math.sqrt(r * r - off * off)
        assert got == pytest.approx(expected, abs=0.01)
        checked += 1
    assert checked >= 30


def test_lidar_reads_inf_when_nothing_is_in_range():
    occ = boxes_grid([(9.5, 10.0, 0.0, 10.0)], size=20.0)  # a wall 9 m away
    lidar = Lidar(lidar_params(beams=90, range_max=8.0))
    assert np.isinf(lidar.cast(occ, 0.05, (0.0, 0.0), 0.5, 5.0, 0.0)).all()
    ranges = Lidar(lidar_params(beams=90, range_max=9.5)).cast(occ, 0.05, (0.0, 0.0), 0.5, 5.0, 0.0)
    assert ranges[45] == pytest.approx(9.0, abs=0.01)  # angle 0 with range_max 9.5


def test_lidar_beam_angles_and_field_of_view():
    full = lidar_params(beams=360)
    assert full.angle_min == pytest.approx(-math.pi)
    assert full.angle_increment == pytest.approx(2 * math.pi / 360)
    assert full.angle_max == pytest.approx(math.pi - 2 * math.pi / 360)  # no duplicate beam
    front = lidar_params(beams=181, fov=math.pi)
    assert front.angle_min == pytest.approx(-math.pi / 2)
    assert front.angle_increment == pytest.approx(math.pi / 180)
    assert front.angle_max == pytest.approx(math.pi / 2)
    lidar = Lidar(front)
    np.testing.assert_allclose(lidar.angles[[0, 90, 180]], [-math.pi / 2, 0.0, math.pi / 2])
    # A box 2 m to the world's +y: for a robot facing +y it is straight ahead (beam 90);
    # facing -y it is behind, outside the half-circle field of view.
    occ = boxes_grid([(4.0, 6.0, 7.0, 7.5)])
    ahead = lidar.cast(occ, 0.05, (0.0, 0.0), 5.0, 5.0, math.pi / 2)
    assert ahead[90] == pytest.approx(2.0, abs=0.01)
    assert np.isinf(ahead[[0, 180]]).all()
    assert np.isinf(lidar.cast(occ, 0.05, (0.0, 0.0), 5.0, 5.0, -math.pi / 2)).all()
    # Facing +x it is on the left: beam 180 (+90 deg).
    left = lidar.cast(occ, 0.05, (0.0, 0.0), 5.0, 5.0, 0.0)
    assert left[180] == pytest.approx(2.0, abs=0.01)


def test_lidar_noise_is_seeded_and_unbiased():
    occ = boxes_grid([(7.0, 10.0, 0.0, 10.0)])
    lidar = Lidar(lidar_params(beams=720, fov=0.2, range_noise_std=0.02))
    a = lidar.cast(occ, 0.05, (0.0, 0.0), 5.0, 5.0, 0.0, np.random.default_rng(1))
    b = lidar.cast(occ, 0.05, (0.0, 0.0), 5.0, 5.0, 0.0, np.random.default_rng(1))
    np.testing.assert_array_equal(a, b)
    err = a - 2.0 / np.cos(lidar.angles)
    assert abs(err.mean()) < 0.004
    assert 0.015 < err.std() < 0.025


# -- kinematics ------------------------------------------------------------------------


def test_commands_are_clipped_to_the_speed_limits():
    lim = LIMITS  # v in [-0.3, 0.5], |w| <= 1.2
    assert lim.clip_command(1.0, 2.0) == (0.5, 1.2)
    assert lim.clip_command(-1.0, -2.0) == (-0.3, -1.2)
    assert lim.clip_command(0.2, -0.4) == (0.2, -0.4)


def test_acceleration_and_deceleration_ramp_per_tick():
    lim = LIMITS  # acc_v 1.0, dec_v 1.5, acc_w 3.0
    v, w, speeds = 0.0, 0.0, []
    for _ in range(4):
        v, w = lim.ramp(v, w, 2.0, 2.0, 0.2)  # commands beyond the limits
        speeds.append((round(v, 9), round(w, 9)))
    assert speeds == [(0.2, 0.6), (0.4, 1.2), (0.5, 1.2), (0.5, 1.2)]
    v, _ = lim.ramp(0.5, 0.0, 0.0, 0.0, 0.2)  # braking at 1.5 m/s^2
    assert v == pytest.approx(0.2)
    v, _ = lim.ramp(v, 0.0, 0.0, 0.0, 0.2)
    assert v == 0.0
    v, _ = lim.ramp(0.0, 0.0, -1.0, 0.0, 0.2)  # reverse: accelerating, clipped to -0.3
    assert v == pytest.approx(-0.2)
    v, _ = lim.ramp(v, 0.0, -1.0, 0.0, 0.2)
    assert v == pytest.approx(-0.3)


def test_step_ramps_within_the_tick_and_integrates_the_substeps():
    states = step(RobotState(1.0, 2.0, 0.0), 0.5, 0.0, 0.2, LIMITS, substeps=4)
    assert [round(s.v, 9) for s in states] == [0.05, 0.1, 0.15, 0.2]
    # Each 0.05 s substep moves at its ramped speed: 0.05 * (0.05 + 0.1 + 0.15 + 0.2).
    assert states[-1].x == pytest.approx(1.0 + 0.025)
    assert states[-1].y == pytest.approx(2.0)


def test_arc_integration_is_exact_on_a_circle():
    # v = 0.5, w = 0.5: radius 1, centre (0, 1) for a start at the origin facing +x.
    x, y, yaw = integrate_arc(0.0, 0.0, 0.0, 0.5, 0.5, 2 * math.pi)  # half a turn in one go
    assert (x, y, abs(yaw)) == pytest.approx((0.0, 2.0, math.pi))
    x, y, yaw = integrate_arc(0.0, 0.0, 0.0, 0.5, 0.5, math.pi)
    assert (x, y, yaw) == pytest.approx((1.0, 1.0, math.pi / 2))
    # Many ticks at constant speed stay on the circle and close it after 4 pi seconds.
    state = RobotState(0.0, 0.0, 0.0, 0.5, 0.5)
    for _ in range(40):
        state = step(state, 0.5, 0.5, math.pi / 10, LIMITS, substeps=1)[-1]
        assert math.hypot(state.x, state.y - 1.0) == pytest.approx(1.0, abs=1e-9)
    assert (state.x, state.y, state.yaw) == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)
    assert integrate_arc(1.0, 1.0, math.pi / 2, 0.4, 0.0, 2.0) == pytest.approx(
        (1.0, 1.8, math.pi / 2)
    )


# -- collisions ------------------------------------------------------------------------


def wall_world(obstacles=None) -> World:
    grid = OccupancyGrid(np.zeros((100, 100), np.int8), 0.05)  # 5 x 5 m
    grid.data[:, 60:] = OCCUPIED  # x >= 3.0
    return World(grid, obstacles, JACKAL)


def test_footprint_collides_with_a_wall_at_its_true_extent():
    world = wall_world()
    assert not world.collides(2.7, 2.5, 0.0)  # front edge at 2.91
    assert world.collides(2.83, 2.5, 0.0)  # front edge at 3.04
    assert not world.collides(2.8, 2.5, math.pi / 2)  # sideways: half-width 0.165 -> 2.965
    assert world.collides(2.8, 2.5, math.pi / 4)  # the corner reaches 2.8 + 0.265 = 3.065
    assert world.collides(-0.1, 2.5, 0.0)  # off the map counts as a collision


def test_a_margin_grows_the_footprint_on_every_side():
    world = wall_world([MovingObstacle(3.0, 1.0, radius=0.3)])  # disc edge at x = 2.7
    assert not world.collides(2.7, 2.5, 0.0)  # front edge at 2.91: 9 cm from the wall
    assert world.collides(2.7, 2.5, 0.0, margin=0.10)
    assert not world.collides(2.7, 2.5, 0.0, margin=0.05)
    assert not world.collides(2.46, 1.0, 0.0)  # front edge 2.67: 3 cm short of the disc
    assert world.collides(2.46, 1.0, 0.0, margin=0.04)
    assert not world.collides(2.46, 1.0, 0.0, margin=0.02)


def test_footprint_collides_with_a_moving_disc_exactly():
    world = wall_world([MovingObstacle(3.0, 2.5, radius=0.3)])  # disc edge at x = 2.7
    assert not world.collides(2.48, 2.5, 0.0)  # front edge 2.69: 1 cm short
    assert world.collides(2.5, 2.5, 0.0)  # front edge 2.71: 1 cm into it
    assert not world.collides(2.5, 2.5, 0.0, discs=False)  # the grid alone: free there


def test_other_robots_are_solid_but_not_oneself():
    world = wall_world()
    world.robots = {"a": (1.0, 1.0, 0.0), "b": (2.0, 1.0, 0.0)}
    occ_a = world.occupancy(exclude_robot="a")
    assert occ_a[20, 40]  # b's centre (2.0, 1.0)
    assert not occ_a[20, 20]  # a's own centre
    assert world.collides(2.3, 1.0, 0.0, occ_a)  # b spans x 1.79 .. 2.21
    assert not world.collides(1.0, 1.0, 0.0, occ_a)


def test_footprint_points_cover_the_rectangle_edges():
    pts = Footprint(length=0.42, width=0.33).points(0.025)
    assert pts[:, 0].min() == pytest.approx(-0.21) and pts[:, 0].max() == pytest.approx(0.21)
    assert pts[:, 1].min() == pytest.approx(-0.165) and pts[:, 1].max() == pytest.approx(0.165)


# -- moving obstacles ------------------------------------------------------------------


def test_moving_obstacle_walks_its_waypoints_at_its_speed():
    ob = MovingObstacle(0.0, 0.0, speed=0.5, waypoints=[(1.0, 0.0), (1.0, 1.0)])
    track = []
    for _ in range(50):  # 5 s at 0.1 s
        ob.step(0.1, [])
        track.append((ob.x, ob.y))
    assert track[9] == pytest.approx((0.5, 0.0))  # 1 s
    assert track[19] == pytest.approx((1.0, 0.0))  # 2 s: the first waypoint
    assert track[29] == pytest.approx((1.0, 0.5))
    assert track[39] == pytest.approx((1.0, 1.0))
    assert track[-1] == (1.0, 1.0)  # stays at the last one


def test_moving_obstacle_start_delay_and_loop():
    # Steps of 1/8 s and 1/8 m are exact in binary: positions compare exactly.
    ob = MovingObstacle(0.0, 0.0, speed=1.0, waypoints=[(1.0, 0.0), (0.0, 0.0)], start_delay=1.0)
    ob.loop = True
    for _ in range(7):
        ob.step(0.125, [])
    assert (ob.x, ob.y) == (0.0, 0.0)  # still waiting at 0.875 s
    for _ in range(20):  # 2.5 s at 1 m/s: there, back, and half way out again
        ob.step(0.125, [])
    assert (ob.x, ob.y) == (0.5, 0.0)


def test_moving_obstacle_stops_in_front_of_a_robot_but_not_for_one_behind():
    ahead = MovingObstacle(0.0, 0.0, speed=0.5, waypoints=[(5.0, 0.0)], stop_distance=1.0)
    world = World(OccupancyGrid(np.zeros((10, 10), np.int8), 0.5, -2.5, -2.5), [ahead], JACKAL)
    world.robots["r"] = (1.5, 0.0, math.pi)
    for _ in range(100):
        world.step(0.125)
    # 1/16 m a tick; at x = 0.5 the robot is exactly 1 m away (not closer), so it takes
    # one more step and stops at 0.5625, 0.9375 m from the robot.
    assert ahead.x == 0.5625
    world.robots["r"] = (-1.5, 0.0, 0.0)  # now behind it: it walks on
    for _ in range(100):
        world.step(0.125)
    assert ahead.x == 5.0
    assert world.time == 25.0


# -- maps ------------------------------------------------------------------------------


def test_map_round_trip_keeps_values_resolution_and_origin(tmp_path):
    data = np.full((7, 11), FREE, np.int8)
    data[1, 2:5] = OCCUPIED
    data[5, :] = UNKNOWN
    data[6, 10] = OCCUPIED  # top-right corner: catches a missing flip
    grid = OccupancyGrid(data, 0.025, -3.2, 1.5, 0.3)
    loaded = load_map(save_map(grid, tmp_path / "maps" / "m.yaml"))
    np.testing.assert_array_equal(loaded.data, data)
    assert loaded.resolution == 0.025
    assert (loaded.origin_x, loaded.origin_y, loaded.origin_yaw) == (-3.2, 1.5, 0.3)
    assert (tmp_path / "maps" / "m.pgm").exists()


PIXELS = [0, 50, 100, 128, 200, 250, 255]


def _hand_made_map(tmp_path, negate=0, occupied=0.65, free=0.196):
    # Two rows: the first (top of the image, largest y) is PIXELS, the second all white.
    header = f"P5\n{len(PIXELS)} 2\n255\n".encode()
    (tmp_path / "hand.pgm").write_bytes(header + bytes(PIXELS) + bytes([255] * len(PIXELS)))
    (tmp_path / "hand.yaml").write_text(
        "image: hand.pgm\nresolution: 0.1\norigin: [1.0, -2.0, 0.0]\n"
        f"negate: {negate}\noccupied_thresh: {occupied}\nfree_thresh: {free}\n"
    )
    return load_map(tmp_path / "hand.yaml")


O, F, U = OCCUPIED, FREE, UNKNOWN


@pytest.mark.parametrize(
    ("negate", "occupied", "free", "expected"),
    [
        # occupancy (255 - p) / 255: 1.0, .804, .608, .498, .216, .020, 0
        (0, 0.65, 0.196, [O, O, U, U, U, F, F]),
        (0, 0.5, 0.4, [O, O, O, U, F, F, F]),
        # negate: p / 255: 0, .196 (just above 0.196), .392, .502, .784, .980, 1.0
        (1, 0.65, 0.196, [F, U, U, U, O, O, O]),
    ],
)
def test_hand_made_pgm_thresholds_and_negate(tmp_path, negate, occupied, free, expected):
    grid = _hand_made_map(tmp_path, negate, occupied, free)
    assert grid.shape == (2, len(PIXELS))
    assert grid.data[1].tolist() == expected  # row 1 = larger y = image top
    assert grid.data[0].tolist() == [O if negate else F] * len(PIXELS)
    assert (grid.resolution, grid.origin_x, grid.origin_y) == (0.1, 1.0, -2.0)


def test_broken_map_files_raise_a_named_error(tmp_path):
    (tmp_path / "a.yaml").write_text("resolution: 0.05\norigin: [0, 0, 0]\n")
    with pytest.raises(MapFormatError, match="image"):
        load_map(tmp_path / "a.yaml")
    (tmp_path / "b.yaml").write_text("image: none.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n")
    with pytest.raises(MapFormatError, match="cannot read image"):
        load_map(tmp_path / "b.yaml")
