"""The inference stage: (costmap, waypoint) pairs -> velocity commands, no network in it.

Each robot drives with the planner it chose (the stage's default until it chooses). A batch
of pairs is grouped by planner and each planner's ``plan_batch`` runs once, so the SAC policy
does one forward pass for every robot that uses it.

A robot whose goal is reached or ended, or whose global plan failed or is still being made,
gets a zero command without consulting any planner; its ``planner`` field says why
(``STOP_GOAL_REACHED``, ``STOP_NO_PLAN``, ``STOP_PLANNING``, ``stop:aborted``,
``stop:cancelled``) so the robot agent and operators can tell a stop from a planned halt.
A robot running a robot-side recovery gets the zero command ``recovery:<name>`` with the
plan's direction (the robot drives the motion), one on ``sp_handoff`` is planned by SP.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence

from common.costmap import CostmapGrid
from common.gridpath import plan_bearing
from common.messages import (
    RECOVERY_PLANNER_PREFIX,
    ROBOT_RECOVERIES,
    Costmap,
    TraceEntry,
    VelocityCommand,
    Waypoint,
)
from services.inference.planners.base import LocalPlanner, PlannerInput, PlannerOutput

log = logging.getLogger(__name__)

STAGE_NAME = "inference"
STOP_GOAL_REACHED = "stop:goal_reached"
STOP_NO_PLAN = "stop:no_plan"
STOP_PLANNING = "stop:planning"  # the goal's first plan is on its way: hold still
SP_HANDOFF = ("sp_handoff", "sp")  # the recovery, and the planner it hands the robot to

Pair = tuple[Costmap, Waypoint]


def planner_input(costmap: Costmap, waypoint: Waypoint) -> PlannerInput:
    """What a local planner sees for one robot's tick, from its costmap and waypoint messages."""
    if (costmap.robot_id, costmap.seq) != (waypoint.robot_id, waypoint.seq):
        raise ValueError(
            f"costmap {costmap.robot_id}#{costmap.seq} paired with "
            f"waypoint {waypoint.robot_id}#{waypoint.seq}"
        )
    grid = CostmapGrid(costmap.data, costmap.resolution, costmap.origin_x, costmap.origin_y)
    return PlannerInput(
        costmap=grid,
        x=costmap.robot_x,
        y=costmap.robot_y,
        yaw=costmap.robot_yaw,
        v=costmap.robot_v,
        w=costmap.robot_w,
        waypoint=(waypoint.x, waypoint.y),
        path=waypoint.path,
        goal=(waypoint.goal_x, waypoint.goal_y),
        robot_id=costmap.robot_id,
        stamp=costmap.stamp,
    )


def stop_reason(waypoint: Waypoint) -> str | None:
    """Why this tick gets a zero command instead of a planned one (None: plan it)."""
    if waypoint.goal_outcome in ("aborted", "cancelled"):
        return f"stop:{waypoint.goal_outcome}"
    if waypoint.goal_reached:
        return STOP_GOAL_REACHED
    if waypoint.recovery in ROBOT_RECOVERIES:
        return RECOVERY_PLANNER_PREFIX + waypoint.recovery
    if waypoint.planning:
        return STOP_PLANNING
    if not waypoint.plan_ok:
        return STOP_NO_PLAN
    return None


