"""The one description of the robot: footprint, drive limits and LiDAR (a Jackal by default).

Every layer reads the robot from here: the costmap's inscribed and circumscribed
radii, the agent's watchdog and shield, the DWA and shortest-path planners, the
policy's action bounds and the simulator's bodies, kinematics and scans. A robot
other than the default is described once, in a YAML file of a `RobotModel`
(`RobotModel.load`), or in the `robot` block of a service's or agent's settings
(`SACP_ROBOT__LIMITS__V_MAX=0.8`).

`ScanGeometry` is the one description of how a scan's ranges map to points; it
builds the wire `LaserScan` (`to_laserscan`) and is read back from one (`of`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field

from common.geometry import rectangle_points
from common.messages import LaserScan

# The control period the planners are tuned and trained for, s (paper: 5 Hz): a scan, and
# so a command, every 0.2 s.
CONTROL_PERIOD_S = 0.2

# A goal counts as reached within this distance of the robot's centre, m: where the
# waypoint stage reports goal_reached and the agent's status says so.
GOAL_TOLERANCE_M = 0.3


class Footprint(BaseModel):
    """The robot's rectangular body, centred on its base frame (x forward)."""

    model_config = ConfigDict(frozen=True)

    length: float = Field(0.42, gt=0, description="Length along x, m (Jackal).")
    width: float = Field(0.33, gt=0, description="Width along y, m (Jackal).")

    @property
    def inscribed_radius(self) -> float:
        return 0.5 * min(self.length, self.width)

    @property
    def circumscribed_radius(self) -> float:
        return 0.5 * math.hypot(self.length, self.width)

    def grown(self, margin: float) -> Footprint:
        """The footprint with `margin` added on every side."""
        return Footprint(length=self.length + 2 * margin, width=self.width + 2 * margin)

    def points(self, spacing: float) -> np.ndarray:
        """Points filling the footprint, `spacing` apart, edges included (robot frame)."""
        return rectangle_points(self.length, self.width, spacing)


class DriveLimits(BaseModel):
    """Velocity and acceleration limits shared by the simulator and every planner."""

    v_max: float = Field(0.5, gt=0, description="Forward speed limit, m/s.")
    v_min: float = Field(-0.3, le=0, description="Reverse speed limit (negative), m/s.")
    w_max: float = Field(1.2, gt=0, description="Yaw-rate limit, rad/s.")
    acc_v: float = Field(1.0, gt=0, description="Linear acceleration limit, m/s^2.")
    acc_w: float = Field(3.0, gt=0, description="Angular acceleration limit, rad/s^2.")
    dec_v: float = Field(1.5, gt=0, description="Linear deceleration limit (braking), m/s^2.")

    @property
    def action_low(self) -> tuple[float, float]:
        """The smallest (v, w) a planner may command."""
        return (self.v_min, -self.w_max)

    @property
    def action_high(self) -> tuple[float, float]:
        """The largest (v, w) a planner may command."""
        return (self.v_max, self.w_max)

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


@dataclass(frozen=True)
class ScanGeometry:
    """How a LiDAR's ranges map to points (ROS sensor_msgs/LaserScan fields), with the
    sensor's mount in the robot's base frame."""

    angle_min: float
    angle_max: float
    angle_increment: float
    range_min: float
    range_max: float
    frame_id: str = "base_laser"
    sensor_x: float = 0.0  # sensor pose in the robot's base frame, m and rad
    sensor_y: float = 0.0
    sensor_yaw: float = 0.0

    @classmethod
    def of(cls, scan: LaserScan) -> ScanGeometry:
        """The geometry of a received scan."""
        return cls(
            angle_min=scan.angle_min,
            angle_max=scan.angle_max,
            angle_increment=scan.angle_increment,
            range_min=scan.range_min,
            range_max=scan.range_max,
            frame_id=scan.frame_id,
            sensor_x=scan.sensor_x,
            sensor_y=scan.sensor_y,
            sensor_yaw=scan.sensor_yaw,
        )

    def to_laserscan(self, robot_id: str, seq: int, stamp: float, ranges) -> LaserScan:
        """The wire message of `ranges` taken with this geometry (validated: a beam count
        that does not match the angles raises)."""
        return LaserScan(
            robot_id=robot_id,
            seq=seq,
            stamp=stamp,
            frame_id=self.frame_id,
            angle_min=self.angle_min,
            angle_max=self.angle_max,
            angle_increment=self.angle_increment,
            range_min=self.range_min,
            range_max=self.range_max,
            sensor_x=self.sensor_x,
            sensor_y=self.sensor_y,
            sensor_yaw=self.sensor_yaw,
            ranges=ranges,
        )


class LidarParams(BaseModel):
    """A planar LiDAR at the robot's centre: beams spread evenly over its field of view."""

    beams: int = Field(360, ge=8, description="Beams per scan.")
    fov: float = Field(2 * math.pi, gt=0, le=2 * math.pi, description="Field of view, rad.")
    range_min: float = Field(0.05, ge=0, description="Minimum range, m.")
    range_max: float = Field(8.0, gt=0, description="Maximum range, m; no return reads inf.")
    rate_hz: float = Field(1.0 / CONTROL_PERIOD_S, gt=0, description="Scan rate, Hz.")
    range_noise_std: float = Field(0.0, ge=0, description="Gaussian range noise, m.")

    @property
    def full_circle(self) -> bool:
        return self.fov >= 2 * math.pi - 1e-9

    @property
    def angle_min(self) -> float:
        return -math.pi if self.full_circle else -self.fov / 2

    @property
    def angle_increment(self) -> float:
        return self.fov / self.beams if self.full_circle else self.fov / (self.beams - 1)

    @property
    def angle_max(self) -> float:
        return self.angle_min + self.angle_increment * (self.beams - 1)

    @property
    def geometry(self) -> ScanGeometry:
        return ScanGeometry(
            self.angle_min, self.angle_max, self.angle_increment, self.range_min, self.range_max
        )

    def to_laserscan(self, robot_id: str, seq: int, stamp: float, ranges) -> LaserScan:
        """A LaserScan of this LiDAR's ranges, as a robot would send it."""
        return self.geometry.to_laserscan(robot_id, seq, stamp, ranges)


class RobotModel(BaseModel):
    """The robot every layer plans, filters and simulates for."""

    footprint: Footprint = Field(default_factory=Footprint)
    limits: DriveLimits = Field(default_factory=DriveLimits)
    lidar: LidarParams = Field(default_factory=LidarParams)

    @classmethod
    def load(cls, path: str | Path) -> RobotModel:
        """A robot from a YAML file of this model's fields (missing ones keep the defaults)."""
        data = yaml.safe_load(Path(path).read_text()) or {}
        if not isinstance(data, dict):
            raise ValueError(f"{path}: a robot model is a mapping, got {type(data).__name__}")
        return cls.model_validate(data)


DEFAULT_ROBOT = RobotModel()
