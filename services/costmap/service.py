"""The costmap service: robots' odometry + scans in, their local costmaps out.

A robot publishes the odometry of a tick right before its scan, both with the tick's seq;
the two are paired by seq whichever arrives first (``unpaired``: halves that never found
their other half). Only the newest pair of each robot waits for the worker: a pair replaced
before it was processed counts as ``dropped_stale``.
"""

from __future__ import annotations

import zenoh
from pydantic import Field

from common.keys import Topic
from common.messages import LaserScan, Odometry
from services.base import STAGE_QOS, MapSettings, SeqPairs, ZenohService
from services.costmap.stage import CostmapStage
from services.latency_compensation import compensate


class CostmapServiceSettings(MapSettings):
    """Costmap service settings: the shared ones, the map and the costmap parameters
    (`SACP_*`; e.g. SACP_MAP_PATH, SACP_COSTMAP__RESOLUTION)."""

    latency_compensation: bool = Field(
        False,
        description="Plan from the robot's pose predicted one reported round trip ahead "
        "(services.latency_compensation); SACP_LATENCY_COMPENSATION.",
    )


class CostmapService(ZenohService):
    name = "costmap"
    events = ("dropped_stale", "unpaired")

    def __init__(
        self, session: zenoh.Session, stage: CostmapStage, settings: CostmapServiceSettings
    ):
        super().__init__(session, settings)
        self.stage = stage
        self.latency_compensation = settings.latency_compensation
        self._pairs: SeqPairs[Odometry, LaserScan] = SeqPairs(self.counters)
        self._ticks = self.new_slot()  # robot_id -> (Odometry, LaserScan) of one seq

    def declare_inputs(self) -> None:
        self.subscribe(Topic.ODOM, Odometry, self._on_odometry)
        self.subscribe(Topic.SCAN, LaserScan, self._on_scan)
        self.spawn_worker("costmap", self._process_newest)

    def forget_robot(self, robot_id: str) -> None:
        self.stage.forget(robot_id)
        self._pairs.forget(robot_id)

    def _on_odometry(self, robot_id: str, odometry: Odometry) -> None:
        self._queue(robot_id, self._pairs.add_first(robot_id, odometry.seq, odometry))

    def _on_scan(self, robot_id: str, scan: LaserScan) -> None:
        self._queue(robot_id, self._pairs.add_second(robot_id, scan.seq, scan))

    def _queue(self, robot_id: str, tick: tuple[Odometry, LaserScan] | None) -> None:
        if tick is not None and self._ticks.put(robot_id, tick):
            self.counters.count("dropped_stale")

    def _process_newest(self) -> None:
        for robot_id, _, (odometry, scan) in self._ticks.take():
            with self.stage_lock:
                if self.is_alive(robot_id):
                    self.guarded(robot_id, self._answer_tick, scan, odometry)

    def _answer_tick(self, scan: LaserScan, odometry: Odometry) -> None:
        costmap = self.stage.update(scan, odometry)
        costmap = compensate(costmap, odometry) if self.latency_compensation else costmap
        self.publish(scan.robot_id, Topic.COSTMAP, costmap, STAGE_QOS)
