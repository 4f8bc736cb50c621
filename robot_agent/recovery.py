"""Recovery motions the robot runs itself when the edge asks for one.

The edge declares a robot stuck and chooses the recovery (services.goal_outcome); while
one of these runs, each of the edge's commands is a zero command tagged
``recovery:<name>``, and the agent drives the motion instead, through its shield, for as
long as those commands come fresh (the watchdog's rule). They run on the robot because
they need what it knows best and newest: the path it came along (odometry at the control
rate) and its raw scan.

- ``back_off``: reverse up to ``back_off_m`` along the robot's own recent path (where it
  has just been is where it fitted), or straight back if it has not moved yet.
- ``turn_to_free``: turn in place towards the direction, of ``sectors`` around it, whose
  nearest scan return is farthest (capped at ``free_range_m``), the heading sector left
  out (it is what the robot is stuck facing); the shorter way round, or, once the shield
  refuses that (a corner would sweep into something), the other way.
- ``wait``: stand still, for a moving obstacle to go by.

Each motion is bounded: by its distance or angle here, and by the edge's time for it.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np
from pydantic import BaseModel, Field

from common.geometry import to_robot_frame, to_world_frame
from common.messages import LaserScan
from common.robot import DriveLimits
from robot_agent.shield import scan_points

Pose = tuple[float, float, float]
ARRIVED_M = 0.03  # a back-off target this near is reached
ALIGNED_RAD = 0.1  # a turn this near its heading is done


class RecoveryMotionParams(BaseModel):
    back_off_m: float = Field(0.3, gt=0, description="Longest back-off, m (Nav2 backs 0.15 m).")
    back_off_speed: float = Field(0.15, gt=0, description="Reverse speed, m/s.")
    turn_speed: float = Field(0.8, gt=0, description="Turn rate in place, rad/s.")
    trail_m: float = Field(1.0, gt=0, description="Length of recent path kept, m.")
    trail_spacing_m: float = Field(0.05, gt=0, description="Between kept poses, m.")
    sectors: int = Field(12, ge=4, description="Directions compared for turn_to_free.")
    free_range_m: float = Field(2.0, gt=0, description="Free space counted up to, m.")


class PoseTrail:
    """The robot's recent path: positions at least `spacing` apart, `length` of it in all."""

    def __init__(self, length: float, spacing: float):
        self.spacing = spacing
        self._points: deque[tuple[float, float]] = deque(maxlen=max(2, math.ceil(length / spacing)))

    def record(self, x: float, y: float) -> None:
        if not self._points or math.dist(self._points[-1], (x, y)) >= self.spacing:
            self._points.append((x, y))

    def back_along(self, x: float, y: float, distance: float) -> tuple[float, float] | None:
        """The point `distance` back along the trail from (x, y) (its oldest if shorter);
        None if the trail leads nowhere (the robot has not moved)."""
        here, left = (x, y), distance
        for point in reversed(self._points):
            step = math.dist(here, point)
            if step >= left:
                f = left / step
                return here[0] + f * (point[0] - here[0]), here[1] + f * (point[1] - here[1])
            left -= step
            here = point
        return here if math.dist(here, (x, y)) >= self.spacing else None


