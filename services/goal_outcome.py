"""Goal outcomes at the edge: each robot's goal followed until it is reached, aborted or
cancelled, with recovery behaviours tried in order while the robot is stuck.

The edge decides because it holds the plan and sees every tick; what a recovery moves is
decided where the freshest data is (docs/protocol.md, "Goal outcomes"):

- ``back_off``, ``turn_to_free``, ``turn_to_path``, ``wait``: motions of the robot itself,
  from its own odometry trail and raw scan, each command through its shield
  (robot_agent.recovery). While one runs, the tick's waypoint carries its name and the
  inference stage answers with a zero command tagged ``recovery:<name>`` carrying the
  plan's direction (``plan_bearing``), so the robot moves only while fresh commands come.
  A ``turn_to_path`` ends once the robot has moved ``turn_done_m`` from where it began:
  facing the plan and on along it, it is free.
- ``clear_and_replan``: the robot's costmap is dropped (its obstacle layer rebuilt from the
  next scan) and the global plan made again; ``sp_handoff``: a robot on the SAC planner is
  planned by SP for a short stretch.

A goal is aborted at once when its first plan fails because the goal lies in an obstacle
of the static map or outside the map. When its first plan finds no path (or the goal lies
in an obstacle seen only now: a pedestrian standing on it), the robot holds still while
the obstacle layer is cleared and the plan made again every ``no_plan_retry_s``,
``no_plan_retries`` times, as Nav2 retries its planner; a goal still without a plan
``GoalParams.no_plan_bound_s`` after its first tick is aborted ``no plan``. When stuck
with every recovery tried since its last progress (or ``max_recoveries`` run in all), it is
aborted ``stuck after K recoveries``, at most ``GoalParams.abort_bound_s`` after that
progress. An ended goal
stays ended: its ticks get a zero command, and re-sending its goal_id does not restart it.
"""

from __future__ import annotations

import logging
import math
import threading
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

from pydantic import BaseModel, Field, field_validator

from common.messages import (
    RECOVERY_BEHAVIOURS,
    GoalOutcome,
    GoalResult,
    ShieldVerdict,
    Waypoint,
)
from services.progress import TIME_TOLERANCE_S, ProgressChecker, ProgressParams

log = logging.getLogger(__name__)

# Why a goal's first plan ends it at once (global_planner.PlanStatus -> reason): nothing the
# robot or a pedestrian does can change these.
IMMEDIATE_ABORTS = {
    "goal_blocked": "goal in an obstacle",
    "goal_outside_map": "no plan: goal outside the map",
    "start_outside_map": "no plan: robot outside the map",
}
# Plan failures that an obstacle seen now may cause and its leaving may end: retried, then
# the goal is aborted with this reason. "goal_blocked_now" is review_goal's name for a goal
# blocked by the obstacle layer only (the static map alone leaves it free).
GOAL_BLOCKED_NOW = "goal_blocked_now"
RETRIED_PLAN_FAILURES = {
    "no_path": "no plan",
    GOAL_BLOCKED_NOW: "no plan: goal in an obstacle seen now",
}
EVENTS = ("stuck", "recoveries", "reached", "aborted", "cancelled")


