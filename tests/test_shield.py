"""The safety shield: commands checked against the raw scan, slowed or stopped near obstacles."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.messages import LaserScan
from common.robot import DriveLimits, Footprint, LidarParams
from robot_agent.shield import SafetyShield, scan_points

FOOTPRINT = Footprint(length=0.42, width=0.33)
LIMITS = DriveLimits()
PARAMS = LidarParams()
ANGLES = PARAMS.angle_min + PARAMS.angle_increment * np.arange(PARAMS.beams)


def scan(ranges: np.ndarray, **fields) -> LaserScan:
    geometry = {
        "angle_min": PARAMS.angle_min,
        "angle_max": PARAMS.angle_max,
        "angle_increment": PARAMS.angle_increment,
        "range_min": PARAMS.range_min,
        "range_max": PARAMS.range_max,
    }
    return LaserScan(
        robot_id="r1",
        seq=0,
        stamp=0.0,
        ranges=np.asarray(ranges, np.float32),
        **(geometry | fields),
    )


def wall_ranges(x_wall: float) -> np.ndarray:
    """Ranges to the infinite wall x = x_wall (robot frame); inf where a beam misses it."""
    with np.errstate(divide="ignore"):
        r = x_wall / np.cos(ANGLES)
    return np.where((r > 0) & (r <= PARAMS.range_max), r, np.inf)


def wall_end_ranges(y_side: float, x_end: float) -> np.ndarray:
    """Ranges to the wall y = y_side (robot frame) that ends at x = x_end, as a divider's tip."""
    with np.errstate(divide="ignore", invalid="ignore"):
        r = y_side / np.sin(ANGLES)
    x = r * np.cos(ANGLES)
    return np.where((r > 0) & (x <= x_end) & (x >= -0.5), r, np.nan)


def shield_seeing(ranges: np.ndarray, **scan_fields) -> SafetyShield:
    shield = SafetyShield(FOOTPRINT, LIMITS, horizon_s=1.0, slow_margin=0.05, stop_margin=0.02)
    shield.set_scan(scan(ranges, **scan_fields))
    return shield


def test_full_speed_towards_a_wall_half_a_metre_ahead_is_slowed_to_a_one_second_horizon():
    shield = shield_seeing(wall_ranges(0.5))
    v, w, state = shield.filter(0.5, 0.0)
    assert state == "shield_slow"
    # The slow zone's front (0.21 + 0.05 m) meets the wall after 0.24 m: 0.24 m/s keeps 1 s.
    assert v == pytest.approx(0.24, abs=0.02)
    assert w == 0.0
    assert shield.filter(v, w) == (v, w, "clear")  # the slowed command keeps the horizon


def test_full_speed_towards_a_wall_nearer_than_braking_allows_creeps_on_its_own_path():
    # Front 0.21 m, stop zone 0.02 m: 0.07 m left, less than braking from 0.5 m/s allows.
    v, w, state = shield_seeing(wall_ranges(0.3)).filter(0.5, 0.0)
    assert state == "shield_slow"
    assert 0.0 < v <= 0.25 * LIMITS.v_max and w == 0.0  # creep speed, straight on
    assert v * 1.0 <= 0.07  # a horizon at this speed stays out of the stop zone


def test_at_the_stop_zone_a_wall_ahead_stops_every_forward_command():
    # 5 mm short of the stop zone: any forward arc, even turning hard, sweeps a front corner in.
    at_stop_zone = shield_seeing(wall_ranges(FOOTPRINT.length / 2 + 0.025))
    for w in (0.0, 0.6, -1.2):
        assert at_stop_zone.filter(0.5, w) == (0.0, 0.0, "shield_stop")


def test_the_same_command_with_the_wall_behind_is_untouched():
    shield = shield_seeing(wall_ranges(-0.5))
    assert shield.filter(0.5, 0.0) == (0.5, 0.0, "clear")
    assert shield.filter(0.5, 0.6) == (0.5, 0.6, "clear")


