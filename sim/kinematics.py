"""Differential-drive kinematics with velocity and acceleration limits (Jackal-like)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from common.geometry import wrap_angle
from common.robot import DriveLimits


@dataclass
class RobotState:
    x: float
    y: float
    yaw: float
    v: float = 0.0
    w: float = 0.0


def integrate_arc(x: float, y: float, yaw: float, v: float, w: float, dt: float):
    """Exact pose after moving at constant (v, w) for dt."""
    if abs(w) < 1e-9:
        return x + v * dt * math.cos(yaw), y + v * dt * math.sin(yaw), yaw
    r = v / w
    yaw2 = yaw + w * dt
    return (
        x + r * (math.sin(yaw2) - math.sin(yaw)),
        y - r * (math.cos(yaw2) - math.cos(yaw)),
        wrap_angle(yaw2),
    )


def step(
    state: RobotState, v_cmd: float, w_cmd: float, dt: float, limits: DriveLimits, substeps: int = 4
) -> list[RobotState]:
    """Advance the robot by dt; returns the intermediate states (last = final)."""
    out = []
    h = dt / substeps
    s = state
    for _ in range(substeps):
        v, w = limits.ramp(s.v, s.w, v_cmd, w_cmd, h)
        x, y, yaw = integrate_arc(s.x, s.y, s.yaw, v, w, h)
        s = RobotState(x, y, yaw, v, w)
        out.append(s)
    return out
