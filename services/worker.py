"""The edge worker: a robot's whole pipeline in one process, robots shared by rendezvous.

A worker serves the robots it owns (`services.sharding`: the highest-weight live workers
of each robot id, `replicas` of them). For each of them it pairs the odometry and the
scan of a tick by seq, updates the robot's costmap, then its waypoint (with the robot's
latest goal), and plans every ready robot in one batch (one forward pass for all robots
on the SAC policy): the stages hand over in memory, without the Zenoh hops and the
encoding that `serve --only` deployments pay between separate services.

No batching wait: the worker takes whatever ticks are ready when it is free, and while it
prepares their costmaps and waypoints, the ticks that arrive join the same batch (for up to
`gather_budget_ms`), so under load one forward pass plans many robots; a lone robot's tick
is planned as soon as it is prepared. A tick that waited longer than
`pair_deadline_ms` is not planned (``dropped_late``): its answer would come too late.
Past its capacity a worker refuses the robots beyond it (services.admission): each tick
of a refused robot gets a `Refusal` instead of being planned (``refused``).

Goals and planner choices of every alive robot are kept, owned or not, so a robot that
comes to this worker (its owner left) is served from its next tick; its costmap starts
anew from that scan. A robot that moves to another worker has its costmap, plan and
state history dropped here (``moved_away``).
"""

from __future__ import annotations

import os
import time
from typing import TYPE_CHECKING

import zenoh

from common.keys import Topic
from common.messages import (
    Goal,
    GoalCancel,
    GoalResult,
    LaserScan,
    Odometry,
    Refusal,
    VelocityCommand,
)
from common.metrics import BATCH_SIZE
from services.admission import Admission
from services.base import COMMAND_QOS, STAGE_QOS, SeqPairs, ZenohService
from services.costmap.stage import CostmapStage
from services.goal_outcome import GoalSupervisor, review_goal
from services.inference.service import PlannerChoice
from services.inference.stage import InferenceStage, Pair, plan_or_each
from services.latency_compensation import compensate
from services.sharding import WORKER_SERVICE, Membership
from services.waypoint.stage import WaypointStage

if TYPE_CHECKING:
    from services.edge import EdgeSettings


