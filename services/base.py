"""What every edge service shares: the thin Zenoh wrapper around one stage.

A service subscribes to one topic of every robot (``sacp/robot/*/scan``), decodes each
sample into its message model and hands it to the subclass with the robot id taken from the
key. A payload that fails to decode is logged, counted in ``rejected`` and dropped; every
other robot keeps being served. Work is done by worker threads that take the newest pending
item of each robot from a ``LatestPerRobot`` slot, so a subscriber callback never queues
work without bound: an item replaced before it was processed is stale and only counted.

The edge serves robots that hold a liveliness token (``sacp/alive/robot/{id}``). Messages
of robots without one are ignored and counted; when a token disappears the service drops
everything it kept for that robot. Each service instance announces itself with its own
token and answers health queries with a JSON map (see ``ZenohService.health``).

Locks: ``_lock`` guards the per-robot maps touched by callbacks; ``stage_lock`` is held by
workers while they run the stage and publish, and by the liveliness handler while it drops
a robot, so a tick in progress cannot bring back a robot that has just left. Order:
``stage_lock`` before ``_lock``; callbacks only ever take ``_lock``.
"""

from __future__ import annotations

import json
import logging
import os
import re
import socket
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Generic, Self, TypeVar

import zenoh
from pydantic import BaseModel, Field, model_validator

from common import keys
from common.codec import MessageError, decode, encode
from common.config import SacpSettings, ZenohSettings
from common.costmap import CostmapParams
from common.keys import Topic
from common.metrics import MetricsSettings, add_source, service_readings
from common.robot import RobotModel

log = logging.getLogger(__name__)

T = TypeVar("T")
A = TypeVar("A")
B = TypeVar("B")
M = TypeVar("M", bound=BaseModel)

TAKE_TIMEOUT_S = 0.1  # how often an idle worker checks that the service still runs
MAX_REJECT_REASONS = 64  # distinct `rejected` keys kept; the rest add up under "other"
REJECT_LOG_PERIOD_S = 1.0  # at most one warning per reason per period: floods stay readable


def host_chunk() -> str:
    """This host's name as the start of a key chunk (what default instance names begin with)."""
    return re.sub(r"[^A-Za-z0-9_-]", "-", socket.gethostname())[:40]


def default_instance() -> str:
    """Host and process id as a key chunk, so instances on one mesh do not collide."""
    return f"{host_chunk()}-{os.getpid()}"


class ServiceSettings(SacpSettings):
    """Settings every service has (`SACP_*` variables)."""

    zenoh: ZenohSettings = Field(
        default_factory=ZenohSettings,
        description="How the service joins Zenoh (SACP_ZENOH__MODE, __LISTEN, __CONNECT, ...).",
    )
    robot: RobotModel = Field(
        default_factory=RobotModel,
        description="The robot served: footprint, drive limits, LiDAR (SACP_ROBOT__...).",
    )
    instance: str = Field(
        default_factory=default_instance,
        pattern=keys.ROBOT_ID_PATTERN,
        description="Name of this service instance in its liveliness and health keys "
        "(default: <host>-<pid>).",
    )
    key_prefix: str = Field(
        keys.DEFAULT_PREFIX,
        description="First chunk(s) of every key, so several deployments can share a mesh.",
    )
    metrics: MetricsSettings = Field(
        default_factory=MetricsSettings,
        description="Prometheus endpoint of the process (SACP_METRICS__PORT; off by default).",
    )


class MapSettings(ServiceSettings):
    """Settings of the services that read the static map and the costmap semantics."""

    map_path: Path | None = Field(
        None,
        description="ROS map_server YAML of the static map; none: plan on what the LiDAR sees.",
    )
    costmap: CostmapParams = Field(
        default_factory=CostmapParams,
        description="Local costmap (inflation, window; the footprint is the robot's); the "
        "global planner inflates with the same parameters so both agree on clearance.",
    )

    @model_validator(mode="after")
    def _costmap_footprint_is_the_robots(self) -> Self:
        fp = self.robot.footprint
        given = self.costmap.model_fields_set & {"footprint_length", "footprint_width"}
        if given and self.costmap.footprint != fp:
            raise ValueError(
                "the footprint is set once, as robot.footprint (SACP_ROBOT__FOOTPRINT__LENGTH, "
                f"__WIDTH), not as costmap.{sorted(given)[0]}"
            )
        self.costmap = self.costmap.model_copy(
            update={"footprint_length": fp.length, "footprint_width": fp.width}
        )
        return self


