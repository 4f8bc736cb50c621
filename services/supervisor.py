"""`serve --workers N`: N pipeline worker processes behind one Zenoh endpoint.

Each worker is a process of its own (its own interpreter, so N workers use N cores) and
serves its share of the robots (services.sharding). With exactly N cores to run on, worker
k runs on the k-th only (`EdgeSettings.pin_workers`): left to the scheduler, two workers,
their planner processes, the router and anything else on the box preempt one another on
every core, each batch's wall time grows and admission takes fewer robots (at 160 robots
on two cores: p99 58 ms unpinned, 37 ms pinned; docs/results.md). The robots still reach
the edge at one endpoint: unless the edge itself connects to a router (client mode), this
process opens a Zenoh router session on the edge's listen endpoints and the workers
connect to it as clients. One worker (`--workers 1`) runs in this process on the edge's
own session instead: a router in front of it would only add two hops to every round trip.
Workers of several edge boxes that reach the same Zenoh network share the robots the same
way.

A worker that dies is started again after `RESTART_DELAY_S`; meanwhile its robots are
served by the others, which see its liveliness token go. On stop every worker is asked to
finish (SIGTERM) and is killed if it has not within `STOP_TIMEOUT_S`.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import signal
import threading
import time
from contextlib import ExitStack
from typing import Any

import cv2

from common.config import ZenohSettings
from common.grid import load_map
from common.logs import PROCESS_TEXT_FORMAT, setup_logging
from common.transport import open_session
from services.edge import EdgeSettings, run_worker
from services.inference.registry import check_planners

log = logging.getLogger(__name__)

RESTART_DELAY_S = 1.0
STOP_TIMEOUT_S = 10.0
WATCH_PERIOD_S = 0.2
READY_TIMEOUT_S = 120.0  # a worker loads the policy (torch) before it serves


class WorkerStartError(RuntimeError):
    """A worker process exited, or did not serve in time, before the edge was up."""


def default_workers() -> int:
    """One worker per core this process may run on."""
    return max(1, len(os.sched_getaffinity(0)))


def worker_settings(settings: EdgeSettings, index: int) -> EdgeSettings:
    """The settings of worker `index`: its own instance name; a client of this process's
    router unless the edge already connects to a router of its own; its own metrics port,
    the edge's plus `index` (each worker a Prometheus target of its own)."""
    update: dict[str, Any] = {"instance": f"{settings.instance}-w{index}"}
    if settings.metrics.port:
        update["metrics"] = settings.metrics.model_copy(
            update={"port": settings.metrics.port + index}
        )
    if settings.zenoh.mode != "client":
        update["zenoh"] = ZenohSettings(
            mode="client", connect=_local(settings.zenoh.listen), listen=[]
        )
    return settings.model_copy(update=update)


def serve_workers(
    settings: EdgeSettings,
    workers: int,
    replicas: int = 1,
    stop: threading.Event | None = None,
    ready: threading.Event | None = None,
    freeze_heap: bool = False,
) -> None:
    """Run `workers` worker processes until `stop` is set; `ready` once every one serves.
    `freeze_heap`: a lone worker, run in this process, freezes its startup heap (edge.py);
    worker processes always do."""
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if not 1 <= replicas <= workers:
        raise ValueError(f"replicas-per-robot must be in 1..{workers}, got {replicas}")
    stop = stop or threading.Event()
    if workers == 1:
        # One worker needs no router in front of it: it serves on the edge's own endpoint,
        # in this process (a crash ends `serve`; the deployment's restart policy restarts it).
        # It loads its map and policy before it opens a session: bad settings fail first.
        run_worker(
            settings.model_copy(update={"instance": f"{settings.instance}-w0"}),
            1,
            stop,
            ready,
            freeze_heap,
        )
        return
    _preflight(settings)  # the workers load in processes of their own: check here first
    context = multiprocessing.get_context("spawn")  # no forked Zenoh or torch threads
    with ExitStack() as stack:
        if settings.zenoh.mode != "client":
            router = settings.zenoh.model_copy(update={"mode": "router", "connect": []})
            stack.enter_context(open_session(router))
        slots = [
            _WorkerSlot(context, worker_settings(settings, k), replicas, core)
            for k, core in enumerate(_cores_of_workers(settings, workers))
        ]
        stack.callback(lambda: [slot.stop() for slot in slots])
        for slot in slots:
            slot.start()
        if not all(slot.wait_ready(READY_TIMEOUT_S) for slot in slots):
            raise WorkerStartError("a worker did not start serving; see its log above")
        log.info("%d workers serving, %d replica(s) per robot", workers, replicas)
        if ready is not None:
            ready.set()
        while not stop.wait(WATCH_PERIOD_S):
            for slot in slots:
                slot.restart_if_dead()