class RecoveryMotion:
    """Runs one robot-side recovery at a time; `command` gives each control tick's (v, w)."""

    def __init__(
        self, params: RecoveryMotionParams | None = None, limits: DriveLimits | None = None
    ):
        self.params = params or RecoveryMotionParams()
        self.limits = limits or DriveLimits()
        self.trail = PoseTrail(self.params.trail_m, self.params.trail_spacing_m)
        self.running: str | None = None
        self._target: tuple[float, float] | float | None = None  # back-off point or heading
        self._start: Pose | None = None
        self._turn_sign = 0.0  # 0: the shorter way; +1 / -1 once the other way was taken
        self._points: np.ndarray | None = None  # latest scan, robot frame at `_scan_pose`
        self._scan_pose: Pose | None = None

    def set_scan(self, scan: LaserScan, pose: Pose) -> None:
        self.set_points(scan_points(scan), pose)

    def set_points(self, points: np.ndarray, pose: Pose) -> None:
        """`set_scan` with the scan already turned into points (`scan_points`; only read)."""
        self._points = points
        self._scan_pose = pose

    def record(self, pose: Pose) -> None:
        """Called every control tick outside a recovery: the trail to back off along."""
        self.trail.record(pose[0], pose[1])

    def stop(self) -> None:
        """The recovery is over (the edge plans again): the next one starts afresh."""
        self.running = None

    def command(self, name: str, pose: Pose, refused: bool = False) -> tuple[float, float]:
        """(v, w) for this tick of recovery `name` (started on its first call); `refused`:
        the shield refused the previous tick's command."""
        if name != self.running:
            self._begin(name, pose)
        if name == "back_off":
            return self._back_off(pose)
        if name == "turn_to_free":
            return self._turn(pose, refused)
        return 0.0, 0.0  # wait, or a recovery this robot does not run: stand still

    # --- the motions -----------------------------------------------------------------------

    def _begin(self, name: str, pose: Pose) -> None:
        self.running, self._start = name, pose
        self._turn_sign = 0.0
        x, y, yaw = pose
        p = self.params
        if name == "back_off":
            point = self.trail.back_along(x, y, p.back_off_m)
            if point is None:
                point = (x - p.back_off_m * math.cos(yaw), y - p.back_off_m * math.sin(yaw))
            self._target = point
        elif name == "turn_to_free":
            self._target = yaw + self.freest_direction(pose)

    def _back_off(self, pose: Pose) -> tuple[float, float]:
        x, y, yaw = pose
        tx, ty = self._target
        if math.dist((x, y), self._start[:2]) >= self.params.back_off_m:
            return 0.0, 0.0
        local = to_robot_frame(np.array([[tx, ty]]), x, y, yaw)[0]
        distance = float(np.hypot(*local))
        if distance < ARRIVED_M:
            return 0.0, 0.0
        v = -min(self.params.back_off_speed, abs(self.limits.v_min))
        if local[0] >= 0.0:  # the target is not behind (the robot turned): straight back
            return v, 0.0
        # Pure pursuit in reverse: the arc tangent to the heading through the target.
        curvature = 2.0 * local[1] / distance**2
        w = max(-self.limits.w_max, min(self.limits.w_max, v * curvature))
        return v, w

    def _turn(self, pose: Pose, refused: bool) -> tuple[float, float]:
        remaining = math.remainder(self._target - pose[2], 2.0 * math.pi)
        if abs(remaining) < ALIGNED_RAD:
            return 0.0, 0.0
        if self._turn_sign == 0.0 and refused:  # the shorter way is blocked: once, the other
            self._turn_sign = -math.copysign(1.0, remaining)
        sign = self._turn_sign or math.copysign(1.0, remaining)
        return 0.0, sign * min(self.params.turn_speed, self.limits.w_max)

    def freest_direction(self, pose: Pose) -> float:
        """Angle from the heading (rad, in (-pi, pi]) of the sector with the farthest nearest
        return, the heading's own sector excluded; of two as free, the smaller turn."""
        p = self.params
        width = 2.0 * math.pi / p.sectors
        centres = np.array([k * width for k in range(1, p.sectors)])
        centres = np.where(centres > math.pi, centres - 2.0 * math.pi, centres)
        clearance = np.full(len(centres), p.free_range_m)
        points = self._points_now(pose)
        if points is not None and len(points):
            bearing = np.arctan2(points[:, 1], points[:, 0])
            distance = np.hypot(points[:, 0], points[:, 1])
            for i, centre in enumerate(centres):
                offset = np.abs(np.remainder(bearing - centre + math.pi, 2.0 * math.pi) - math.pi)
                inside = distance[offset <= width / 2]
                if len(inside):
                    clearance[i] = min(p.free_range_m, float(inside.min()))
        best = max(range(len(centres)), key=lambda i: (clearance[i], -abs(centres[i])))
        return float(centres[best])

    def _points_now(self, pose: Pose) -> np.ndarray | None:
        if self._points is None or self._scan_pose is None:
            return None
        return to_robot_frame(to_world_frame(self._points, *self._scan_pose), *pose)