class RecoveryParams(BaseModel):
    order: list[str] = Field(
        default_factory=lambda: ["back_off", "turn_to_free", "wait", "clear_and_replan"],
        description="Recoveries tried on a stuck robot, in this order, for a planner without "
        "an order of its own in planner_orders (sp_handoff only ever for SAC).",
    )
    planner_orders: dict[str, list[str]] = Field(
        default_factory=lambda: {
            "sac": [
                "turn_to_path",
                "sp_handoff",
                "back_off",
                "turn_to_free",
                "wait",
                "clear_and_replan",
            ],
            "dwa": ["clear_and_replan", "back_off", "turn_to_free", "wait"],
        },
        description="A planner's own order instead of `order`. SAC's starts with turn_to_path, "
        "a several-point turn towards the plan's way on, which frees a policy wedged across a "
        "tight turn that neither it, nor SP, nor a back-off gets out; then the SP planner, "
        "for a policy asking again and again for a motion the shield refuses; a back-off and "
        "a turn to free space for a robot creeping into a gap too narrow for it, as in BARN "
        "worlds 138 and 214. DWA's starts with clear_and_replan, which leaves DWA driving "
        "(as Nav2 clears the costmap before anything else): DWA creeping past an obstacle at "
        "a few cm/s reads as stuck and frees itself in the retry window, where a back-off "
        "would cost it seconds; then, its way blocked by a pedestrian that stopped, it backs "
        "off and turns to free space (turned towards the plan it would face the pedestrian "
        "again; docs/results.md).",
    )
    back_off_s: float = Field(2.5, ge=0, description="Time given to back_off, s.")
    turn_to_free_s: float = Field(3.0, ge=0, description="Time given to turn_to_free, s.")
    turn_to_path_s: float = Field(3.0, ge=0, description="Time given to turn_to_path, s.")
    wait_s: float = Field(2.0, ge=0, description="Time to wait for a moving obstacle, s.")
    clear_and_replan_s: float = Field(
        0.0, ge=0, description="Time given to clear_and_replan (0: one tick), s."
    )
    sp_handoff_s: float = Field(5.0, ge=0, description="Time the SP planner drives, s.")
    turn_done_m: float = Field(
        0.2,
        gt=0,
        description="A turn_to_path ends once the robot is this far from where it started, m: "
        "facing the plan, it drives on along it (robot_agent.recovery) and is free, so the "
        "planner takes over; farther than the turn's own shunts (0.15 m) go.",
    )
    max_recoveries: int = Field(10, ge=0, description="Recoveries per goal before aborting.")

    @field_validator("order")
    @classmethod
    def _known(cls, order: list[str]) -> list[str]:
        unknown = sorted(set(order) - set(RECOVERY_BEHAVIOURS))
        if unknown:
            raise ValueError(f"unknown recoveries {unknown}: choose from {RECOVERY_BEHAVIOURS}")
        return order

    @field_validator("planner_orders")
    @classmethod
    def _all_known(cls, orders: dict[str, list[str]]) -> dict[str, list[str]]:
        for order in orders.values():
            cls._known(order)
        return orders

    def order_for(self, planner: str) -> list[str]:
        """The recoveries a robot on `planner` is given, in order (sp_handoff still only
        where the planner is SAC)."""
        return self.planner_orders.get(planner, self.order)

    def duration(self, name: str) -> float:
        return getattr(self, f"{name}_s")


class GoalParams(BaseModel):
    progress: ProgressParams = Field(default_factory=ProgressParams)
    recovery: RecoveryParams = Field(default_factory=RecoveryParams)
    result_period_s: float = Field(
        1.0, gt=0, description="GoalResult re-sent this often while nothing changes, s."
    )
    no_plan_retries: int = Field(
        5,
        ge=0,
        description="Times a goal whose first plan failed (no path, or its goal in an obstacle "
        "seen now) has the obstacle layer cleared and is planned again before it is aborted "
        "'no plan' (0: aborted at its first tick).",
    )
    no_plan_retry_s: float = Field(
        1.0,
        gt=0,
        description="Between those retries, s: 5 x 1 s lets a pedestrian standing in the only "
        "passage walk on (Nav2's planner recovery clears the costmap and replans too).",
    )

    def no_plan_bound_s(self) -> float:
        """Robot time from a goal's first tick to its 'no plan' abort while no plan is found, s
        (5 s with the defaults); the first retry is at that first tick."""
        return self.no_plan_retries * self.no_plan_retry_s

    def recoveries_for(self, planner: str, has_sp: bool = True) -> list[str]:
        """The recoveries a stuck robot on `planner` gets, in order, before it is aborted."""
        rp = self.recovery
        order = rp.order_for(planner)
        names = [n for n in order if n != "sp_handoff" or (planner == "sac" and has_sp)]
        return names[: rp.max_recoveries]

    def abort_bound_s(self, planner: str = "sac", has_sp: bool = True) -> float:
        """Worst-case robot time from a goal's last progress to its abort, s: the progress
        window, then for each recovery its own time and the retry window that judges it.
        The supervisor schedules every phase from the previous one's deadline, so a robot
        that never moves is aborted at the first tick at or after this bound (refused
        commands only make it sooner). 55.5 s for SAC with the defaults, 37.5 s for DWA/SP."""
        p = self.progress
        return p.progress_timeout_s + sum(
            self.recovery.duration(n) + p.retry_timeout_s
            for n in self.recoveries_for(planner, has_sp)
        )


