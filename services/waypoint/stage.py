"""The waypoint stage: per-robot global plans and waypoint selection, no network in it.

``WaypointStage.update(costmap, goal) -> Waypoint`` is what the waypoint service wraps. For
each robot it keeps the goal, the plan and the waypoint generator's progress. It plans when a
goal with a new ``goal_id`` arrives, on an explicit ``request_replan``, and, when
``replan_after_ticks`` > 0, after that many consecutive ticks in which the plan failed or
every listed waypoint was blocked by obstacles seen since planning.

When there is no usable plan the message has ``plan_ok`` false and its waypoint is the robot's
own position, so a local planner that heads for it holds still.

With a ``BackgroundPlanner`` (``plan_in_background``; a pipeline worker's) the searches run
in a planner process instead of in the caller's thread: a robot with a new goal gets
``planning`` messages (no plan yet, hold still) until its plan arrives, and a robot being
replanned keeps its current plan until the new one replaces it.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, Field

from common.costmap import CostmapGrid
from common.grid import OccupancyGrid
from common.messages import MAX_PATH_POINTS, Costmap, Goal, TraceEntry, Waypoint
from services.waypoint.background import BackgroundPlanner
from services.waypoint.generator import WaypointChoice, WaypointGenerator, WaypointParams
from services.waypoint.global_planner import GlobalPlan, GlobalPlanner, GlobalPlannerParams

STAGE_NAME = "waypoint"


class WaypointStageParams(BaseModel):
    planner: GlobalPlannerParams = Field(
        default_factory=GlobalPlannerParams, description="Global planner (NavFn-style)."
    )
    waypoints: WaypointParams = Field(
        default_factory=WaypointParams, description="Waypoint generator (the paper's list of 8)."
    )
    replan_after_ticks: int = Field(
        5,
        ge=0,
        description="Replan after this many consecutive ticks with a failed plan or every listed "
        "waypoint blocked (5 ticks = 1 s at 5 Hz: a pedestrian passing by does not trigger it, a "
        "doorway that stays shut does); 0 replans only on a new goal or request.",
    )


def costmap_grid(msg: Costmap) -> CostmapGrid:
    """The grid of a Costmap message (a read-only view of its data)."""
    return CostmapGrid(msg.data, msg.resolution, msg.origin_x, msg.origin_y)


@dataclass
class _Navigation:
    """One robot's goal and plan."""

    goal: Goal
    plan: GlobalPlan
    generator: WaypointGenerator
    stale_ticks: int = 0
    replan_requested: bool = False
    pending: int | None = None  # the background request whose answer replaces `plan`


def _planning() -> GlobalPlan:
    """The plan of a goal whose first plan is being made in the background."""
    return GlobalPlan("planning", np.zeros((0, 2)), None)