@dataclass(frozen=True)
class Qos:
    """How a publisher's samples travel (Zenoh priority, express, congestion control)."""

    priority: zenoh.Priority
    express: bool
    congestion_control: zenoh.CongestionControl


# Commands: the top priority, sent at once (express: not held back for batching), and dropped
# rather than queued when a link is congested, since a late command is worse than none: the
# robot's watchdog stops it when commands stop coming, and the next tick brings a fresh one.
COMMAND_QOS = Qos(zenoh.Priority.REAL_TIME, True, zenoh.CongestionControl.DROP)
# Costmaps and waypoints feed the next stage of the same tick: just below commands, so an
# edge link full of costmaps never delays a command; dropped under congestion because only
# the newest one of a robot is of use (the stages are latest-only anyway).
STAGE_QOS = Qos(zenoh.Priority.DATA_HIGH, True, zenoh.CongestionControl.DROP)


class LatestPerRobot(Generic[T]):
    """The newest pending item of each robot; putting over an unprocessed item replaces it."""

    def __init__(self) -> None:
        self._items: dict[str, tuple[float, T]] = {}
        self._changed = threading.Condition()
        self._closed = False

    def put(self, robot_id: str, item: T) -> bool:
        """Store `item` as the robot's pending one; True if it replaced an unprocessed one.

        A replaced robot keeps its place in line, so the robot waiting longest goes first.
        """
        with self._changed:
            replaced = robot_id in self._items
            self._items[robot_id] = (time.monotonic(), item)
            self._changed.notify()
            return replaced

    def discard(self, robot_id: str) -> None:
        with self._changed:
            self._items.pop(robot_id, None)

    def take(
        self, max_items: int | None = None, window_s: float = 0.0, timeout_s: float = TAKE_TIMEOUT_S
    ) -> list[tuple[str, float, T]]:
        """Up to `max_items` (robot_id, put time.monotonic(), item), longest waiting first.

        Waits up to `timeout_s` for a first item, then up to `window_s` more for `max_items`
        to be pending (micro-batching). Empty when nothing came, or once closed.
        """
        with self._changed:
            if not self._changed.wait_for(lambda: self._items or self._closed, timeout_s):
                return []
            if window_s > 0 and max_items is not None:
                self._changed.wait_for(
                    lambda: len(self._items) >= max_items or self._closed, window_s
                )
            if self._closed:
                return []
            robots = list(self._items)[:max_items]
            return [(robot_id, *self._items.pop(robot_id)) for robot_id in robots]

    def close(self) -> None:
        """Wake every waiting worker; `take` returns nothing from now on."""
        with self._changed:
            self._closed = True
            self._changed.notify_all()

    def __len__(self) -> int:
        with self._changed:
            return len(self._items)


class ServiceCounters:
    """Thread-safe counts shown in health: processed, rejected by reason, and named events."""

    def __init__(self, events: tuple[str, ...] = ()) -> None:
        self._lock = threading.Lock()
        self.processed = 0
        self.rejected: dict[str, int] = {}
        self.events: dict[str, int] = dict.fromkeys(events, 0)

    def count(self, event: str, n: int = 1) -> None:
        with self._lock:
            self.events[event] = self.events.get(event, 0) + n

    def count_processed(self) -> None:
        with self._lock:
            self.processed += 1

    def reject(self, reason: str) -> int:
        """Count one rejection; returns how many of this reason so far."""
        with self._lock:
            if reason not in self.rejected and len(self.rejected) >= MAX_REJECT_REASONS:
                reason = "other"  # field names come from the sender: keep the map bounded
            self.rejected[reason] = self.rejected.get(reason, 0) + 1
            return self.rejected[reason]

    def snapshot(self) -> dict[str, Any]:
        with self._lock:
            return {"processed": self.processed, "rejected": dict(self.rejected), **self.events}