@dataclass
class _Followed:
    """One robot's current goal."""

    goal_id: int
    checker: ProgressChecker
    outcome: GoalOutcome = "active"
    reason: str = ""
    recoveries: int = 0
    recovery: str | None = None
    recovery_until: float = 0.0
    recovery_refused: int = 0  # ticks in a row the shield refused the running recovery's commands
    recovery_from: tuple[float, float] = (0.0, 0.0)  # where the running recovery started
    next_index: int = 0  # into the recovery order; back to 0 after progress
    progressed_at_recovery: int = 0
    first_tick: bool = True
    planned: bool = False  # a plan has been found for it
    plan_failed_at: float | None = None  # its first tick, when that tick had no plan
    plan_retries: int = 0
    sent_at: float = -math.inf
    changed: bool = True
    history: list[str] = field(default_factory=list)  # recoveries started, in order


class GoalSupervisor:
    """Follows every robot's goal; `review` is called once per tick with the tick's waypoint."""

    def __init__(
        self,
        params: GoalParams | None = None,
        *,
        clear_obstacles: Callable[[str], None] | None = None,
        request_replan: Callable[[str], None] | None = None,
        has_sp: bool = True,
    ):
        self.params = params or GoalParams()
        self._clear = clear_obstacles
        self._replan = request_replan
        self._has_sp = has_sp
        self._robots: dict[str, _Followed] = {}
        self._cancelled: dict[str, int] = {}  # robot -> goal id cancelled before its first tick
        self.counters: Counter[str] = Counter()
        # robot -> (goal id, whether that goal lies in an obstacle of the static map): asked
        # once per goal, while it awaits its first plan (blocked_by_map).
        self._map_blocked: dict[str, tuple[int, bool]] = {}
        # Cancels come on a subscriber's thread, ticks on the pipeline's; nothing is called
        # out while it is held but the stages' clear and replan, which take no lock of ours.
        self._lock = threading.Lock()

    def cancel(self, robot_id: str, goal_id: int) -> bool:
        """End `goal_id` of this robot as cancelled; False if it is not its active goal (a
        goal not seen yet is cancelled on its first tick)."""
        with self._lock:
            return self._cancel(robot_id, goal_id)

    def _cancel(self, robot_id: str, goal_id: int) -> bool:
        followed = self._robots.get(robot_id)
        if followed is None or followed.goal_id != goal_id:
            self._cancelled[robot_id] = goal_id
            return False
        if followed.outcome != "active":
            return False
        self._end(robot_id, followed, "cancelled", "cancelled on request")
        return True

    def forget(self, robot_id: str) -> None:
        with self._lock:
            self._robots.pop(robot_id, None)
            self._cancelled.pop(robot_id, None)
            self._map_blocked.pop(robot_id, None)

    def awaits_first_plan(self, robot_id: str, goal_id: int) -> bool:
        """Whether this goal is new or active and has never had a plan."""
        with self._lock:
            followed = self._robots.get(robot_id)
            if followed is None or followed.goal_id != goal_id:
                return True
            return followed.outcome == "active" and not followed.planned

    def blocked_by_map(self, robot_id: str, goal_id: int, check: Callable[[], bool]) -> bool:
        """Whether this goal lies in an obstacle of the static map: `check()` answers, once
        per goal (it may search the map), the answer is kept for the goal's next ticks."""
        with self._lock:
            known = self._map_blocked.get(robot_id)
        if known is not None and known[0] == goal_id:
            return known[1]
        blocked = check()  # outside the lock: it plans
        with self._lock:
            self._map_blocked[robot_id] = (goal_id, blocked)
        return blocked

    def history(self, robot_id: str) -> list[str]:
        """The recoveries started for this robot's current goal, in order."""
        with self._lock:
            followed = self._robots.get(robot_id)
            return list(followed.history) if followed else []

    def snapshot(self) -> dict[str, dict]:
        """Per robot: its goal's id, outcome, reason, recoveries and the recovery running."""
        with self._lock:
            return self._snapshot()

    def health(self) -> dict:
        """The health fields: ``goals`` (the snapshot) and the event counts."""
        with self._lock:
            return {"goals": self._snapshot(), **{e: self.counters[e] for e in EVENTS}}

    def _snapshot(self) -> dict[str, dict]:
        return {
            robot_id: {
                "goal_id": f.goal_id,
                "outcome": f.outcome,
                "reason": f.reason,
                "recoveries": f.recoveries,
                "recovery": f.recovery,
            }
            for robot_id, f in sorted(self._robots.items())
        }

    def review(
        self,
        waypoint: Waypoint,
        position: tuple[float, float],
        shield: ShieldVerdict,
        plan_status: str | None,
        planner: str,
    ) -> tuple[Waypoint, GoalResult | None]:
        """The waypoint to plan this tick on (with the recovery running, or the goal's end)
        and the GoalResult to send now (None: nothing new, and not due)."""
        with self._lock:
            return self._review(waypoint, position, shield, plan_status, planner)

    def _review(self, waypoint, position, shield, plan_status, planner):
        robot_id, t = waypoint.robot_id, waypoint.stamp
        followed = self._robots.get(robot_id)
        if followed is None or followed.goal_id != waypoint.goal_id:
            followed = self._follow(robot_id, waypoint.goal_id, position, t)
        if followed.outcome == "active":
            self._advance(robot_id, followed, waypoint, position, t, shield, plan_status, planner)
        update: dict = {"goal_outcome": followed.outcome}
        if followed.outcome == "active" and followed.recovery is not None:
            update["recovery"] = followed.recovery
        return waypoint.model_copy(update=update), self._result(robot_id, followed, t)

    # --- the state machine -------------------------------------------------------------------

    def _follow(self, robot_id: str, goal_id: int, position, t: float) -> _Followed:
        followed = _Followed(goal_id, ProgressChecker(self.params.progress))
        followed.checker.reset(*position, t)
        self._robots[robot_id] = followed
        if self._cancelled.pop(robot_id, None) == goal_id:
            self._end(robot_id, followed, "cancelled", "cancelled on request")
        return followed

    def _advance(
        self, robot_id, followed: _Followed, waypoint, position, t, shield, plan_status, planner
    ) -> None:
        first, followed.first_tick = followed.first_tick, False
        if waypoint.goal_reached:
            self._end(robot_id, followed, "reached", "")
            return
        if first and not waypoint.plan_ok and plan_status in IMMEDIATE_ABORTS:
            self._end(robot_id, followed, "aborted", IMMEDIATE_ABORTS[plan_status])
            return
        if not followed.planned:
            if waypoint.plan_ok:
                followed.planned = True
                if followed.plan_failed_at is not None:  # it starts now: a full window
                    followed.checker.reset(*position, t)
            elif plan_status in RETRIED_PLAN_FAILURES and (
                first or followed.plan_failed_at is not None
            ):
                self._retry_plan(robot_id, followed, t, plan_status)
                return
        if followed.recovery is not None:
            refused = followed.recovery == "sp_handoff" and shield == "shield_stop"
            followed.recovery_refused = followed.recovery_refused + 1 if refused else 0
            if followed.recovery_refused >= self.params.progress.max_refused_ticks:
                # The SP planner's commands are refused as the policy's were: it is not
                # driving, so its remaining time goes to the next recovery.
                followed.recovery_until = min(followed.recovery_until, t)
            moved = math.dist(position, followed.recovery_from)
            if followed.recovery == "turn_to_path" and moved >= self.params.recovery.turn_done_m:
                followed.recovery_until = min(followed.recovery_until, t)  # free: plan again
            if t < followed.recovery_until - TIME_TOLERANCE_S:
                return
            log.info("robot %s: recovery %s ended", robot_id, followed.recovery)
            followed.recovery = None
            followed.changed = True
            # The retry window runs from the recovery's scheduled end, not from the tick that
            # noticed it, so tick rounding never adds up over the recoveries (abort_bound_s).
            followed.checker.reset(*position, followed.recovery_until, after_recovery=True)
            followed.progressed_at_recovery = followed.checker.progressed
        stuck = followed.checker.update(*position, t, shield)
        if followed.checker.progressed > followed.progressed_at_recovery:
            followed.next_index = 0  # it moved on since: the recoveries start over
        if stuck:
            self.counters["stuck"] += 1
            # Stuck since the window ran out, or now when refusals declared it sooner.
            since = min(t, followed.checker.deadline)
            self._recover(
                robot_id, followed, since, position, waypoint.plan_ok, plan_status, planner
            )

    def _recover(
        self, robot_id, followed: _Followed, since, position, plan_ok, plan_status, planner
    ) -> None:
        rp = self.params.recovery
        name = self._next_recovery(followed, planner)
        if name is None or followed.recoveries >= rp.max_recoveries:
            reason = f"stuck after {followed.recoveries} recoveries"
            if not plan_ok:
                reason += f", no plan ({plan_status})"
            self._end(robot_id, followed, "aborted", reason)
            return
        followed.recovery = name
        followed.recovery_until = since + rp.duration(name)
        followed.recovery_refused = 0
        followed.recovery_from = position
        followed.recoveries += 1
        followed.history.append(name)
        followed.changed = True
        self.counters["recoveries"] += 1
        log.info(
            "robot %s: stuck on goal %d; recovery %d: %s",
            robot_id,
            followed.goal_id,
            followed.recoveries,
            name,
        )
        if name == "clear_and_replan":
            if self._clear is not None:
                self._clear(robot_id)
            if self._replan is not None:
                self._replan(robot_id)

    def _retry_plan(self, robot_id: str, followed: _Followed, t: float, status: str) -> None:
        """A goal still without its first plan: clear and replan on schedule, then abort."""
        p = self.params
        if followed.plan_failed_at is None:
            followed.plan_failed_at = t
        elapsed = t - followed.plan_failed_at
        if elapsed >= p.no_plan_bound_s() - 1e-9:
            self._end(robot_id, followed, "aborted", RETRIED_PLAN_FAILURES[status])
            return
        if elapsed < followed.plan_retries * p.no_plan_retry_s - 1e-9:
            return
        followed.plan_retries += 1
        log.info(
            "robot %s: goal %d has no plan (%s); clear and replan %d of %d",
            robot_id,
            followed.goal_id,
            status,
            followed.plan_retries,
            p.no_plan_retries,
        )
        if self._clear is not None:
            self._clear(robot_id)
        if self._replan is not None:
            self._replan(robot_id)

    def _next_recovery(self, followed: _Followed, planner: str) -> str | None:
        order = self.params.recovery.order_for(planner)
        while followed.next_index < len(order):
            name = order[followed.next_index]
            followed.next_index += 1
            if name != "sp_handoff" or (planner == "sac" and self._has_sp):
                return name
        return None

    def _end(self, robot_id: str, followed: _Followed, outcome: GoalOutcome, reason: str) -> None:
        followed.outcome, followed.reason = outcome, reason
        followed.recovery = None
        followed.changed = True
        self.counters[outcome] += 1
        log.info(
            "robot %s: goal %d %s%s",
            robot_id,
            followed.goal_id,
            outcome,
            f" ({reason})" * bool(reason),
        )

    def _result(self, robot_id: str, followed: _Followed, t: float) -> GoalResult | None:
        if not followed.changed and t - followed.sent_at < self.params.result_period_s:
            return None
        followed.changed, followed.sent_at = False, t
        return GoalResult(
            robot_id=robot_id,
            stamp=t,
            goal_id=followed.goal_id,
            outcome=followed.outcome,
            reason=followed.reason,
            recoveries=followed.recoveries,
            recovery=followed.recovery,
        )