class _WorkerSlot:
    """One worker process, started again when it dies."""

    def __init__(
        self, context: Any, settings: EdgeSettings, replicas: int, core: int | None
    ) -> None:
        self.context, self.settings, self.replicas, self.core = context, settings, replicas, core
        self.process: Any = None
        self.ready: Any = None
        self._died_at: float | None = None

    def start(self) -> None:
        self.ready = self.context.Event()
        self.process = self.context.Process(
            target=_worker_main,
            args=(self.settings.model_dump(mode="json"), self.replicas, self.ready, self.core),
            name=self.settings.instance,
            # Not daemonic, because a worker starts a planner process of its own (daemonic
            # processes may have none); `serve_workers` stops every worker on its way out.
            daemon=False,
        )
        self.process.start()

    def wait_ready(self, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.ready.wait(0.1):
                return True
            if not self.process.is_alive():
                return False
        return False

    def restart_if_dead(self) -> None:
        if self.process.is_alive():
            return
        now = time.monotonic()
        if self._died_at is None:
            self._died_at = now
            log.warning(
                "worker %s exited (code %s); its robots go to the others",
                self.settings.instance,
                self.process.exitcode,
            )
        elif now - self._died_at >= RESTART_DELAY_S:
            self._died_at = None
            log.info("starting worker %s again", self.settings.instance)
            self.start()

    def stop(self) -> None:
        if self.process is None or not self.process.is_alive():
            return
        self.process.terminate()
        self.process.join(STOP_TIMEOUT_S)
        if self.process.is_alive():
            self.process.kill()
            self.process.join()


def _preflight(settings: EdgeSettings) -> None:
    """Fail here, with the reason, on what would make every worker fail to start: a map
    that does not load, a planner that does not exist, a policy file that is not there."""
    if settings.map_path is not None:
        load_map(settings.map_path)
    check_planners(settings.planner_names(), settings.policy_path)


def _worker_main(settings_json: dict, replicas: int, ready: Any, core: int | None) -> None:
    """A worker process, on `core` if given: serve until SIGTERM or SIGINT."""
    if core is not None:
        os.sched_setaffinity(0, {core})
    # SACP_LOG_FORMAT, as serve's; text lines name the worker (its process's name).
    setup_logging(process=settings_json.get("instance"), text_format=PROCESS_TEXT_FORMAT)
    # One worker per core: the policy's forward pass on one thread (read when torch loads,
    # which is later, with the policy), and OpenCV's costmap and state operations on one
    # thread (its pool is sized at import, to every core), so N workers do not each spread
    # over N cores and contend for them.
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    cv2.setNumThreads(1)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    run_worker(EdgeSettings(**settings_json), replicas, stop, ready, freeze_heap=True)


def _cores_of_workers(settings: EdgeSettings, workers: int) -> list[int | None]:
    """The core each worker runs on: the k-th core this process may use for worker k where
    pinned (`EdgeSettings.pin_workers`) and there are exactly as many cores as workers (the
    default `--workers`, or `taskset -c` giving serve its cores), else None (any): with
    more cores than workers, which ones to take is not this process's to choose (another
    `serve` on the same box would pin its workers to the same first cores)."""
    cores = sorted(os.sched_getaffinity(0))
    if not settings.pin_workers or workers != len(cores):
        return [None] * workers
    return cores


def _local(endpoints: list[str]) -> list[str]:
    """Where a worker on this machine reaches endpoints this process listens on."""
    return [ep.replace("0.0.0.0", "127.0.0.1").replace("[::]", "[::1]") for ep in endpoints]