class SeqPairs(Generic[A, B]):
    """Pairs two per-robot streams by seq, whichever half arrives first.

    Each half of a tick travels on its own key and subscriber, so their order is not
    guaranteed: the newest `window` incomplete seqs of each robot wait for their other half.
    When seq n completes, the older incomplete ones can no longer matter and are dropped.
    Halves dropped without their other half count as `unpaired`. Not thread-safe: the
    service's lock guards it.
    """

    def __init__(self, counters: ServiceCounters, window: int = 4) -> None:
        self.counters = counters
        self.window = window
        self._partial: dict[str, dict[int, list[Any]]] = {}

    def add_first(self, robot_id: str, seq: int, item: A) -> tuple[A, B] | None:
        return self._add(robot_id, seq, 0, item)

    def add_second(self, robot_id: str, seq: int, item: B) -> tuple[A, B] | None:
        return self._add(robot_id, seq, 1, item)

    def forget(self, robot_id: str) -> None:
        self._partial.pop(robot_id, None)

    def _add(self, robot_id: str, seq: int, half: int, item: Any) -> tuple[A, B] | None:
        partial = self._partial.setdefault(robot_id, {})
        halves = partial.setdefault(seq, [None, None])
        halves[half] = item
        if halves[1 - half] is None:
            if len(partial) > self.window:
                del partial[min(partial)]
                self.counters.count("unpaired")
            return None
        older = [s for s in partial if s < seq]
        for s in older:
            del partial[s]
        if older:
            self.counters.count("unpaired", len(older))
        del partial[seq]
        return halves[0], halves[1]