class InferenceStage:
    """Per-robot planner choice and batched planning over a set of named local planners."""

    def __init__(
        self,
        planners: dict[str, LocalPlanner],
        default: str,
        clock: Callable[[], float] = time.time,
    ):
        if default not in planners:
            raise ValueError(f"default planner {default!r} is not one of {sorted(planners)}")
        self.planners = dict(planners)
        self.default = default
        self._clock = clock  # wall clock of the edge host, for trace entries
        self._choice: dict[str, str] = {}

    def warm_up(self, max_batch: int) -> None:
        """Every planner's one-time costs for batches up to ``max_batch``, paid now."""
        for planner in self.planners.values():
            planner.warm_up(max_batch)

    def set_planner(self, robot_id: str, name: str) -> None:
        """Plan this robot's next ticks with planner `name`; ValueError if none is loaded so."""
        if name not in self.planners:
            raise ValueError(f"unknown planner {name!r}: this service has {sorted(self.planners)}")
        self._choice[robot_id] = name

    def planner_of(self, robot_id: str) -> str:
        return self._choice.get(robot_id, self.default)

    def planner_for(self, waypoint: Waypoint) -> str:
        """The planner of this tick: the robot's, or SP while an sp_handoff recovery runs."""
        recovery, handoff_planner = SP_HANDOFF
        if waypoint.recovery == recovery and handoff_planner in self.planners:
            return handoff_planner
        return self.planner_of(waypoint.robot_id)

    def forget(self, robot_id: str) -> None:
        """Drop a robot's planner choice and history (robot gone); it gets the default if it
        returns."""
        self._choice.pop(robot_id, None)
        self.forget_history(robot_id)

    def forget_history(self, robot_id: str) -> None:
        """Drop what the planners remember of a robot (its past states), not its choice."""
        for planner in self.planners.values():
            planner.forget(robot_id)

    def plan(self, costmap: Costmap, waypoint: Waypoint) -> VelocityCommand:
        return self.plan_batch([(costmap, waypoint)])[0]

    def plan_batch(self, pairs: Sequence[Pair]) -> list[VelocityCommand]:
        """One command per pair, in order; each planner's plan_batch is called at most once."""
        t_in = self._clock()
        outputs: list[tuple[str, PlannerOutput] | None] = [None] * len(pairs)
        grouped: dict[str, list[int]] = {}
        for i, (_, waypoint) in enumerate(pairs):
            reason = stop_reason(waypoint)
            if reason is None:
                grouped.setdefault(self.planner_for(waypoint), []).append(i)
            else:
                outputs[i] = (reason, PlannerOutput(0.0, 0.0))
        for name, indices in grouped.items():
            inputs = [planner_input(*pairs[i]) for i in indices]
            planned = self.planners[name].plan_batch(inputs)
            for i, output in zip(indices, planned, strict=True):
                outputs[i] = (name, output)
        t_out = self._clock()
        trace = TraceEntry(stage=STAGE_NAME, t_in=t_in, t_out=t_out)
        return [
            _command(costmap, waypoint, name, output, trace)
            for (costmap, waypoint), (name, output) in zip(pairs, outputs, strict=True)
        ]


def plan_or_each(stage: InferenceStage, pairs: Sequence[Pair]) -> tuple[list[VelocityCommand], int]:
    """One batch; if it fails, each robot alone, so one bad input stops only its robot.
    Returns the commands (of the robots that could be planned) and the number of failures."""
    try:
        return stage.plan_batch(pairs), 0
    except Exception:
        log.exception("inference: a batch of %d failed, planning one by one", len(pairs))
    commands: list[VelocityCommand] = []
    failures = 1
    for costmap, waypoint in pairs:
        try:
            commands.append(stage.plan(costmap, waypoint))
        except Exception:
            log.exception("inference: planning failed for robot %s", costmap.robot_id)
            failures += 1
    return commands, failures


def _command(
    costmap: Costmap, waypoint: Waypoint, planner: str, output: PlannerOutput, trace: TraceEntry
) -> VelocityCommand:
    bearing = None
    if planner.startswith(RECOVERY_PLANNER_PREFIX) and waypoint.plan_ok:
        # Where the plan leads on, for a robot-side turn towards it.
        bearing = plan_bearing(waypoint.path, costmap.robot_x, costmap.robot_y, costmap.robot_yaw)
    return VelocityCommand(
        **waypoint.derived_header(trace),
        v=output.v,
        w=output.w,
        planner=planner,
        lost_sight=output.lost_sight,
        plan_bearing=bearing,
    )