def test_reversing_is_checked_against_the_rear():
    wall_ahead = shield_seeing(wall_ranges(0.3))
    assert wall_ahead.filter(-0.3, 0.0) == (-0.3, 0.0, "clear")
    wall_behind = shield_seeing(wall_ranges(-0.3))
    assert wall_behind.filter(-0.3, 0.0)[2] in ("shield_slow", "shield_stop")


def test_rotation_in_place_is_allowed_when_the_turning_footprint_stays_clear():
    # 0.35 m is beyond the corners' reach while turning (0.30 m with the slow zone).
    assert shield_seeing(wall_ranges(0.35)).filter(0.0, 1.0) == (0.0, 1.0, "clear")
    # At 0.30 m the turning corners reach the slow zone: the turn goes on, slowed.
    v, w, state = shield_seeing(wall_ranges(0.3)).filter(0.0, 1.0)
    assert (v, state) == (0.0, "shield_slow") and 0.0 < w < 1.0
    # At 0.27 m the corners would sweep into the wall's stop zone: no rotation.
    assert shield_seeing(wall_ranges(0.27)).filter(0.0, 1.0) == (0.0, 0.0, "shield_stop")


def test_rounding_a_wall_end_inside_the_slow_zone_creeps_on_instead_of_stopping():
    # The tip 3.5 cm beside the left side (slow zone 5 cm, stop zone 2 cm): turning left
    # round it brings it a few mm nearer. Stopping here deadlocked C1 (the planner keeps
    # asking to round the tip); creeping keeps the stop zone clear.
    v, w, state = shield_seeing(wall_end_ranges(0.165 + 0.035, 0.09)).filter(0.4, 0.4)
    assert state == "shield_slow"
    assert (v, w) == pytest.approx((0.1, 0.1))  # creep_ratio 0.25
    # 1.5 cm from the side, inside the stop zone, that turn is refused; the nearest safe
    # command creeps on past the tip (turning no further left) instead of standing there.
    inside_stop = shield_seeing(wall_end_ranges(0.165 + 0.015, 0.09))
    v, w, state = inside_stop.filter(0.4, 0.8)
    assert state == "shield_slow"
    assert 0.0 < v <= 0.25 * LIMITS.v_max and w <= 0.0  # creep speed
    assert inside_stop.filter(v, w)[2] != "shield_stop"  # and it is safe itself
    # A command slower than creeping keeps its speed: creeping slower only made a robot
    # that hugged C2's box stay there (the run timed out).
    v, w, state = inside_stop.filter(0.05, 0.3)
    assert state == "shield_slow" and v == pytest.approx(0.05) and w <= 0.0


def test_creeping_never_reaches_the_stop_zone_sooner_than_the_horizon():
    # The wall 4.5 cm ahead of the front: inside the slow zone, 2.5 cm from the stop zone.
    front = FOOTPRINT.length / 2
    v, w, state = shield_seeing(wall_ranges(front + 0.045)).filter(0.1, 0.0)
    assert state == "shield_slow"
    assert 0.0 < v < 0.25 * 0.1  # slower than creeping: the stop zone is nearer than that
    assert v * 1.0 <= 0.025 + 1e-9  # one horizon at this speed stays out of the stop zone


def test_nan_and_inf_are_no_obstacles_but_do_not_hide_real_returns():
    blank = np.full(PARAMS.beams, np.nan)
    blank[::3] = np.inf
    blank[1::3] = -np.inf
    assert shield_seeing(blank).filter(0.5, 0.0) == (0.5, 0.0, "clear")
    holes = wall_ranges(FOOTPRINT.length / 2 + 0.025)
    holes[::2] = np.nan
    assert shield_seeing(holes).filter(0.5, 0.0)[2] == "shield_stop"


def test_returns_outside_the_valid_range_are_ignored():
    # A sensor that reports 0.3 m although it cannot measure below 0.4 m.
    too_close = shield_seeing(wall_ranges(0.3), range_min=0.4)
    assert too_close.filter(0.5, 0.0) == (0.5, 0.0, "clear")


