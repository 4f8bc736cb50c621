"""Global plans made in a planner process of their own, off the tick path.

A pipeline worker prepares every robot's tick in one thread. A global plan takes 5-10 ms
on a local window and far longer on a large static map (the search and its set-up grow
with the map), and scikit-image's search holds the interpreter lock, so planning in the
worker held up every other robot's tick behind it. The planner process does the searches
instead, at a lower CPU priority (`PLANNER_NICENESS`), so on a shared core the
scheduler serves the ticks first. As with Nav2's planner server beside its controller:
a robot with a new goal stands still (its plan is pending) until its plan arrives, about
a tick later; a robot being replanned keeps following its current plan meanwhile.

Each robot has at most one request outstanding: a newer one (a new goal, a replan)
supersedes it, a superseded request not yet sent is not sent, and an answer to one is
dropped. When the planner process dies (its end of the pipe closes, or a send fails),
another is started and sent every outstanding request again, so no robot waits for an
answer that cannot come.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import os
import signal
import threading
import time
from collections import deque
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from common.costmap import CostmapGrid
from common.grid import OccupancyGrid
from services.waypoint.global_planner import GlobalPlan, GlobalPlanner, GlobalPlannerParams

log = logging.getLogger(__name__)

RESTART_DELAY_S = 0.5  # a planner process that keeps dying is started at most this often
PLANNER_NICENESS = 10  # added to the worker's: at 10 the scheduler gives ticks ~10x the CPU
# Forked from a server that has imported only what planning needs: a fresh planner starts
# in milliseconds, and inherits none of the worker's Zenoh or torch threads.
_CONTEXT = multiprocessing.get_context("forkserver")
_CONTEXT.set_forkserver_preload([__name__])


@dataclass(frozen=True)
class PlanRequest:
    robot_id: str
    request_id: int
    start_xy: tuple[float, float]
    goal_xy: tuple[float, float]
    local: CostmapGrid  # the robot's local costmap at the time of asking


class BackgroundPlanner:
    """Queues plan requests for the planner process and keeps its answers until taken.

    The caller's thread only queues (a request is copied, never sent from it): a sender
    thread writes requests to the process, skipping superseded ones, and a reader thread
    files the answers."""

    def __init__(self, static_map: OccupancyGrid | None, params: GlobalPlannerParams):
        self._static_map, self._params = static_map, params
        self._lock = threading.Condition()
        self._outstanding: dict[str, PlanRequest] = {}  # robot_id -> its latest request
        self._unsent: deque[PlanRequest] = deque()
        self._answers: dict[str, tuple[int, GlobalPlan]] = {}
        self._next_id = 0
        self._process: Any = None
        self._closed = False
        self._died = False
        self._started_at = -RESTART_DELAY_S
        self._generation = 0  # planner processes started
        # Started here, before the worker serves: the first goal does not wait for it.
        connection = self._start(replacing=False)
        self._sender = threading.Thread(
            target=self._send_loop, args=(connection,), name="planner-sender", daemon=True
        )
        self._sender.start()

    def submit(
        self,
        robot_id: str,
        start_xy: tuple[float, float],
        goal_xy: tuple[float, float],
        local: CostmapGrid,
    ) -> int:
        """Ask for a plan; its request id. Supersedes the robot's outstanding request."""
        data = np.array(local.data)  # the caller's grid may be a view it reuses
        with self._lock:
            self._next_id += 1
            request = PlanRequest(
                robot_id,
                self._next_id,
                start_xy,
                goal_xy,
                CostmapGrid(data, local.resolution, local.origin_x, local.origin_y),
            )
            self._outstanding[robot_id] = request
            self._unsent.append(request)
            self._lock.notify()
        return request.request_id

    def take(self, robot_id: str, request_id: int) -> GlobalPlan | None:
        """The answer to this request once it has come, else None (ask again next tick)."""
        with self._lock:
            answer = self._answers.get(robot_id)
            if answer is None or answer[0] != request_id:
                return None
            del self._answers[robot_id]
            if self._is_latest(robot_id, request_id):
                del self._outstanding[robot_id]
            return answer[1]

    def forget(self, robot_id: str) -> None:
        """Drop the robot's outstanding request and any answer to it."""
        with self._lock:
            self._outstanding.pop(robot_id, None)
            self._answers.pop(robot_id, None)

    def close(self) -> None:
        with self._lock:
            self._closed = True
            self._lock.notify()
        self._sender.join(timeout=2.0)
        if self._process is not None:
            self._process.join(timeout=2.0)
            if self._process.is_alive():
                self._process.kill()

    def health(self) -> dict[str, Any]:
        """The planner process as a worker's health shows it."""
        with self._lock:
            outstanding = len(self._outstanding)
        return {"pid": self.pid, "restarts": self.restarts, "outstanding": outstanding}

    @property
    def restarts(self) -> int:
        """Planner processes started after the first (each after one ended)."""
        with self._lock:
            return max(0, self._generation - 1)

    @property
    def pid(self) -> int | None:
        process = self._process
        return process.pid if process is not None else None

    def _is_latest(self, robot_id: str, request_id: int) -> bool:
        request = self._outstanding.get(robot_id)
        return request is not None and request.request_id == request_id

    # --- the planner process -------------------------------------------------------------

    def _send_loop(self, conn: Connection) -> None:
        while True:
            with self._lock:
                self._lock.wait_for(lambda: self._unsent or self._closed or self._died)
                if self._closed:
                    break
                died, self._died = self._died, False
            if died:
                conn = self._start(replacing=True)  # queues every outstanding request again
                continue
            with self._lock:
                request = self._unsent.popleft() if self._unsent else None
                if request is None or not self._is_latest(request.robot_id, request.request_id):
                    continue  # superseded before it was sent: not worth planning
            try:
                conn.send(request)
            except (BrokenPipeError, EOFError, OSError):
                with self._lock:
                    self._died = True
        # The end of work: the process exits, and with it the reader's end of the pipe.
        with contextlib.suppress(BrokenPipeError, EOFError, OSError):
            conn.send(None)

    def _start(self, replacing: bool) -> Connection:
        """A new planner process, with every outstanding request queued again for it."""
        with self._lock:
            self._generation += 1  # first: the old reader's end is not taken for a death
            generation = self._generation
        if replacing:
            # The old reader closes the old pipe once the old process has gone.
            self._process.kill()
            self._process.join(timeout=0.5)
            time.sleep(max(0.0, self._started_at + RESTART_DELAY_S - time.monotonic()))
        self._started_at = time.monotonic()
        ours, theirs = _CONTEXT.Pipe()
        process = _CONTEXT.Process(
            target=_serve_plans,
            args=(theirs, self._static_map, self._params),
            name="planner",
            daemon=True,
        )
        process.start()
        self._process = process  # only once started: `close` may join it from another thread
        theirs.close()
        with self._lock:
            self._unsent = deque(self._outstanding.values())
        if generation > 1:
            log.warning("planner process started again (%d restarts)", self.restarts)
        threading.Thread(
            target=self._read, args=(ours, generation), name="planner-reader", daemon=True
        ).start()
        return ours

    def _read(self, conn: Connection, generation: int) -> None:
        """File every answer until the process's end of the pipe closes; then, unless it
        was closed on purpose, have the sender start another process."""
        while True:
            try:
                robot_id, request_id, plan = conn.recv()
            except (EOFError, OSError):
                conn.close()
                with self._lock:
                    if not self._closed and generation == self._generation:
                        log.warning("the planner process ended; starting another")
                        self._died = True
                        self._lock.notify()
                return
            with self._lock:
                if self._is_latest(robot_id, request_id):
                    self._answers[robot_id] = (request_id, plan)


def _serve_plans(
    conn: Connection, static_map: OccupancyGrid | None, params: GlobalPlannerParams
) -> None:
    """The planner process: answer requests in order until the worker's end closes."""
    # A signal to the worker's process group (Ctrl-C, a supervisor's SIGTERM) is the
    # worker's to act on: this process ends when the worker closes its end of the pipe,
    # or dies, and is not restarted while the worker shuts down.
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)
    os.nice(PLANNER_NICENESS)
    planner = GlobalPlanner(static_map, params)
    while True:
        try:
            request: PlanRequest | None = conn.recv()
        except (EOFError, OSError):
            return
        if request is None:  # the worker closes
            return
        plan = planner.plan(request.start_xy, request.goal_xy, request.local)
        # The global costmap stays here: it can be the size of the whole static map.
        answer = GlobalPlan(plan.status, plan.points, None, plan.start_cell, plan.goal_cell)
        try:
            conn.send((request.robot_id, request.request_id, answer))
        except (BrokenPipeError, OSError):
            return
