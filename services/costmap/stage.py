"""The costmap stage: one rolling-window LayeredCostmap per robot, no network in it.

``CostmapStage.update(scan, odom) -> Costmap`` is what the costmap service wraps; the
simulator composes the same call in-process, so training and deployment see the same grid.
"""

from __future__ import annotations

import time
from collections.abc import Callable

from common.costmap import CostmapParams, LayeredCostmap
from common.grid import OccupancyGrid
from common.messages import Costmap, LaserScan, Odometry, TraceEntry

STAGE_NAME = "costmap"


class CostmapStage:
    """Turns each robot's (scan, odometry) into its local costmap message."""

    def __init__(
        self,
        params: CostmapParams | None = None,
        static_map: OccupancyGrid | None = None,
        clock: Callable[[], float] = time.time,
    ):
        self.params = params or CostmapParams()
        self.static_map = static_map
        self._clock = clock  # wall clock of the edge host, for trace entries
        self._costmaps: dict[str, LayeredCostmap] = {}

    def update(self, scan: LaserScan, odom: Odometry) -> Costmap:
        """Integrate one scan at the odometry pose; the message echoes the scan's header."""
        t_in = self._clock()
        if scan.robot_id != odom.robot_id:
            raise ValueError(f"scan of {scan.robot_id!r} with odometry of {odom.robot_id!r}")
        grid = self._costmap_of(scan.robot_id).update(
            scan.ranges,
            scan.angle_min,
            scan.angle_increment,
            scan.range_min,
            scan.range_max,
            odom.x,
            odom.y,
            odom.yaw,
            sensor_offset=(scan.sensor_x, scan.sensor_y, scan.sensor_yaw),
        )
        trace = TraceEntry(stage=STAGE_NAME, t_in=t_in, t_out=self._clock())
        return Costmap(
            **scan.derived_header(trace),
            resolution=grid.resolution,
            origin_x=grid.origin_x,
            origin_y=grid.origin_y,
            data=grid.data,
            robot_x=odom.x,
            robot_y=odom.y,
            robot_yaw=odom.yaw,
            robot_v=odom.v,
            robot_w=odom.w,
        )

    def forget(self, robot_id: str) -> None:
        """Drop a robot's costmap (robot gone); it starts empty if the robot returns."""
        self._costmaps.pop(robot_id, None)

    @property
    def robots(self) -> list[str]:
        return sorted(self._costmaps)

    def _costmap_of(self, robot_id: str) -> LayeredCostmap:
        costmap = self._costmaps.get(robot_id)
        if costmap is None:
            costmap = self._costmaps[robot_id] = LayeredCostmap(self.params, self.static_map)
        return costmap
