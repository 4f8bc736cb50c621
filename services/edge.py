"""An edge process: the three services on one Zenoh session (`sacplanner serve`), or some;
or one pipeline worker (`serve --workers`, services.worker) serving its share of the robots.

Everything that can fail on bad settings (the map, the policy file) is loaded before the
session opens, so a misconfigured edge exits with the reason instead of half serving.
"""

from __future__ import annotations

import gc
import logging
import threading
import time
from collections.abc import Callable, Sequence
from contextlib import ExitStack
from typing import Any

import zenoh
from pydantic import Field

from common.grid import OccupancyGrid, load_map
from common.metrics import metrics_endpoint
from common.transport import open_session
from services.admission import AdmissionParams
from services.base import ZenohService
from services.costmap.service import CostmapService, CostmapServiceSettings
from services.costmap.stage import CostmapStage
from services.inference.registry import make_planner
from services.inference.service import InferenceService, InferenceServiceSettings
from services.inference.stage import InferenceStage
from services.waypoint.background import BackgroundPlanner
from services.waypoint.service import WaypointService, WaypointServiceSettings
from services.waypoint.stage import WaypointStage
from services.worker import PipelineWorker

log = logging.getLogger(__name__)

SERVICE_NAMES = ("costmap", "waypoint", "inference")
WARM_BATCHES = 16  # batch sizes the inference stage acts on once before serving


class EdgeSettings(CostmapServiceSettings, WaypointServiceSettings, InferenceServiceSettings):
    """Settings of an edge process: the union of its services' (`SACP_*`), one Zenoh session."""

    admission: AdmissionParams = Field(
        default_factory=AdmissionParams,
        description="How many robots a pipeline worker serves (SACP_ADMISSION__MAX_ROBOTS, ...).",
    )
    gather_budget_ms: float = Field(
        10.0,
        ge=0,
        description="A pipeline worker keeps preparing the ticks that arrived while it was "
        "busy, for up to this long after it started a batch, before one forward pass plans "
        "them all, ms: under load the policy's fixed cost per pass is shared; with nothing "
        "pending a tick is planned at once (0: plan what was ready at the start).",
    )
    balance_robots: bool = Field(
        True,
        description="Pipeline workers take equal shares of the robots (rendezvous with "
        "bounded loads: none more than ceil(robots / workers)), so one is not full while "
        "another has room; a robot arriving or leaving may move another robot. False: "
        "plain rendezvous, where only a worker joining or leaving moves robots "
        "(services.sharding).",
    )
    background_planning: bool = Field(
        True,
        description="A pipeline worker makes global plans in a planner process of its own, "
        "at a lower CPU priority, so a plan (5-10 ms on a local window, far more on a large "
        "static map) never holds up the other robots' ticks; a robot with a new goal holds "
        "still for about a tick (`stop:planning`). False: plans are made in the tick.",
    )
    pin_workers: bool = Field(
        True,
        description="`serve --workers N` with exactly N cores to run on (the default N, or "
        "`taskset -c` giving it N): worker k (and its planner process) runs on the k-th of "
        "them only, so the workers do not move between cores and preempt each other. False, "
        "or another number of cores: each may run on any of them.",
    )


def _costmap_stage(settings: EdgeSettings, static_map: OccupancyGrid | None) -> CostmapStage:
    return CostmapStage(settings.costmap, static_map)


def _waypoint_stage(settings: EdgeSettings, static_map: OccupancyGrid | None) -> WaypointStage:
    # Trace times are the edge's wall clock, like the other stages'.
    return WaypointStage(static_map, settings.stage_params(), clock=time.time)


def _inference_stage(settings: EdgeSettings, _static_map: OccupancyGrid | None) -> InferenceStage:
    planners = {
        name: make_planner(name, settings.policy_path, settings.robot)
        for name in settings.planner_names()
    }
    return InferenceStage(planners, settings.planner)


_STAGE_FACTORIES: dict[str, Callable[[EdgeSettings, OccupancyGrid | None], Any]] = {
    "costmap": _costmap_stage,
    "waypoint": _waypoint_stage,
    "inference": _inference_stage,
}
_SERVICE_CLASSES: dict[str, type[ZenohService]] = {
    "costmap": CostmapService,
    "waypoint": WaypointService,
    "inference": InferenceService,
}