class PipelineWorker(ZenohService):
    name = WORKER_SERVICE
    events = (
        "dropped_stale",
        "dropped_late",
        "unpaired",
        "no_goal",
        "batches",
        "planned",
        "moved_away",
        "refused",
        "refused_unheard",
        "released",
    )

    def __init__(
        self,
        session: zenoh.Session,
        costmap: CostmapStage,
        waypoint: WaypointStage,
        inference: InferenceStage,
        settings: EdgeSettings,
        replicas: int = 1,
    ):
        super().__init__(session, settings)
        self.costmap_stage, self.waypoint_stage, self.inference_stage = (
            costmap,
            waypoint,
            inference,
        )
        self.max_batch = settings.max_batch
        self.pair_deadline_s = settings.pair_deadline_ms / 1000.0
        self.latency_compensation = settings.latency_compensation
        self.gather_budget_s = settings.gather_budget_ms / 1000.0
        self.membership = Membership(
            self.instance, replicas, self._let_go_of_unowned, settings.balance_robots
        )
        self.admission = Admission(settings.admission)
        self._pairs: SeqPairs[Odometry, LaserScan] = SeqPairs(self.counters)
        self._ticks = self.new_slot()  # robot_id -> (Odometry, LaserScan) of one seq
        self._goals: dict[str, Goal] = {}
        self._served: set[str] = set()  # robots whose pipeline state this worker holds
        self._results_due: dict[str, GoalResult] = {}  # sent after the tick's command
        self._refused_at: dict[str, float] = {}  # robot -> when its last Refusal was sent
        self.goals = GoalSupervisor(
            settings.goals,
            clear_obstacles=costmap.forget,
            request_replan=waypoint.request_replan,
            has_sp="sp" in inference.planners,
        )

    # --- ZenohService hooks ----------------------------------------------------------------

    def declare_inputs(self) -> None:
        self._declared.append(self.membership.watch(self.session, self.prefix))
        # Every worker hears every robot's ticks: only its own share is decoded, and of a
        # refused robot only the tick its next Refusal answers.
        self.subscribe(Topic.ODOM, Odometry, self._on_odometry, wants=self._hears)
        self.subscribe(Topic.SCAN, LaserScan, self._on_scan, wants=self._serves)
        self.subscribe(Topic.GOAL, Goal, self._on_goal)
        self.subscribe(Topic.CANCEL, GoalCancel, lambda rid, c: self.goals.cancel(rid, c.goal_id))
        self.subscribe(Topic.PLANNER, PlannerChoice, self._on_planner_choice)
        self.spawn_worker("pipeline", self._serve_ready)

    def forget_robot(self, robot_id: str) -> None:
        self._drop_pipeline(robot_id)
        self._refused_at.pop(robot_id, None)
        self.admission.release(robot_id)
        if self.membership.forget(robot_id):  # the shares rebalance: one may move away
            self._move_away(self._unowned())
        self.inference_stage.forget(robot_id)
        self._goals.pop(robot_id, None)
        self.goals.forget(robot_id)

    def robot_arrived(self, robot_id: str) -> None:
        if self.membership.robot_arrived(robot_id):  # the shares rebalance
            self._let_go_of_unowned()

    def health(self) -> dict:
        health = super().health()
        with self._lock:
            health["owned"] = sorted(self._served)
        health["workers"] = sorted(self.membership.workers)
        health["pid"] = os.getpid()
        health.update(self.goals.health())
        background = self.waypoint_stage.background
        if background is not None:  # the planner process (services.waypoint.background)
            health["planner"] = background.health()
        cost = self.admission.cost_s
        health["admission"] = {
            "admitted": len(self.admission.admitted),
            "capacity": self.admission.capacity,
            "cost_ms": None if cost is None else round(1000.0 * cost, 3),
        }
        return health

    # --- inputs (under the service lock) ---------------------------------------------------

    def _on_odometry(self, robot_id: str, odometry: Odometry) -> None:
        # Admission is decided at a tick's odometry (its scan, the large half, shares its seq
        # and stamp): a refused robot's scans are then not even decoded (`_serves`).
        if not self.membership.owns(robot_id):
            return
        if not self.admission.admit(robot_id):
            self._refuse(odometry)
            return
        self._queue(robot_id, self._pairs.add_first(robot_id, odometry.seq, odometry))

    def _on_scan(self, robot_id: str, scan: LaserScan) -> None:
        if self.membership.owns(robot_id):
            self._queue(robot_id, self._pairs.add_second(robot_id, scan.seq, scan))

    def _hears(self, robot_id: str) -> bool:
        """Is this robot's odometry worth decoding: its own, and admitted, or room for it, or
        its refusal due again (one per `retry_after_s`, which the Refusal tells it: the
        robot stays stopped and `edge_full` in between, as no command comes)?"""
        if not self.membership.owns(robot_id):
            return False
        if self.admission.would_admit(robot_id):
            return True
        refused_at = self._refused_at.get(robot_id)
        if (
            refused_at is None
            or time.monotonic() - refused_at >= self.admission.params.retry_after_s
        ):
            return True
        self.counters.count("refused_unheard")
        return False

    def _serves(self, robot_id: str) -> bool:
        """Would this worker plan this robot's ticks now (its own, and admitted or room)?"""
        return self.membership.owns(robot_id) and self.admission.would_admit(robot_id)

    def _on_goal(self, robot_id: str, goal: Goal) -> None:
        self._goals[robot_id] = goal

    def _on_planner_choice(self, robot_id: str, choice: PlannerChoice) -> None:
        try:
            self.inference_stage.set_planner(robot_id, choice.planner)
        except ValueError as err:
            self.reject_input(Topic.PLANNER, robot_id, "planner", str(err))

    def _queue(self, robot_id: str, tick: tuple[Odometry, LaserScan] | None) -> None:
        if tick is not None and self._ticks.put(robot_id, tick):
            self.counters.count("dropped_stale")

    def _refuse(self, odometry: Odometry) -> None:
        refusal = Refusal(
            robot_id=odometry.robot_id,
            seq=odometry.seq,
            stamp=odometry.stamp,
            retry_after_s=self.admission.params.retry_after_s,
        )
        self.publish(odometry.robot_id, Topic.REFUSAL, refusal, COMMAND_QOS)
        self._refused_at[odometry.robot_id] = time.monotonic()
        self.counters.count("refused")

    # --- ownership -------------------------------------------------------------------------

    def _let_go_of_unowned(self, _workers: frozenset[str] | None = None) -> None:
        """Let go of the robots this worker no longer owns, after the workers or the robots
        changed (no lock held)."""
        with self._lock:
            leaving = self._unowned()
        if leaving:
            with self.stage_lock, self._lock:
                self._move_away(leaving)

    def _unowned(self) -> list[str]:
        held = self._served | set(self.admission.admitted)
        return [robot_id for robot_id in held if not self.membership.owns(robot_id)]

    def _move_away(self, leaving: list[str]) -> None:
        """Drop the pipelines of robots another worker owns now (stage and service locks
        held): their costmaps start anew there."""
        for robot_id in leaving:
            self._ticks.discard(robot_id)
            self.admission.release(robot_id)
            self._drop_pipeline(robot_id)
            self.counters.count("moved_away")

    def _drop_pipeline(self, robot_id: str) -> None:
        """Forget what the stages built of a robot (not its goal or planner choice)."""
        self.costmap_stage.forget(robot_id)
        self.waypoint_stage.forget(robot_id)
        self.inference_stage.forget_history(robot_id)
        self.goals.forget(robot_id)
        self._results_due.pop(robot_id, None)
        self._pairs.forget(robot_id)
        self._served.discard(robot_id)

    # --- the pipeline ----------------------------------------------------------------------

    def _serve_ready(self) -> None:
        ready = self._ticks.take(self.max_batch)
        if not ready:
            return
        started = time.monotonic()
        with self.stage_lock:
            pairs: list[Pair] = []
            prepared = 0
            while ready:
                prepared += self._prepare_ready(ready, pairs)
                ready = self._gather_more(started, len(pairs))
            if pairs:
                self._plan_and_send(pairs)
        released = self.admission.record_cost(time.monotonic() - started, prepared)
        for robot_id in released:
            self._ticks.discard(robot_id)
        self.counters.count("released", len(released))

    def _prepare_ready(self, ready: list, pairs: list[Pair]) -> int:
        """Costmap and waypoint of each ready tick still worth answering; how many."""
        now = time.monotonic()
        prepared = 0
        for robot_id, ready_at, (odometry, scan) in ready:
            if now - ready_at > self.pair_deadline_s:
                self.counters.count("dropped_late")
            elif self.is_alive(robot_id) and self.membership.owns(robot_id):
                prepared += 1
                self.guarded(robot_id, self._prepare, odometry, scan, pairs)
        return prepared

    def _gather_more(self, started: float, batched: int) -> list:
        """The ticks that became ready meanwhile, to share this batch's forward pass: none
        once the batch is full or its first tick has waited `gather_budget_ms` (never
        waits for a tick that is not there yet)."""
        room = self.max_batch - batched
        if batched == 0 or room <= 0 or time.monotonic() - started >= self.gather_budget_s:
            return []
        return self._ticks.take(room, timeout_s=0.0)

    def _plan_and_send(self, pairs: list[Pair]) -> None:
        self.counters.count("batches")
        self.counters.count("planned", len(pairs))
        BATCH_SIZE.labels(self.instance).observe(len(pairs))
        commands, failures = plan_or_each(self.inference_stage, pairs)
        if failures:
            self.counters.count("errors", failures)
        for command in commands:
            self.guarded(command.robot_id, self._send, command)

    def _prepare(self, odometry: Odometry, scan: LaserScan, pairs: list[Pair]) -> None:
        """The costmap and waypoint of one tick, added to `pairs` (none without a goal)."""
        robot_id = scan.robot_id
        with self._lock:
            self._served.add(robot_id)
            goal = self._goals.get(robot_id)
        costmap = self.costmap_stage.update(scan, odometry)
        costmap = compensate(costmap, odometry) if self.latency_compensation else costmap
        waypoint = self.waypoint_stage.update(costmap, goal)
        if waypoint is None:
            self.counters.count("no_goal")
            return
        if waypoint.planning:  # the goal's first plan is on its way: nothing to review yet
            pairs.append((costmap, waypoint))
            return
        planner = self.inference_stage.planner_of(robot_id)
        waypoint, result = review_goal(
            self.goals,
            self.waypoint_stage,
            waypoint,
            (odometry.x, odometry.y),
            odometry.shield,
            planner,
        )
        if result is not None:
            self._results_due[robot_id] = result
        # The plan stays in memory here; an operator's view (sacplanner dashboard) gets it.
        self.publish_if_watched(robot_id, Topic.WAYPOINT, waypoint, STAGE_QOS)
        pairs.append((costmap, waypoint))

    def _send(self, command: VelocityCommand) -> None:
        self.publish(command.robot_id, Topic.CMD_VEL, command, COMMAND_QOS)
        result = self._results_due.pop(command.robot_id, None)
        if result is not None:  # the command first: the verdict is not on its path
            self.publish(command.robot_id, Topic.GOAL_RESULT, result, COMMAND_QOS)
