"""The waypoint service: robots' costmaps + goals in, the waypoint of each tick out.

The latest goal of each robot is kept and handed to the stage with every costmap; the stage
plans again only when the goal_id changes. Until a robot has a goal no waypoint (and so no
command) is produced for it; such ticks count as ``no_goal``. Costmaps are latest-only like
scans: one replaced before it was processed counts as ``dropped_stale``.
"""

from __future__ import annotations

import zenoh
from pydantic import Field

from common.keys import Topic
from common.messages import Costmap, Goal
from services.base import STAGE_QOS, MapSettings, ZenohService
from services.waypoint.stage import WaypointStage, WaypointStageParams


class WaypointServiceSettings(MapSettings):
    """Waypoint service settings (`SACP_*`; e.g. SACP_WAYPOINT__REPLAN_AFTER_TICKS)."""

    waypoint: WaypointStageParams = Field(
        default_factory=WaypointStageParams,
        description="Global planner and waypoint generator; the planner's costmap parameters "
        "are replaced by `costmap`, the local costmap's.",
    )

    def stage_params(self) -> WaypointStageParams:
        """The stage parameters, planning with the local costmap's footprint and inflation."""
        planner = self.waypoint.planner.model_copy(update={"costmap": self.costmap})
        return self.waypoint.model_copy(update={"planner": planner})


class WaypointService(ZenohService):
    name = "waypoint"
    events = ("dropped_stale", "no_goal")

    def __init__(
        self, session: zenoh.Session, stage: WaypointStage, settings: WaypointServiceSettings
    ):
        super().__init__(session, settings)
        self.stage = stage
        self._goals: dict[str, Goal] = {}
        self._costmaps = self.new_slot()  # robot_id -> Costmap

    def declare_inputs(self) -> None:
        self.subscribe(Topic.GOAL, Goal, self._on_goal)
        self.subscribe(Topic.COSTMAP, Costmap, self._on_costmap)
        self.spawn_worker("waypoint", self._process_newest)

    def forget_robot(self, robot_id: str) -> None:
        self.stage.forget(robot_id)
        self._goals.pop(robot_id, None)

    def _on_goal(self, robot_id: str, goal: Goal) -> None:
        self._goals[robot_id] = goal

    def _on_costmap(self, robot_id: str, costmap: Costmap) -> None:
        if self._costmaps.put(robot_id, costmap):
            self.counters.count("dropped_stale")

    def _process_newest(self) -> None:
        for robot_id, _, costmap in self._costmaps.take():
            with self.stage_lock:
                if self.is_alive(robot_id):
                    self.guarded(robot_id, self._answer_tick, costmap)

    def _answer_tick(self, costmap: Costmap) -> None:
        with self._lock:
            goal = self._goals.get(costmap.robot_id)
        waypoint = self.stage.update(costmap, goal)
        if waypoint is None:
            self.counters.count("no_goal")
            return
        self.publish(costmap.robot_id, Topic.WAYPOINT, waypoint, STAGE_QOS)