def selected_services(only: Sequence[str] | None) -> list[str]:
    """The services to run, in pipeline order; ValueError for an unknown name."""
    if not only:
        return list(SERVICE_NAMES)
    unknown = sorted(set(only) - set(SERVICE_NAMES))
    if unknown:
        raise ValueError(f"unknown service(s) {unknown}, choose from {', '.join(SERVICE_NAMES)}")
    return [name for name in SERVICE_NAMES if name in only]


def make_stages(settings: EdgeSettings, names: Sequence[str]) -> dict[str, Any]:
    """The stage of each named service; loads the static map once if a service needs it."""
    needs_map = settings.map_path is not None and {"costmap", "waypoint"} & set(names)
    static_map = load_map(settings.map_path) if needs_map else None
    return {name: _STAGE_FACTORIES[name](settings, static_map) for name in names}


def start_services(
    session: zenoh.Session, settings: EdgeSettings, stages: dict[str, Any]
) -> list[ZenohService]:
    """Start a service around each stage; on a failure, those already started are closed."""
    started: list[ZenohService] = []
    try:
        for name, stage in stages.items():
            started.append(_SERVICE_CLASSES[name](session, stage, settings).start())
    except BaseException:
        close_services(started)
        raise
    return started


def close_services(services: Sequence[ZenohService]) -> None:
    for service in reversed(services):
        service.close()


def warm_up(stages: dict[str, Any], settings: EdgeSettings) -> None:
    """Pay the inference stage's first-time costs before serving, so no tick waits for them:
    the batch sizes a worker meets under load (a rarer bigger one pays its ~2 ms once;
    warming all 64 took seconds at every start)."""
    if "inference" in stages:
        stages["inference"].warm_up(min(settings.max_batch, WARM_BATCHES))


def freeze_startup_heap() -> None:
    """Put what the process loaded before serving (torch, the policy, the maps: it lives as
    long as the process) out of the garbage collector's reach, so its full collections scan
    only what serving allocates; over torch's objects each one paused a worker for tens of
    ms. Only for a process that serves and then exits (`sacplanner serve`, a worker
    process): frozen objects are never collected."""
    gc.collect()
    gc.freeze()


def run_edge(
    settings: EdgeSettings,
    only: Sequence[str] | None = None,
    stop: threading.Event | None = None,
    ready: threading.Event | None = None,
    freeze_heap: bool = False,
) -> None:
    """Serve until `stop` is set (forever if None); `ready` is set once every service serves.
    `freeze_heap`: `freeze_startup_heap` once serving (a process of its own)."""
    names = selected_services(only)
    stages = make_stages(settings, names)
    warm_up(stages, settings)
    with metrics_endpoint(settings.metrics), open_session(settings.zenoh) as session:
        services = start_services(session, settings, stages)
        if freeze_heap:
            freeze_startup_heap()
        try:
            log.info(
                "edge serving %s on %s (%s mode)",
                ", ".join(names),
                settings.zenoh.listen or settings.zenoh.connect,
                settings.zenoh.mode,
            )
            if ready is not None:
                ready.set()
            (stop or threading.Event()).wait()
        finally:
            close_services(services)


def run_worker(
    settings: EdgeSettings,
    replicas: int = 1,
    stop: threading.Event | None = None,
    ready: Any = None,
    freeze_heap: bool = False,
) -> None:
    """Serve as one pipeline worker until `stop` is set; `ready` (an Event) once serving.
    `freeze_heap`: `freeze_startup_heap` once serving (a process of its own)."""
    stages = make_stages(settings, SERVICE_NAMES)  # before the session: bad settings fail first
    warm_up(stages, settings)
    with ExitStack() as stack:
        if settings.background_planning:
            stack.callback(plan_in_background(stages["waypoint"]).close)
        stack.enter_context(metrics_endpoint(settings.metrics))
        session = stack.enter_context(open_session(settings.zenoh))
        worker = PipelineWorker(
            session, stages["costmap"], stages["waypoint"], stages["inference"], settings, replicas
        ).start()
        stack.callback(worker.close)
        if freeze_heap:
            freeze_startup_heap()
        log.info(
            "worker %s serving on %s",
            settings.instance,
            settings.zenoh.connect or settings.zenoh.listen,
        )
        if ready is not None:
            ready.set()
        (stop or threading.Event()).wait()


def plan_in_background(waypoint: WaypointStage) -> BackgroundPlanner:
    """Give the stage a planner process of its own (EdgeSettings.background_planning)."""
    planner = BackgroundPlanner(waypoint.planner.static_map, waypoint.planner.params)
    waypoint.plan_in_background(planner)
    return planner
