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
- ``turn_to_path``: turn towards the direction the edge's plan leads on (each command's
  ``plan_bearing``), the shorter way round; where neither the turn on the spot nor a creep
  gets through, the other way round if that turns on the spot, else a shunt of a few cm
  forward or back along the heading to where the turn does (a several-point turn). Facing
  the plan it drives on along it, slowly, and the edge hands the robot back to its planner
  once it has moved clear. Without a plan_bearing it is ``turn_to_free``.
- ``wait``: stand still, for a moving obstacle to go by.

Each motion is bounded: by its distance or angle here, and by the edge's time for it.

The motions ask only for commands the shield will let through: each tick's candidates are
checked against the newest scan by a shield of the robot's own geometry
(``robot_agent.shield.SafetyShield``, the agent's real shield still filtering what comes
out), both at the shield's margin for recovery motions (5 mm, not the planner's 2 cm).
A robot wedged at a tight turn, its corners a few mm from the walls, cannot turn on
the spot either way and cannot back straight off; it can turn while creeping forward or
back a few cm/s (a several-point turn), and back off along an arc, so ``turn_to_free``
turns with the creep speed that lets it turn fastest (on the spot first) and ``back_off``
bends its reverse arc until the shield lets it move.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np
from pydantic import BaseModel, Field

from common.geometry import to_robot_frame, to_world_frame
from common.messages import LaserScan
from common.robot import DriveLimits, Footprint
from robot_agent.shield import (
    HELD_FRACTION,
    RECOVERY_STOP_MARGIN,
    SLOW_MARGIN,
    SafetyShield,
    scan_points,
)

Pose = tuple[float, float, float]
ARRIVED_M = 0.03  # a back-off target this near is reached
ALIGNED_RAD = 0.1  # a turn this near its heading is done
# Forward speeds tried with a turn the shield refuses on the spot (m/s), least first: a few
# cm of travel per second is enough to swing a wedged corner clear.
TURN_CREEP_SPEEDS = (0.05, 0.1)
# Turn rates tried with a back-off the shield refuses straight (fractions of w_max).
BACK_OFF_BENDS = (0.25, 0.5, 1.0)


