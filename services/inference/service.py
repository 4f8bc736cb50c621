"""The inference service: robots' costmaps + waypoints in, velocity commands out, batched.

A robot's costmap and waypoint of the same seq make a ready pair, whichever arrives first
(``unpaired``: halves that never found their other half, e.g. costmaps of a robot without a
goal). Only the newest ready pair of each robot waits (one replaced before it was planned
counts as ``dropped_stale``).
The worker takes every ready pair, waits up to ``batch_window_ms`` for more robots or until
``max_batch`` are ready, drops pairs that waited longer than ``pair_deadline_ms``
(``dropped_late``) and plans the rest in one ``InferenceStage.plan_batch``: one forward pass
of the SAC policy for all robots that use it.

Each robot picks its planner at run time on ``sacp/robot/{id}/planner`` with the msgpack map
``{"planner": "sac" | "dwa" | "sp"}``; a name this service has not loaded is rejected.
"""

from __future__ import annotations

import logging
import time

import zenoh
from pydantic import Field

from common.keys import Topic
from common.messages import Costmap, Name, VelocityCommand, Waypoint, WireModel
from common.metrics import BATCH_SIZE
from services.base import COMMAND_QOS, SeqPairs, ServiceSettings, ZenohService
from services.inference.registry import PLANNER_NAMES
from services.inference.stage import InferenceStage, Pair, plan_or_each

log = logging.getLogger(__name__)


class PlannerChoice(WireModel):
    """Payload of `sacp/robot/{id}/planner`: the local planner this robot wants."""

    planner: Name


class InferenceServiceSettings(ServiceSettings):
    """Inference service settings (`SACP_*`; e.g. SACP_PLANNER, SACP_BATCH_WINDOW_MS)."""

    planner: str = Field(
        "sac", description=f"Planner of robots that did not choose one: {', '.join(PLANNER_NAMES)}."
    )
    extra_planners: list[str] = Field(
        default_factory=lambda: ["dwa", "sp"],
        description="Planners also loaded, for robots to choose at run time (the default "
        "planner is always loaded).",
    )
    policy_path: str | None = Field(
        None, description="SAC policy checkpoint (default: the shipped models/sacplanner-drq.pt)."
    )
    batch_window_ms: float = Field(
        2.0,
        ge=0,
        description="How long the worker waits for more robots once one is ready, ms: the "
        "latency a robot may pay so that others share its forward pass.",
    )
    max_batch: int = Field(64, ge=1, description="Most robots planned in one batch.")
    pair_deadline_ms: float = Field(
        150.0,
        gt=0,
        description="A ready pair not planned within this is dropped, ms (under a 200 ms "
        "tick: the robot's next scan is on its way and its answer is the useful one).",
    )

    def planner_names(self) -> list[str]:
        """The planners to load, default first, each once."""
        return list(dict.fromkeys([self.planner, *self.extra_planners]))


class InferenceService(ZenohService):
    name = "inference"
    events = ("dropped_stale", "dropped_late", "unpaired", "batches")

    def __init__(
        self, session: zenoh.Session, stage: InferenceStage, settings: InferenceServiceSettings
    ):
        super().__init__(session, settings)
        self.stage = stage
        self.batch_window_s = settings.batch_window_ms / 1000.0
        self.max_batch = settings.max_batch
        self.pair_deadline_s = settings.pair_deadline_ms / 1000.0
        self._pairs: SeqPairs[Costmap, Waypoint] = SeqPairs(self.counters)
        self._ready = self.new_slot()  # robot_id -> (Costmap, Waypoint) of one seq

    def declare_inputs(self) -> None:
        self.subscribe(Topic.COSTMAP, Costmap, self._on_costmap)
        self.subscribe(Topic.WAYPOINT, Waypoint, self._on_waypoint)
        self.subscribe(Topic.PLANNER, PlannerChoice, self._on_planner_choice)
        self.spawn_worker("batch", self._plan_ready_batch)

    def forget_robot(self, robot_id: str) -> None:
        self.stage.forget(robot_id)
        self._pairs.forget(robot_id)

    def _on_costmap(self, robot_id: str, costmap: Costmap) -> None:
        self._queue(robot_id, self._pairs.add_first(robot_id, costmap.seq, costmap))

    def _on_waypoint(self, robot_id: str, waypoint: Waypoint) -> None:
        self._queue(robot_id, self._pairs.add_second(robot_id, waypoint.seq, waypoint))

    def _on_planner_choice(self, robot_id: str, choice: PlannerChoice) -> None:
        try:
            self.stage.set_planner(robot_id, choice.planner)
        except ValueError as err:
            self.reject_input(Topic.PLANNER, robot_id, "planner", str(err))

    def _queue(self, robot_id: str, pair: Pair | None) -> None:
        if pair is not None and self._ready.put(robot_id, pair):
            self.counters.count("dropped_stale")

    def _plan_ready_batch(self) -> None:
        batch = self._ready.take(self.max_batch, self.batch_window_s)
        if not batch:
            return
        now = time.monotonic()
        pairs: list[Pair] = []
        for _, ready_at, pair in batch:
            if now - ready_at > self.pair_deadline_s:
                self.counters.count("dropped_late")
            else:
                pairs.append(pair)
        with self.stage_lock:
            pairs = [pair for pair in pairs if self.is_alive(pair[0].robot_id)]
            if not pairs:
                return
            self.counters.count("batches")
            BATCH_SIZE.labels(self.instance).observe(len(pairs))
            commands, failures = plan_or_each(self.stage, pairs)
            if failures:
                self.counters.count("errors", failures)
            for command in commands:
                self.guarded(command.robot_id, self._send, command)

    def _send(self, command: VelocityCommand) -> None:
        self.publish(command.robot_id, Topic.CMD_VEL, command, COMMAND_QOS)