def test_scan_points_are_placed_by_the_sensor_pose_and_filtered():
    ranges = np.full(PARAMS.beams, np.nan)
    straight_ahead = int(np.argmin(np.abs(ANGLES)))
    ranges[straight_ahead] = 1.0
    ranges[straight_ahead + 1] = 0.01  # below range_min
    points = scan_points(scan(ranges, sensor_x=0.1, sensor_yaw=math.pi))
    assert points.shape == (1, 2)
    assert points[0] == pytest.approx([0.1 - 1.0, 0.0], abs=1e-6)


def test_the_scan_is_moved_with_the_robot_between_scans():
    shield = SafetyShield(FOOTPRINT, LIMITS)
    shield.set_scan(scan(wall_ranges(1.0)), pose=(2.0, 1.0, 0.0))
    assert shield.filter(0.5, 0.0, pose=(2.0, 1.0, 0.0))[2] == "clear"
    assert shield.filter(0.5, 0.0, pose=(2.5, 1.0, 0.0))[2] == "shield_slow"


def test_without_a_scan_the_shield_stops_any_motion():
    shield = SafetyShield(FOOTPRINT, LIMITS)
    assert shield.filter(0.2, 0.0) == (0.0, 0.0, "shield_stop")
    assert shield.filter(0.0, 0.0) == (0.0, 0.0, "clear")


def test_margins_must_be_ordered():
    with pytest.raises(ValueError, match="stop_margin <= slow_margin"):
        SafetyShield(FOOTPRINT, LIMITS, slow_margin=0.01, stop_margin=0.05)


def corridor_wedge(shield: SafetyShield) -> SafetyShield:
    """The robot 49 degrees across a 0.6-m corridor, 2 cm off its middle: two corners 1.3 cm
    from the walls, and a turn on the spot either way sweeps them nearer."""
    xs = np.arange(-2.0, 2.0, 0.01)
    walls = np.concatenate([np.stack([xs, np.full_like(xs, y)], axis=1) for y in (0.3, -0.3)])
    x, y, yaw = 0.0, 0.02, 0.85
    c, s = math.cos(yaw), math.sin(yaw)
    dx, dy = walls[:, 0] - x, walls[:, 1] - y
    shield.set_points(np.stack([c * dx + s * dy, -s * dx + c * dy], axis=1))
    return shield


def test_a_recovery_motion_may_turn_where_the_planners_margin_holds_the_robot():
    shield = corridor_wedge(SafetyShield(FOOTPRINT, LIMITS))
    for w in (0.8, -0.8):
        assert shield.filter(0.0, w) == (0.0, 0.0, "shield_stop")  # 2 cm: not either way
        _, w_out, state = shield.filter(0.0, w, recovering=True)  # 5 mm: it may turn out
        assert state == "shield_slow" and w_out * w > 0 and abs(w_out) >= 0.05 * LIMITS.w_max


def test_a_recovery_motion_keeps_the_recovery_margin():
    strict = corridor_wedge(SafetyShield(FOOTPRINT, LIMITS, recovery_stop_margin=0.02))
    assert strict.filter(0.0, 0.8, recovering=True) == (0.0, 0.0, "shield_stop")
    wall_4_mm_ahead = np.stack([np.full(41, FOOTPRINT.length / 2 + 0.004), np.linspace(-1, 1, 41)])
    shield = SafetyShield(FOOTPRINT, LIMITS)
    shield.set_points(wall_4_mm_ahead.T)
    assert shield.filter(0.1, 0.0, recovering=True) == (0.0, 0.0, "shield_stop")
    assert shield.filter(-0.1, 0.0, recovering=True)[2] == "clear"  # away from it


def test_the_recovery_margin_is_at_most_the_stop_margin():
    with pytest.raises(ValueError, match="recovery_stop_margin <= stop_margin"):
        SafetyShield(FOOTPRINT, LIMITS, stop_margin=0.02, recovery_stop_margin=0.03)