class WaypointStage:
    """Global plan + waypoint generator for every robot the service handles."""

    def __init__(
        self,
        static_map: OccupancyGrid | None = None,
        params: WaypointStageParams | None = None,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.params = params or WaypointStageParams()
        self.planner = GlobalPlanner(static_map, self.params.planner)
        self._clock = clock  # the stage's own clock, for trace entries
        self._robots: dict[str, _Navigation] = {}
        self._background: BackgroundPlanner | None = None

    def plan_in_background(self, planner: BackgroundPlanner) -> None:
        """Make every plan from now on in `planner`'s process (module docstring)."""
        self._background = planner

    @property
    def background(self) -> BackgroundPlanner | None:
        return self._background

    def set_goal(self, goal: Goal, costmap: CostmapGrid, x: float, y: float) -> GlobalPlan:
        """Plan from (x, y) to a goal for ``goal.robot_id``, replacing its current plan
        (in the background: ask for it; the plan is "planning" until it comes)."""
        if self._background is None:
            nav = _Navigation(goal, self._plan(goal, costmap, x, y), self._generator())
            self._follow(nav, nav.plan)
        else:
            nav = _Navigation(goal, _planning(), self._generator())
            self._ask(nav, costmap, x, y)
        self._robots[goal.robot_id] = nav
        return nav.plan

    def request_replan(self, robot_id: str) -> None:
        """Replan at this robot's next update (ignored without a goal)."""
        if robot_id in self._robots:
            self._robots[robot_id].replan_requested = True

    def forget(self, robot_id: str) -> None:
        """Drop a robot's goal and plan (robot gone, or goal cancelled)."""
        self._robots.pop(robot_id, None)
        if self._background is not None:
            self._background.forget(robot_id)

    def plan_of(self, robot_id: str) -> GlobalPlan | None:
        nav = self._robots.get(robot_id)
        return nav.plan if nav else None

    def update(self, costmap: Costmap, goal: Goal | None) -> Waypoint | None:
        """The waypoint answering one costmap; None while the robot has never had a goal."""
        t_in = self._clock()
        if goal is not None and goal.robot_id != costmap.robot_id:
            raise ValueError(f"goal for {goal.robot_id!r} with costmap of {costmap.robot_id!r}")
        grid = costmap_grid(costmap)
        x, y = costmap.robot_x, costmap.robot_y
        nav = self._robots.get(costmap.robot_id)
        if goal is not None and (nav is None or goal.goal_id != nav.goal.goal_id):
            self.set_goal(goal, grid, x, y)
        elif nav is None:
            return None
        elif nav.pending is None and (nav.replan_requested or self._is_stale(nav)):
            self._replan(nav, grid, x, y)
        nav = self._robots[costmap.robot_id]
        self._take_answer(nav)
        choice = nav.generator.update(x, y, grid) if nav.plan.ok else None
        self._count_stale(nav, choice)
        return self._message(costmap, nav, choice, t_in)

    def _plan(self, goal: Goal, costmap: CostmapGrid, x: float, y: float) -> GlobalPlan:
        return self.planner.plan((x, y), (goal.x, goal.y), costmap)

    def _replan(self, nav: _Navigation, costmap: CostmapGrid, x: float, y: float) -> None:
        if self._background is None:
            self.set_goal(nav.goal, costmap, x, y)
        else:  # the current plan stays until the new one comes
            nav.replan_requested = False
            self._ask(nav, costmap, x, y)

    def _ask(self, nav: _Navigation, costmap: CostmapGrid, x: float, y: float) -> None:
        goal = nav.goal
        nav.pending = self._background.submit(goal.robot_id, (x, y), (goal.x, goal.y), costmap)

    def _take_answer(self, nav: _Navigation) -> None:
        """Follow the background planner's answer once it has come."""
        if nav.pending is None:
            return
        plan = self._background.take(nav.goal.robot_id, nav.pending)
        if plan is not None:
            nav.pending, nav.stale_ticks = None, 0
            nav.generator = self._generator()
            self._follow(nav, plan)

    @staticmethod
    def _follow(nav: _Navigation, plan: GlobalPlan) -> None:
        nav.plan = plan
        if plan.ok:
            nav.generator.set_path(plan.points)

    def _generator(self) -> WaypointGenerator:
        return WaypointGenerator(self.params.waypoints)

    def _is_stale(self, nav: _Navigation) -> bool:
        n = self.params.replan_after_ticks
        return n > 0 and nav.stale_ticks >= n

    @staticmethod
    def _count_stale(nav: _Navigation, choice: WaypointChoice | None) -> None:
        stale = choice is None or (choice.blocked and not choice.goal_reached)
        nav.stale_ticks = nav.stale_ticks + 1 if stale else 0

    def _message(
        self,
        costmap: Costmap,
        nav: _Navigation,
        choice: WaypointChoice | None,
        t_in: float,
    ) -> Waypoint:
        if choice is None:
            target, upcoming, reached = (costmap.robot_x, costmap.robot_y), np.zeros((0, 2)), False
        else:
            target, upcoming, reached = choice.target, choice.upcoming, choice.goal_reached
        path = nav.plan.points
        if len(path) > MAX_PATH_POINTS:  # keep the message valid for absurdly long plans
            path = path[np.linspace(0, len(path) - 1, MAX_PATH_POINTS).round().astype(int)]
        trace = TraceEntry(stage=STAGE_NAME, t_in=t_in, t_out=self._clock())
        return Waypoint(
            **costmap.derived_header(trace),
            x=float(target[0]),
            y=float(target[1]),
            path=path.astype(np.float32),
            waypoints=np.asarray(upcoming, np.float32).reshape(-1, 2),
            goal_x=nav.goal.x,
            goal_y=nav.goal.y,
            goal_id=nav.goal.goal_id,
            goal_reached=reached,
            plan_ok=nav.plan.ok,
            planning=nav.plan.status == "planning",
        )
