"""Safety shield: the last check of each command against the newest raw LiDAR scan, on board.

It does not plan; the edge does. It catches what the edge cannot know in time
(a scan newer than the one a command answers) or gets wrong. Like Nav2's
collision_monitor "approach" behaviour, it forward-simulates the commanded
(v, w) arc (a reverse one backwards) against two zones around the footprint:

- the outer, slow zone: a command that would enter it within ``horizon_s`` is
  slowed to keep that time, but not below ``creep_ratio`` of itself, so a
  planner passing close by (a doorway, a wall's end) still gets through, slowly;
- the inner, stop zone: a hard limit, approached no faster than the horizon
  allows. A command that would reach it sooner than it can brake is refused and
  replaced by the nearest safe one, as a safety filter projects an action onto
  the safe set: its own path at creep speed (``creep_ratio`` of full speed, or its
  own speed if slower), else creeping at the safe turn rate nearest its own, else
  a stop.

Why not simply stop: a shield that stops whenever a point inside the slow zone
comes any nearer, or braking is too late, holds a robot beside a wall's end for
good. A policy rounding C1's divider a few cm from its tip keeps asking to round
it, every answer is a stop, and nothing moves the robot off the wall (5 of 10 C1
runs stalled so with the shipped policy; none with the slow zone that only slows
and the nearest safe command; docs/results.md).

Defaults (Jackal-sized robot, 0.5 m/s, 1.5 m/s^2 braking):

- ``horizon_s = 1.0``: at 0.5 m/s it looks 0.5 m ahead, six times the 0.083 m
  braking distance and more than the 0.2 m the robot covers on the oldest
  perception the watchdog lets it act on (0.39 s), yet short enough not to
  second-guess the planner: one cruising at 0.4 m/s is first slowed 0.4 m
  (+ margin) from an obstacle on its path, and C3's pedestrian stops 0.54 m
  from the robot's front.
- ``slow_margin = 0.05 m`` (one costmap cell) around the footprint for the
  slow-down: through a 0.85 m doorway a centred robot keeps 0.26 m each side.
- ``stop_margin = 0.02 m``: about a 2D LiDAR's range accuracy.
- ``creep_ratio = 0.25``: 0.125 m/s at full speed, a 0.01 m braking distance.
- ``recovery_stop_margin = 0.005 m`` while a recovery motion runs (robot_agent.recovery):
  those are slow (0.15 m/s, 0.8 rad/s at most), bounded, and planned on the robot's own
  newest scan, as Nav2's spin and back-up check the bare footprint against the costmap. A
  robot whose turn sweeps within 2 cm of a wall (a corner 6 mm off it at a tight turn, in
  the training env's wedged starts) can then turn out; at 2 cm it stands for good.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np

from common.geometry import to_robot_frame, to_world_frame
from common.messages import LaserScan
from common.robot import DriveLimits, Footprint

ShieldState = Literal["clear", "shield_slow", "shield_stop"]
Pose = tuple[float, float, float]

PATH_RESOLUTION = 0.02  # m any footprint point travels between two checked poses
MAX_ARC_SAMPLES = 200
# A point counts as hit only if it gets deeper into the footprint than it started,
# by more than this: stops a point sitting on the margin from blocking every motion.
DEPTH_TOLERANCE = 1e-3
STEER_STEP = 0.2  # rad/s between the turn rates a refused command may creep on instead
HELD_FRACTION = 0.05  # of the top speeds: a command slowed below this is a robot held
SLOW_MARGIN = 0.05  # m, the defaults above
RECOVERY_STOP_MARGIN = 0.005  # m


def scan_points(scan: LaserScan) -> np.ndarray:
    """(N, 2) returns in the robot frame, keeping only real measurements (ROS semantics).

    NaN (erroneous), +inf (no return), -inf (too close, REP 117) and anything
    outside [range_min, range_max] are dropped.
    """
    ranges = np.asarray(scan.ranges, dtype=np.float64)
    angles = scan.angle_min + scan.angle_increment * np.arange(ranges.size)
    with np.errstate(invalid="ignore"):  # comparisons with NaN are simply False
        valid = np.isfinite(ranges) & (ranges >= scan.range_min) & (ranges <= scan.range_max)
    r, a = ranges[valid], angles[valid]
    in_sensor = np.stack([r * np.cos(a), r * np.sin(a)], axis=-1)
    return to_world_frame(in_sensor, scan.sensor_x, scan.sensor_y, scan.sensor_yaw)


def planner_verdict(
    command: tuple[float, float],
    applied: tuple[float, float],
    state: ShieldState,
    limits: DriveLimits,
) -> ShieldState:
    """The shield's verdict as the edge should hear it (Odometry.shield): a motion it slowed
    to under HELD_FRACTION of the top speeds holds the robot as a refusal does, so it is
    reported as one (``shield_stop``): the edge counts it as no progress."""
    if state != "shield_slow" or command == (0.0, 0.0):
        return state
    v, w = applied
    if abs(v) < HELD_FRACTION * limits.v_max and abs(w) < HELD_FRACTION * limits.w_max:
        return "shield_stop"
    return state


class SafetyShield:
    """Filters (v, w) against the latest scan: unchanged, slowed, or stopped."""

    def __init__(
        self,
        footprint: Footprint | None = None,
        limits: DriveLimits | None = None,
        horizon_s: float = 1.0,
        slow_margin: float = SLOW_MARGIN,
        stop_margin: float = 0.02,
        creep_ratio: float = 0.25,
        recovery_stop_margin: float = RECOVERY_STOP_MARGIN,
    ) -> None:
        margins_ok = 0 <= recovery_stop_margin <= stop_margin <= slow_margin
        if horizon_s <= 0 or not margins_ok or not 0 <= creep_ratio <= 1:
            raise ValueError(
                "need horizon_s > 0, 0 <= recovery_stop_margin <= stop_margin <= slow_margin "
                f"and 0 <= creep_ratio <= 1, got {horizon_s}, {recovery_stop_margin}, "
                f"{stop_margin}, {slow_margin}, {creep_ratio}"
            )
        self.footprint = footprint or Footprint()
        self.limits = limits or DriveLimits()
        self.horizon_s = horizon_s
        self.slow_margin = slow_margin
        self.stop_margin = stop_margin
        self.creep_ratio = creep_ratio
        self.recovery_stop_margin = recovery_stop_margin
        # Turn rates a refused command may be creeping on instead of its own.
        w_max = self.limits.w_max
        self._turn_rates = np.linspace(-w_max, w_max, 2 * math.ceil(w_max / STEER_STEP) + 1)
        self._half = np.array([self.footprint.length / 2, self.footprint.width / 2])
        self._points: np.ndarray | None = None
        self._scan_pose: Pose | None = None

    def set_scan(self, scan: LaserScan, pose: Pose | None = None) -> None:
        """Use `scan` from now on; `pose` (odometry at the scan) enables motion compensation."""
        self.set_points(scan_points(scan), pose)

    def set_points(self, points: np.ndarray, pose: Pose | None = None) -> None:
        """`set_scan` with the scan already turned into points (`scan_points`; only read)."""
        self._points = points
        self._scan_pose = pose

    def filter(
        self, v: float, w: float, pose: Pose | None = None, recovering: bool = False
    ) -> tuple[float, float, ShieldState]:
        """The command to apply instead of (v, w), and the shield's state.

        "shield_slow": slowed, or refused and replaced by a creeping one (its own path
        or the nearest safe turn rate); "shield_stop": no safe motion near the command.

        `pose` is the odometry now; with a pose given to `set_scan` too, the scan
        points are moved into the current robot frame (the robot drives on
        between 5 Hz scans). Without any scan yet the shield is blind: it stops.
        A reverse command is checked along its own (backward) arc, so reversing
        away from an obstacle in front passes untouched when the rear is clear.
        `recovering`: the command is a recovery motion's, held to `recovery_stop_margin`.
        """
        if v == 0.0 and w == 0.0:
            return 0.0, 0.0, "clear"
        if self._points is None:
            return 0.0, 0.0, "shield_stop"
        stop_margin = self.recovery_stop_margin if recovering else self.stop_margin
        return self._decide(self._current_points(pose), v, w, stop_margin)

    def _decide(
        self, points: np.ndarray, v: float, w: float, stop_margin: float, fallback: bool = True
    ) -> tuple[float, float, ShieldState]:
        times, depth, depth0 = self._arc_depths(points, v, w)
        t_slow = _first_contact(times, depth, depth0, self.slow_margin)
        if t_slow is None:
            return v, w, "clear"
        t_stop = _first_contact(times, depth, depth0, stop_margin)
        if t_stop is not None and t_stop <= self._braking_time(v, w):
            if not fallback:
                return 0.0, 0.0, "shield_stop"
            return self._nearest_safe(points, v, w, stop_margin)
        # Scaling v and w together keeps the predicted path, so a contact stays where it
        # was predicted and the time to reach it becomes the horizon (or more).
        scale = max(t_slow / self.horizon_s, self.creep_ratio)
        if t_stop is not None:
            scale = min(scale, t_stop / self.horizon_s)
        return v * scale, w * scale, "shield_slow"

    def _nearest_safe(self, points: np.ndarray, v: float, w: float, stop_margin: float):
        """For a refused (v, w): its own path at creep speed, else creeping at the safe turn
        rate nearest its (of two as near, the one slowed least), else a stop."""
        if v == 0.0:  # a turn on the spot that would sweep into something
            return 0.0, 0.0, "shield_stop"
        # Creep speed, or the command's own speed if slower: a slow command near an
        # obstacle is not slowed further (that only made a robot stuck at a box stay longer).
        scale = min(1.0, self.creep_ratio * self.limits.v_max / abs(v))
        creep_v, own_w = v * scale, w * scale
        nearest_first = sorted((abs(float(t) - own_w), float(t)) for t in self._turn_rates)
        best = None  # (distance from the command's turn rate, v, w)
        for distance, w_try in [(0.0, own_w), *nearest_first]:
            if best is not None and distance > best[0] + 1e-9:
                break
            v_out, w_out, state = self._decide(points, creep_v, w_try, stop_margin, False)
            if state != "shield_stop" and (best is None or abs(v_out) > abs(best[1])):
                best = (distance, v_out, w_out)
        if best is None:
            return 0.0, 0.0, "shield_stop"
        return best[1], best[2], "shield_slow"

    def _current_points(self, pose: Pose | None) -> np.ndarray:
        if pose is None or self._scan_pose is None:
            return self._points
        return to_robot_frame(to_world_frame(self._points, *self._scan_pose), *pose)

    def _braking_time(self, v: float, w: float) -> float:
        """Time to brake to rest from (v, w): slowing is no use once contact is nearer."""
        return max(abs(v) / self.limits.dec_v, abs(w) / self.limits.acc_w)

    def _arc_depths(
        self, points: np.ndarray, v: float, w: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Sample times (K,), each point's box distance to the footprint at each pose (K, N),
        and at the start (N,), for the points outside the bare footprint.

        The box distance max(|x| - L/2, |y| - W/2) is negative inside the rectangle, so a
        point is within margin m of the footprint where it is below m. Points already
        inside the bare footprint are the robot's own body or too late to help with.
        """
        reach = float(np.hypot(*(self._half + self.slow_margin)))
        sweep_speed = abs(v) + abs(w) * reach
        samples = min(
            MAX_ARC_SAMPLES, max(1, math.ceil(self.horizon_s * sweep_speed / PATH_RESOLUTION))
        )
        times = self.horizon_s * np.arange(1, samples + 1) / samples
        depth0 = _box_distance(points, self._half)
        points = points[depth0 >= 0.0]
        depth0 = depth0[depth0 >= 0.0]
        x, y, yaw = _arc_poses(v, w, times)
        dx = points[None, :, 0] - x[:, None]
        dy = points[None, :, 1] - y[:, None]
        c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
        local = np.stack([c * dx + s * dy, -s * dx + c * dy], axis=-1)
        return times, _box_distance(local, self._half), depth0


def _arc_poses(v: float, w: float, times: np.ndarray) -> tuple[np.ndarray, ...]:
    """Poses (x, y, yaw) at `times` along the constant (v, w) arc from the origin."""
    if abs(w) < 1e-9:
        return v * times, np.zeros_like(times), np.zeros_like(times)
    yaw = w * times
    radius = v / w
    return radius * np.sin(yaw), radius * (1.0 - np.cos(yaw)), yaw


def _box_distance(points: np.ndarray, half: np.ndarray) -> np.ndarray:
    return np.max(np.abs(points) - half, axis=-1)


def _first_contact(
    times: np.ndarray, depth: np.ndarray, depth0: np.ndarray, margin: float
) -> float | None:
    """Last time known clear before a point enters the margin (deeper than it started)."""
    hit = (depth < np.minimum(margin, depth0)[None, :] - DEPTH_TOLERANCE).any(axis=1)
    if not hit.any():
        return None
    first = int(np.argmax(hit))
    return float(times[first - 1]) if first > 0 else 0.0