def review_goal(
    goals: GoalSupervisor,
    waypoint_stage,
    waypoint: Waypoint,
    position: tuple[float, float],
    shield: ShieldVerdict,
    planner: str,
) -> tuple[Waypoint, GoalResult | None]:
    """`goals.review` of one tick, with the plan status of the robot's plan in the stage
    (a services.waypoint.stage.WaypointStage)."""
    plan = waypoint_stage.plan_of(waypoint.robot_id)
    status = plan.status if plan else None
    robot_id, goal_id = waypoint.robot_id, waypoint.goal_id
    if status == "goal_blocked" and goals.awaits_first_plan(robot_id, goal_id):
        check = lambda: _blocked_by_the_map(waypoint_stage, waypoint, position)  # noqa: E731
        if not goals.blocked_by_map(robot_id, goal_id, check):
            status = GOAL_BLOCKED_NOW
    return goals.review(waypoint, position, shield, status, planner)


def _blocked_by_the_map(waypoint_stage, waypoint: Waypoint, position) -> bool:
    """Whether the goal lies in an obstacle of the static map itself (not only in one seen
    now): planned again on the static map alone, which stops before its search when the
    goal is blocked there. Without a static map only obstacles seen now can block it."""
    planner = waypoint_stage.planner
    if planner.static_map is None:
        return False
    return planner.plan(position, (waypoint.goal_x, waypoint.goal_y)).status == "goal_blocked"
