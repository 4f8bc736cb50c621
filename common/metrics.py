"""Prometheus metrics of the long-running processes: robot agents, edge services and workers,
the router.

Two kinds of figures, each kept once:

- Distributions are Prometheus histograms, observed where the event happens: a command's
  round trip at the agent, each edge stage and hop of its trace, a worker's batch sizes.
- Counts and states already kept by the objects themselves (a service's ``ServiceCounters``
  shown in health, an agent's ``AgentMetrics``) are read at scrape time: each object
  registers a *source*, a function returning its current `Reading`s, so nothing is counted
  twice and health and metrics cannot disagree.

A process opens its endpoint with `metrics_endpoint(settings)`. It is off unless a port is
given: the endpoint is plain HTTP with no access control (Zenoh's secure mode does not cover
it), so it is opened only where an operator chose its port and address.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Literal

from prometheus_client import REGISTRY, Histogram, start_http_server
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.registry import Collector
from pydantic import BaseModel, Field

from common.messages import TraceEntry

log = logging.getLogger(__name__)

# Round trips: the watchdog's 150 ms budget sits on a bucket edge, so the share of commands
# over it reads straight off the histogram.
ROUND_TRIP_BUCKETS = (0.002, 0.005, 0.01, 0.02, 0.03, 0.05, 0.075, 0.1, 0.15, 0.2, 0.3, 0.5, 1.0)
STAGE_BUCKETS = (0.0002, 0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5)
BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128)

ROUND_TRIP = Histogram(
    "sacp_agent_round_trip_seconds",
    "Scan sent to its command received, on the robot's clock (every command matched to a "
    "scan, accepted or dropped).",
    ["robot"],
    buckets=ROUND_TRIP_BUCKETS,
)
STAGE = Histogram(
    "sacp_stage_seconds",
    "Time a command spent in each edge stage (t_out - t_in of its trace entry).",
    ["stage"],
    buckets=STAGE_BUCKETS,
)
HOP = Histogram(
    "sacp_hop_seconds",
    "Time between two consecutive stages of a command's trace (edge-side hops).",
    ["hop"],
    buckets=STAGE_BUCKETS,
)
BATCH_SIZE = Histogram(
    "sacp_worker_batch_size",
    "Robots planned in one pass of a pipeline worker or an inference service.",
    ["service_instance"],
    buckets=BATCH_BUCKETS,
)


def observe_trace(trace: Sequence[TraceEntry]) -> None:
    """Stage and hop durations of one command's trace (all on the edge's clock)."""
    previous: TraceEntry | None = None
    for entry in trace:
        STAGE.labels(entry.stage).observe(max(0.0, entry.t_out - entry.t_in))
        if previous is not None:
            hop = f"{previous.stage}->{entry.stage}"
            HOP.labels(hop).observe(max(0.0, entry.t_in - previous.t_out))
        previous = entry


@dataclass(frozen=True)
class Reading:
    """One sample read at scrape time: a counter (total so far) or a gauge (value now)."""

    name: str  # without the `_total` that Prometheus adds to a counter
    kind: Literal["counter", "gauge"]
    help: str
    labels: dict[str, str]
    value: float


Source = Callable[[], Iterable[Reading]]


class _LiveReadings(Collector):
    """Collects the readings of every registered source into one family per name."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._sources: dict[int, Source] = {}
        self._next = 0

    def add(self, source: Source) -> Callable[[], None]:
        """Register `source`; returns the function that unregisters it."""
        with self._lock:
            key, self._next = self._next, self._next + 1
            self._sources[key] = source
        return lambda: self._remove(key)

    def _remove(self, key: int) -> None:
        with self._lock:
            self._sources.pop(key, None)

    def collect(self) -> Iterator[Metric]:
        with self._lock:
            sources = list(self._sources.values())
        families: dict[str, Metric] = {}
        for source in sources:
            try:
                readings = list(source())
            except Exception:  # a broken source must not take the others' figures down
                log.exception("metrics source failed")
                continue
            for r in readings:
                family = families.get(r.name)
                if family is None:
                    kind = CounterMetricFamily if r.kind == "counter" else GaugeMetricFamily
                    family = families[r.name] = kind(r.name, r.help, labels=list(r.labels))
                family.add_metric(list(r.labels.values()), r.value)
        yield from families.values()

    def describe(self) -> list[Metric]:
        return []  # names vary with what is running; no clash check at registration


_LIVE = _LiveReadings()
REGISTRY.register(_LIVE)


def add_source(source: Source) -> Callable[[], None]:
    """Read `source` at every scrape until the returned function is called."""
    return _LIVE.add(source)


class MetricsSettings(BaseModel):
    """Where a process serves its Prometheus metrics (SACP_METRICS__PORT, __ADDR)."""

    port: int | None = Field(
        None,
        ge=0,
        le=65535,
        description="HTTP port of /metrics; none: no endpoint (it has no access control, "
        "so it is opened only where an operator chose its port and address).",
    )
    addr: str = Field("127.0.0.1", description="Address the endpoint listens on.")


@contextmanager
def metrics_endpoint(settings: MetricsSettings | None) -> Iterator[int | None]:
    """Serve the process's metrics over HTTP for the length of the block; yields the port
    (None when off). A taken port fails here, with the reason, before anything serves."""
    if settings is None or settings.port is None:
        yield None
        return
    server, thread = start_http_server(settings.port, settings.addr)
    port = server.server_address[1]
    log.info("metrics on http://%s:%d/metrics", settings.addr, port)
    try:
        yield port
    finally:
        server.shutdown()
        server.server_close()
        thread.join(5.0)


def service_readings(health: dict[str, Any]) -> Iterator[Reading]:
    """A service's health answer (services.base.ZenohService.health) as readings: its
    counters, its robots, and a pipeline worker's admission figures."""
    # Not `instance`: Prometheus gives that label to the scrape target.
    ids = {"service": str(health["service"]), "service_instance": str(health["instance"])}

    def reading(name: str, kind: Literal["counter", "gauge"], help_: str, value: Any, **more):
        return Reading(f"sacp_service_{name}", kind, help_, {**ids, **more}, float(value))

    yield reading("serving", "gauge", "1 while the service serves.", health["serving"] is True)
    yield reading(
        "robots", "gauge", "Alive robots this service has data of.", len(health["robots"])
    )
    yield reading("processed", "counter", "Messages published.", health["processed"])
    for label, n in health["rejected"].items():
        topic, _, field = label.partition(":")
        yield reading(
            "rejected",
            "counter",
            "Inputs refused, by topic and field.",
            n,
            topic=topic,
            field=field,
        )
    for event, n in health.items():
        if event not in _HEALTH_FIELDS and isinstance(n, int) and not isinstance(n, bool):
            yield reading(
                "events", "counter", "Named events (drops, refusals, ...).", n, event=event
            )
    if "owned" in health:
        yield reading("owned_robots", "gauge", "Robots a worker plans for.", len(health["owned"]))
    admission = health.get("admission") or {}
    if "admitted" in admission:
        yield reading("admitted_robots", "gauge", "Robots admitted.", admission["admitted"])
    if admission.get("capacity") is not None:
        yield reading(
            "capacity_robots", "gauge", "Robots a worker admits at most now.", admission["capacity"]
        )
    if admission.get("cost_ms") is not None:
        yield reading(
            "tick_cost_seconds",
            "gauge",
            "Recent batches' wall time per robot tick.",
            admission["cost_ms"] / 1000.0,
        )


# Health fields that are not event counts.
_HEALTH_FIELDS = frozenset(
    {"service", "instance", "serving", "robots", "uptime_s", "processed", "rejected", "pid"}
)