class ZenohService(ABC):
    """Base of the edge services: subscriptions, liveliness, health, publishers, workers.

    Subclasses set `name`, declare their inputs and workers in `declare_inputs` and drop a
    robot's state in `forget_robot`. The session belongs to the caller: `close` undeclares
    what the service declared and leaves the session open (several services may share it).
    """

    name: ClassVar[str]
    events: ClassVar[tuple[str, ...]] = ()  # the subclass's counters, shown from 0 in health

    def __init__(self, session: zenoh.Session, settings: ServiceSettings):
        self.session = session
        self.instance = settings.instance
        self.prefix = settings.key_prefix
        self.counters = ServiceCounters(("ignored_not_alive", "errors", *self.events))
        self.stage_lock = threading.Lock()
        self._lock = threading.RLock()
        self._alive: set[str] = set()  # robots whose liveliness token is present
        self._active: set[str] = set()  # alive robots this service has data of
        self._publishers: dict[tuple[str, Topic], zenoh.Publisher] = {}
        self._declared: list[Any] = []  # subscribers, queryable, token: undeclared on close
        self._slots: list[LatestPerRobot[Any]] = []
        self._workers: list[threading.Thread] = []
        self._running = threading.Event()
        self._started = time.monotonic()
        self._last_reject_log: dict[str, float] = {}
        self._remove_metrics: Callable[[], None] = lambda: None

    # --- subclass hooks --------------------------------------------------------------------

    @abstractmethod
    def declare_inputs(self) -> None:
        """Declare subscriptions (`subscribe`) and workers (`spawn_worker`)."""

    @abstractmethod
    def forget_robot(self, robot_id: str) -> None:
        """Drop the stage's and the service's state of a robot that left."""

    def robot_arrived(self, robot_id: str) -> None:  # noqa: B027 (a hook, empty by default)
        """A robot's token appeared (no lock held); nothing to do unless a service says so."""

    # --- life cycle ------------------------------------------------------------------------

    def start(self) -> Self:
        self._running.set()
        self._started = time.monotonic()
        # Robots first (history: the tokens already there), so no early sample is ignored.
        self._declared.append(
            self.session.liveliness().declare_subscriber(
                keys.robot_alive_wildcard(prefix=self.prefix), self._on_liveliness, history=True
            )
        )
        self.declare_inputs()
        for worker in self._workers:
            worker.start()
        health_key = keys.service_health_key(self.name, self.instance, prefix=self.prefix)
        self._declared.append(
            self.session.declare_queryable(
                health_key, lambda query: self._answer(query, health_key)
            )
        )
        # The token last: whoever watches it sees the service once it can serve.
        self._declared.append(
            self.session.liveliness().declare_token(
                keys.service_alive_key(self.name, self.instance, prefix=self.prefix)
            )
        )
        # Its metrics are its health, read at each scrape: the two cannot disagree.
        self._remove_metrics = add_source(lambda: service_readings(self.health()))
        log.info("%s service %s serving", self.name, self.instance)
        return self

    def close(self) -> None:
        """Stop the workers, then undeclare the token, queryable, subscribers and publishers."""
        self._running.clear()
        self._remove_metrics()
        for slot in self._slots:
            slot.close()
        for worker in self._workers:
            worker.join(timeout=5.0)
        for entity in reversed(self._declared):
            entity.undeclare()
        self._declared.clear()
        with self._lock:
            publishers, self._publishers = list(self._publishers.values()), {}
        for publisher in publishers:
            publisher.undeclare()
        log.info("%s service %s closed", self.name, self.instance)

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *_exc: object) -> None:
        self.close()

    # --- inputs ----------------------------------------------------------------------------

    def subscribe(
        self,
        topic: Topic,
        model: type[M],
        handler: Callable[[str, M], None],
        wants: Callable[[str], bool] | None = None,
    ) -> None:
        """Call `handler(robot_id, message)` for each valid `topic` message of an alive robot.

        The handler runs under the service lock: it should only store the message. With
        `wants`, a message of a robot it declines (by id, from the key) is not even decoded:
        e.g. a worker's share of the robots, where every worker hears every robot.
        """
        key = keys.robot_wildcard(topic, prefix=self.prefix)
        self._declared.append(
            self.session.declare_subscriber(
                key, lambda sample: self._receive(topic, model, handler, wants, sample)
            )
        )

    def _receive(
        self,
        topic: Topic,
        model: type[M],
        handler: Callable[[str, M], None],
        wants: Callable[[str], bool] | None,
        sample: Any,
    ) -> None:
        key = str(sample.key_expr)
        try:
            robot_id = keys.parse_robot_id(key, prefix=self.prefix)
        except ValueError as err:
            self.reject_input(topic, None, "key", str(err))
            return
        if wants is not None:
            if not self.is_alive(robot_id):  # before `wants`: it may remember what it is asked
                self.counters.count("ignored_not_alive")
                return
            if not wants(robot_id):
                return
        try:
            message = decode(sample.payload, model)
        except MessageError as err:
            self.reject_input(topic, robot_id, err.field, err.reason)
            return
        claimed = getattr(message, "robot_id", robot_id)
        if claimed != robot_id:
            self.reject_input(topic, robot_id, "robot_id", f"{claimed!r} published on {key}")
            return
        with self._lock:
            if robot_id not in self._alive:
                self.counters.count("ignored_not_alive")
                return
            self._active.add(robot_id)
            try:
                handler(robot_id, message)
            except Exception:
                log.exception("%s: %s handler failed for robot %s", self.name, topic, robot_id)
                self.counters.count("errors")

    def reject_input(self, topic: Topic, robot_id: str | None, field: str, reason: str) -> None:
        """Count an input refused as `rejected["topic:field"]` and log it (throttled)."""
        label = f"{topic}:{field}"
        n = self.counters.reject(label)
        now = time.monotonic()
        if now - self._last_reject_log.get(label, -REJECT_LOG_PERIOD_S) >= REJECT_LOG_PERIOD_S:
            self._last_reject_log[label] = now
            log.warning(
                "%s: rejected %s from robot %s: %s: %s (%d so far)",
                self.name,
                topic,
                robot_id or "?",
                field,
                reason,
                n,
                extra={"robot_id": robot_id, "event": f"rejected {label}"},
            )

    # --- robots ----------------------------------------------------------------------------

    def is_alive(self, robot_id: str) -> bool:
        with self._lock:
            return robot_id in self._alive

    def _on_liveliness(self, sample: Any) -> None:
        try:
            robot_id = keys.parse_robot_id(str(sample.key_expr), prefix=self.prefix)
        except ValueError:
            return  # a token under our wildcard that is no robot id: not ours to judge
        if sample.kind == zenoh.SampleKind.PUT:
            with self._lock:
                self._alive.add(robot_id)
            self.robot_arrived(robot_id)
            return
        with self._lock:
            self._alive.discard(robot_id)
            self._active.discard(robot_id)
        for slot in self._slots:
            slot.discard(robot_id)
        with self.stage_lock, self._lock:
            self.forget_robot(robot_id)
            gone = [key for key in self._publishers if key[0] == robot_id]
            publishers = [self._publishers.pop(key) for key in gone]
        for publisher in publishers:
            publisher.undeclare()
        log.info("%s: robot %s left, its state dropped", self.name, robot_id)

    # --- outputs ---------------------------------------------------------------------------

    def publish(self, robot_id: str, topic: Topic, message: BaseModel, qos: Qos) -> None:
        """Put `message` on the robot's `topic` through a publisher cached per robot."""
        payload = encode(message)
        self._publisher(robot_id, topic, qos).put(payload)
        self.counters.count_processed()

    def publish_if_watched(self, robot_id: str, topic: Topic, message: BaseModel, qos: Qos) -> None:
        """Put `message` only while a subscriber matches (an operator's view of what the
        service keeps in memory): nothing is encoded or sent while nobody looks."""
        publisher = self._publisher(robot_id, topic, qos)
        if publisher.matching_status.matching:
            publisher.put(encode(message))

    def _publisher(self, robot_id: str, topic: Topic, qos: Qos) -> zenoh.Publisher:
        with self._lock:
            publisher = self._publishers.get((robot_id, topic))
            if publisher is None:
                publisher = self.session.declare_publisher(
                    keys.robot_key(robot_id, topic, prefix=self.prefix),
                    priority=qos.priority,
                    express=qos.express,
                    congestion_control=qos.congestion_control,
                )
                self._publishers[(robot_id, topic)] = publisher
            return publisher

    # --- workers ---------------------------------------------------------------------------

    def new_slot(self) -> LatestPerRobot[Any]:
        """A latest-only slot, emptied of a robot that leaves and closed with the service."""
        slot: LatestPerRobot[Any] = LatestPerRobot()
        self._slots.append(slot)
        return slot

    def spawn_worker(self, name: str, step: Callable[[], None]) -> None:
        """Run `step` in a thread until the service closes (`step` should block briefly)."""

        def loop() -> None:
            while self._running.is_set():
                try:
                    step()
                except Exception:
                    log.exception("%s: worker %s failed a step", self.name, name)
                    self.counters.count("errors")

        self._workers.append(threading.Thread(target=loop, name=f"{self.name}-{name}", daemon=True))

    def guarded(self, robot_id: str, work: Callable[..., None], *args: Any) -> None:
        """Run one robot's `work(*args)`; an error is logged and counted, the others go on."""
        try:
            work(*args)
        except Exception:
            log.exception("%s: failed on robot %s", self.name, robot_id)
            self.counters.count("errors")

    # --- health ----------------------------------------------------------------------------

    def health(self) -> dict[str, Any]:
        """serving, robots (with state here), processed (messages published), rejected
        (malformed inputs by "topic:field"), uptime_s, and the service's event counters."""
        with self._lock:
            robots = sorted(self._active)
        return {
            "service": self.name,
            "instance": self.instance,
            "serving": self._running.is_set() and all(w.is_alive() for w in self._workers),
            "robots": robots,
            "uptime_s": round(time.monotonic() - self._started, 3),
            **self.counters.snapshot(),
        }

    def _answer(self, query: zenoh.Query, health_key: str) -> None:
        # Reply on our own key: the query's selector may be a wildcard over every instance.
        payload = json.dumps(self.health()).encode()
        query.reply(health_key, payload, encoding=zenoh.Encoding.APPLICATION_JSON)
