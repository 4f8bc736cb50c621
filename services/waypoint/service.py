"""The waypoint service: robots' costmaps + goals in, the waypoint of each tick out.

The latest goal of each robot is kept and handed to the stage with every costmap; the stage
plans again only when the goal_id changes. Until a robot has a goal no waypoint (and so no
command) is produced for it; such ticks count as ``no_goal``. Costmaps are latest-only like
scans: one replaced before it was processed counts as ``dropped_stale``.

It follows each goal to its outcome (services.goal_outcome) and publishes the GoalResults;
the shield's verdicts come from the robots' odometry. In this split deployment the costmap
lives in another service, so ``clear_and_replan`` only plans again, and the robot's planner
choice is the inference service's, so ``sp_handoff`` is tried for every robot.
"""

from __future__ import annotations

import zenoh
from pydantic import Field

from common.keys import Topic
from common.messages import Costmap, Goal, GoalCancel, Odometry, ShieldVerdict
from services.base import COMMAND_QOS, STAGE_QOS, MapSettings, ZenohService
from services.goal_outcome import GoalParams, GoalSupervisor, review_goal
from services.waypoint.stage import WaypointStage, WaypointStageParams

VERDICTS_KEPT = 8  # shield verdicts of a robot's latest ticks, to pair with their costmaps


class WaypointServiceSettings(MapSettings):
    """Waypoint service settings (`SACP_*`; e.g. SACP_WAYPOINT__REPLAN_AFTER_TICKS)."""

    waypoint: WaypointStageParams = Field(
        default_factory=WaypointStageParams,
        description="Global planner and waypoint generator; the planner's costmap parameters "
        "are replaced by `costmap`, the local costmap's.",
    )

    goals: GoalParams = Field(
        default_factory=GoalParams,
        description="Progress checks and recoveries of robots' goals (services.goal_outcome).",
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
        self._verdicts: dict[str, dict[int, ShieldVerdict]] = {}  # robot -> seq -> verdict
        self.outcomes = GoalSupervisor(settings.goals, request_replan=stage.request_replan)

    def declare_inputs(self) -> None:
        self.subscribe(Topic.GOAL, Goal, self._on_goal)
        self.subscribe(Topic.CANCEL, GoalCancel, self._on_cancel)
        self.subscribe(Topic.ODOM, Odometry, self._on_odometry)
        self.subscribe(Topic.COSTMAP, Costmap, self._on_costmap)
        self.spawn_worker("waypoint", self._process_newest)

    def forget_robot(self, robot_id: str) -> None:
        self.stage.forget(robot_id)
        self._goals.pop(robot_id, None)
        self._verdicts.pop(robot_id, None)
        self.outcomes.forget(robot_id)

    def health(self) -> dict:
        return {**super().health(), **self.outcomes.health()}

    def _on_goal(self, robot_id: str, goal: Goal) -> None:
        self._goals[robot_id] = goal

    def _on_cancel(self, robot_id: str, cancel: GoalCancel) -> None:
        self.outcomes.cancel(robot_id, cancel.goal_id)

    def _on_odometry(self, robot_id: str, odometry: Odometry) -> None:
        verdicts = self._verdicts.setdefault(robot_id, {})
        verdicts[odometry.seq] = odometry.shield
        if len(verdicts) > VERDICTS_KEPT:
            del verdicts[min(verdicts)]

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
            shield = self._verdicts.get(costmap.robot_id, {}).get(costmap.seq, "clear")
        waypoint = self.stage.update(costmap, goal)
        if waypoint is None:
            self.counters.count("no_goal")
            return
        position = (costmap.robot_x, costmap.robot_y)
        waypoint, result = review_goal(self.outcomes, self.stage, waypoint, position, shield, "sac")
        self.publish(costmap.robot_id, Topic.WAYPOINT, waypoint, STAGE_QOS)
        if result is not None:  # after the waypoint: the verdict is not on the command's path
            self.publish(costmap.robot_id, Topic.GOAL_RESULT, result, COMMAND_QOS)