class RecoveryMotionParams(BaseModel):
    back_off_m: float = Field(0.3, gt=0, description="Longest back-off, m (Nav2 backs 0.15 m).")
    back_off_speed: float = Field(0.15, gt=0, description="Reverse speed, m/s.")
    turn_speed: float = Field(0.8, gt=0, description="Turn rate in place, rad/s.")
    trail_m: float = Field(1.0, gt=0, description="Length of recent path kept, m.")
    trail_spacing_m: float = Field(0.05, gt=0, description="Between kept poses, m.")
    sectors: int = Field(12, ge=4, description="Directions compared for turn_to_free.")
    free_range_m: float = Field(2.0, gt=0, description="Free space counted up to, m.")
    shunt_m: float = Field(
        0.15,
        gt=0,
        description="Farthest a turn towards the plan shunts forward or back from where it "
        "started, m, to find room for the turn.",
    )
    shunt_speed: float = Field(0.1, gt=0, description="Speed of those shunts, m/s.")
    drive_on_speed: float = Field(
        0.15, ge=0, description="Speed on along the plan once facing it, m/s (0: stand)."
    )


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
        self,
        params: RecoveryMotionParams | None = None,
        limits: DriveLimits | None = None,
        footprint: Footprint | None = None,
        stop_margin: float = RECOVERY_STOP_MARGIN,
    ):
        self.params = params or RecoveryMotionParams()
        self.limits = limits or DriveLimits()
        # The shield's check with the robot's geometry, asked only with `recovering` (its
        # margin `stop_margin`: ShieldSettings.recovery_stop_margin), to ask only for what
        # the shield lets through.
        self._check = SafetyShield(
            footprint,
            self.limits,
            slow_margin=max(stop_margin, SLOW_MARGIN),
            stop_margin=stop_margin,
            recovery_stop_margin=stop_margin,
        )
        self.trail = PoseTrail(self.params.trail_m, self.params.trail_spacing_m)
        self.running: str | None = None
        self._target: tuple[float, float] | float | None = None  # back-off point or heading
        self._start: Pose | None = None
        self._turn_sign = 0.0  # 0: the shorter way; +1 / -1 once the other way was taken
        self._towards_plan = False  # turning to the plan's direction, not the freest sector
        self._shunt_direction = 1.0  # +1 forward, -1 back: the way the last shunt went
        self._bearing: float | None = None  # the plan_bearing the target was set from
        self._points: np.ndarray | None = None  # latest scan, robot frame at `_scan_pose`
        self._scan_pose: Pose | None = None

    def set_scan(self, scan: LaserScan, pose: Pose) -> None:
        self.set_points(scan_points(scan), pose)

    def set_points(self, points: np.ndarray, pose: Pose) -> None:
        """`set_scan` with the scan already turned into points (`scan_points`; only read)."""
        self._points = points
        self._scan_pose = pose
        self._check.set_points(points, pose)

    def record(self, pose: Pose) -> None:
        """Called every control tick outside a recovery: the trail to back off along."""
        self.trail.record(pose[0], pose[1])

    def stop(self) -> None:
        """The recovery is over (the edge plans again): the next one starts afresh."""
        self.running = None

    def command(
        self, name: str, pose: Pose, refused: bool = False, plan_bearing: float | None = None
    ) -> tuple[float, float]:
        """(v, w) for this tick of recovery `name` (started on its first call); `refused`:
        the shield refused the previous tick's command; `plan_bearing`: the direction the
        edge's plan leads on, rad from the heading at the scan its command answered
        (VelocityCommand.plan_bearing; None: the edge sent none), taken from `pose` at the
        first call that brings it."""
        if name != self.running:
            self._begin(name, pose)
        if name == "back_off":
            return self._back_off(pose)
        if name == "turn_to_path" and plan_bearing is not None:
            if plan_bearing != self._bearing:
                # A fresh command says where the plan leads now, from about this heading (the
                # agent calls at its control rate, several times per command).
                self._target = pose[2] + plan_bearing
                self._bearing = plan_bearing
            self._towards_plan = True
        if name in ("turn_to_free", "turn_to_path"):
            return self._turn(pose, refused)
        return 0.0, 0.0  # wait, or a recovery this robot does not run: stand still

    # --- the motions -----------------------------------------------------------------------

    def _begin(self, name: str, pose: Pose) -> None:
        self.running, self._start = name, pose
        self._turn_sign = 0.0
        self._towards_plan = False
        self._shunt_direction = 1.0
        self._bearing = None
        x, y, yaw = pose
        p = self.params
        if name == "back_off":
            point = self.trail.back_along(x, y, p.back_off_m)
            if point is None:
                point = (x - p.back_off_m * math.cos(yaw), y - p.back_off_m * math.sin(yaw))
            self._target = point
        elif name in ("turn_to_free", "turn_to_path"):
            # turn_to_path without the plan's direction (no plan) turns to free space too.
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
        w = 0.0  # the target is not behind (the robot turned): straight back
        if local[0] < 0.0:
            # Pure pursuit in reverse: the arc tangent to the heading through the target.
            curvature = 2.0 * local[1] / distance**2
            w = max(-self.limits.w_max, min(self.limits.w_max, v * curvature))
        if self._admitted(v, w, pose) is not None:
            return v, w
        # Held: the reverse arc bent either way, the least bend that lets it move.
        for bend in BACK_OFF_BENDS:
            for sign in (1.0, -1.0) if w >= 0.0 else (-1.0, 1.0):
                w_try = w + sign * bend * self.limits.w_max
                w_try = max(-self.limits.w_max, min(self.limits.w_max, w_try))
                if self._admitted(v, w_try, pose) is not None:
                    return v, w_try
        return v, w  # nothing moves it: the shield refuses, and the edge hears so

    def _turn(self, pose: Pose, refused: bool) -> tuple[float, float]:
        remaining = math.remainder(self._target - pose[2], 2.0 * math.pi)
        if abs(remaining) < ALIGNED_RAD:
            return self._drive_on(remaining, pose) if self._towards_plan else (0.0, 0.0)
        if self._turn_sign == 0.0 and refused and not self._towards_plan:
            # The shorter way to the freest sector is blocked: once, the other way.
            self._turn_sign = -math.copysign(1.0, remaining)
        sign = self._turn_sign or math.copysign(1.0, remaining)
        command = self._turning(sign, pose)
        if command is None and self._towards_plan:
            # Towards the plan: the other way round if that turns on the spot, else shunt
            # forward or back along the heading, a few cm, to where the shorter turn gets
            # through (a several-point turn).
            other = self._turning(-sign, pose)
            if other is not None and other[0] == 0.0:
                self._turn_sign = -sign
                return other
            command = self._shunt(pose)
        if command is not None:
            return command
        command = self._turning(-sign, pose)
        if command is not None:  # the shield lets it turn only the other way round
            self._turn_sign = -sign
            return command
        return 0.0, sign * min(self.params.turn_speed, self.limits.w_max)  # refused: heard

    def _drive_on(self, remaining: float, pose: Pose) -> tuple[float, float]:
        """Facing the plan: on along it slowly for the rest of the recovery's time (Nav2's
        drive-on-heading), steering to keep facing it, if the shield lets that through."""
        v = self.params.drive_on_speed
        w = max(-self.limits.w_max, min(self.limits.w_max, 2.0 * remaining))
        return (v, w) if self._admitted(v, w, pose) is not None else (0.0, 0.0)

    def _shunt(self, pose: Pose) -> tuple[float, float] | None:
        """A straight creep along the heading the shield lets through, within `shunt_m` of
        where the recovery started: on the way it went last, else back the other way."""
        x, y, yaw = pose
        ahead = (x - self._start[0]) * math.cos(yaw) + (y - self._start[1]) * math.sin(yaw)
        speed = self.params.shunt_speed
        for direction in (self._shunt_direction, -self._shunt_direction):
            if direction * ahead >= self.params.shunt_m:
                continue  # as far as it goes this way
            if self._admitted(direction * speed, 0.0, pose) is not None:
                self._shunt_direction = direction
                return direction * speed, 0.0
        return None

    def _turning(self, way: float, pose: Pose) -> tuple[float, float] | None:
        """The command turning `way` (+1 left) fastest that the shield lets through: on the
        spot, else creeping back towards where the recovery started or away from it; None
        when none turns it."""
        w = way * min(self.params.turn_speed, self.limits.w_max)
        x, y, yaw = pose
        ahead = (x - self._start[0]) * math.cos(yaw) + (y - self._start[1]) * math.sin(yaw)
        back_first = -1.0 if ahead > 0.0 else 1.0  # creep back over where it started
        best, best_rate = None, HELD_FRACTION * self.limits.w_max
        for v in (0.0, *(d * c for c in TURN_CREEP_SPEEDS for d in (back_first, -back_first))):
            got = self._admitted(v, w, pose)
            if got is not None and way * got[1] > best_rate + 1e-9:
                best, best_rate = (v, w), way * got[1]
                if v == 0.0 and best_rate >= 0.5 * abs(w):
                    break  # on the spot at half its rate or more: it need not move
        return best

    def _admitted(self, v: float, w: float, pose: Pose) -> tuple[float, float] | None:
        """What the shield would make of (v, w) here; None where it would hold the robot."""
        if self._points is None:
            return None
        v_out, w_out, state = self._check.filter(v, w, pose, recovering=True)
        held = abs(v_out) < HELD_FRACTION * self.limits.v_max and (
            abs(w_out) < HELD_FRACTION * self.limits.w_max
        )
        return None if state == "shield_stop" or held else (v_out, w_out)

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
