"""Differential-drive kinematics with velocity and acceleration limits (Jackal-like)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from pydantic import BaseModel, Field

from common.geometry import wrap_angle


class DriveLimits(BaseModel):
    """Velocity and acceleration limits shared by the simulator and every planner."""

    v_max: float = Field(0.5, gt=0, description="Forward speed limit, m/s.")
    v_min: float = Field(-0.3, le=0, description="Reverse speed limit (negative), m/s.")
    w_max: float = Field(1.2, gt=0, description="Yaw-rate limit, rad/s.")
    acc_v: float = Field(1.0, gt=0, description="Linear acceleration limit, m/s^2.")
    acc_w: float = Field(3.0, gt=0, description="Angular acceleration limit, rad/s^2.")
    dec_v: float = Field(1.5, gt=0, description="Linear deceleration limit (braking), m/s^2.")

    def clip_command(self, v: float, w: float) -> tuple[float, float]:
        return (
            min(max(float(v), self.v_min), self.v_max),
            min(max(float(w), -self.w_max), self.w_max),
        )

    def ramp(
        self, v: float, w: float, v_cmd: float, w_cmd: float, dt: float
    ) -> tuple[float, float]:
        """Velocities after ``dt`` of tracking a command within the acceleration limits."""
        v_cmd, w_cmd = self.clip_command(v_cmd, w_cmd)
        braking = abs(v_cmd) < abs(v) and v_cmd * v >= 0
        dv_max = (self.dec_v if braking else self.acc_v) * dt
        dw_max = self.acc_w * dt  # plain min/max: np.clip costs ~10x more on scalars
        v_new = v + min(max(v_cmd - v, -dv_max), dv_max)
        w_new = w + min(max(w_cmd - w, -dw_max), dw_max)
        return v_new, w_new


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
