"""The interface between the robot agent and a robot: simulated (`sim`) or ROS 2 (`ros2`).

Sensor data arrives on the robot's schedule, not the agent's: a simulator's
physics thread or ROS 2 subscription callbacks fill it in, and the agent
blocks in `read_scan` until the next scan is there. Commands go the other way
through `apply`, which only records the command: the driver (or the robot's
base controller) keeps executing it until the next one.

Stamps are seconds on the robot's monotonic clock (`time.monotonic()`), the
clock the agent measures command ages with; a ROS 2 driver stamps a message
when it receives it (or converts its header stamp to that clock).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from common.robot import ScanGeometry


@dataclass(frozen=True)
class OdomReading:
    """Robot pose in the odom frame and body velocities at `stamp`."""

    stamp: float
    x: float
    y: float
    yaw: float
    v: float
    w: float
    frame_id: str = "odom"


@dataclass(frozen=True)
class SensorFrame:
    """One scan and the odometry at its acquisition (what the agent sends as a pair)."""

    stamp: float
    ranges: np.ndarray  # float32; NaN / +-inf as in ROS
    geometry: ScanGeometry
    odom: OdomReading


@dataclass(frozen=True)
class GoalPose:
    """A navigation goal for the edge's global planner."""

    x: float
    y: float
    yaw: float = 0.0
    frame_id: str = "map"
    request: int = 0  # a driver's count of goals asked for: the same pose asked again is new


class Driver(ABC):
    """A robot as the agent sees it. `apply` may be called from any one thread at a time."""

    @abstractmethod
    def read_scan(self, timeout: float) -> SensorFrame | None:
        """The newest scan not returned before, waiting up to `timeout` s (None if none came).

        Scans that arrived while nobody read are skipped: a scan is worth
        sending only while it is the newest.
        """

    @abstractmethod
    def read_odom(self) -> OdomReading:
        """The latest odometry, without waiting."""

    @abstractmethod
    def apply(self, v: float, w: float, state: str) -> None:
        """Command body velocities (m/s, rad/s); `state` says why (for logs and trajectories)."""

    def goal(self) -> GoalPose | None:
        """The goal this robot should be sent to, if it has one."""
        return None

    def close(self) -> None:  # noqa: B027 - optional: drivers without resources need nothing
        """Release the robot (stop threads, close connections)."""
