"""What an operator sees of a fleet, read from Zenoh: the view behind `sacplanner top` and
`sacplanner dashboard`.

Subscribes to every robot's Status, odometry, goal and waypoint (the plan; a pipeline
worker publishes it while someone listens) and asks every service instance for its health
every `health_period_s`. A payload that does not decode is counted in `rejected` and
dropped. Robots and services not heard from for `forget_s` leave the view.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import zenoh
from pydantic import BaseModel

from common import keys
from common.codec import MessageError, decode
from common.keys import Topic
from common.messages import Goal, Odometry, Status, Waypoint

log = logging.getLogger(__name__)

TRAIL_POINTS = 300  # a minute of poses at 5 Hz
ROUND_TRIPS_KEPT = 120  # half a minute of Status at 4 Hz
EVENTS_KEPT = 20
PLAN_POINTS = 200  # a plan is thinned to this many points for display
FORGET_S = 30.0
HEALTH_PERIOD_S = 1.0
EVENT_STATES = ("shield_slow", "shield_stop", "stopped_timeout", "stopped_stale",
                "stopped_session", "edge_full")  # fmt: skip


@dataclass
class RobotView:
    """One robot as seen from outside: its latest messages and a short history."""

    robot_id: str
    status: Status | None = None
    seen: float = 0.0  # time.monotonic() of its latest message
    pose: tuple[float, float, float] | None = None
    trail: deque[tuple[float, float]] = field(default_factory=lambda: deque(maxlen=TRAIL_POINTS))
    goal: tuple[float, float] | None = None
    plan: list[tuple[float, float]] = field(default_factory=list)
    waypoints: list[tuple[float, float]] = field(default_factory=list)
    waypoint: tuple[float, float] | None = None
    round_trips: deque[tuple[float, float]] = field(
        default_factory=lambda: deque(maxlen=ROUND_TRIPS_KEPT)
    )  # (time.time(), seconds) from its Status
    events: deque[tuple[float, str]] = field(default_factory=lambda: deque(maxlen=EVENTS_KEPT))

    def copy(self) -> RobotView:
        return RobotView(
            self.robot_id,
            self.status,
            self.seen,
            self.pose,
            deque(self.trail, maxlen=TRAIL_POINTS),
            self.goal,
            list(self.plan),
            list(self.waypoints),
            self.waypoint,
            deque(self.round_trips, maxlen=ROUND_TRIPS_KEPT),
            deque(self.events, maxlen=EVENTS_KEPT),
        )


class FleetView:
    """The fleet's latest state from a Zenoh session (the caller's; `close` leaves it open)."""

    def __init__(
        self,
        session: zenoh.Session,
        prefix: str = keys.DEFAULT_PREFIX,
        health_period_s: float = HEALTH_PERIOD_S,
        forget_s: float = FORGET_S,
    ) -> None:
        self.session = session
        self.prefix = prefix
        self.forget_s = forget_s
        self.rejected = 0
        self._lock = threading.Lock()
        self._robots: dict[str, RobotView] = {}
        self._services: dict[str, tuple[dict[str, Any], float]] = {}
        self._stop = threading.Event()
        handlers = {
            Topic.STATUS: (Status, self._on_status),
            Topic.ODOM: (Odometry, self._on_odometry),
            Topic.GOAL: (Goal, self._on_goal),
            Topic.WAYPOINT: (Waypoint, self._on_waypoint),
        }
        self._subscribers = [
            session.declare_subscriber(
                keys.robot_wildcard(topic, prefix=prefix),
                lambda sample, m=model, h=handler: self._receive(sample, m, h),
            )
            for topic, (model, handler) in handlers.items()
        ]
        self._poller = threading.Thread(
            target=self._poll_health, args=(health_period_s,), name="fleet-health", daemon=True
        )
        self._poller.start()

    # --- reading ---------------------------------------------------------------------------

    def robots(self) -> dict[str, RobotView]:
        """A copy of every robot heard from within `forget_s`."""
        now = time.monotonic()
        with self._lock:
            for robot_id in [r for r, v in self._robots.items() if now - v.seen > self.forget_s]:
                del self._robots[robot_id]
            return {robot_id: view.copy() for robot_id, view in self._robots.items()}

    def services(self) -> dict[str, dict[str, Any]]:
        """The latest health of every service instance heard from within `forget_s`, by
        "service/instance"."""
        now = time.monotonic()
        with self._lock:
            return {k: h for k, (h, seen) in self._services.items() if now - seen <= self.forget_s}

    def close(self) -> None:
        self._stop.set()
        self._poller.join(5.0)
        for subscriber in self._subscribers:
            subscriber.undeclare()

    def __enter__(self) -> FleetView:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    # --- inputs ----------------------------------------------------------------------------

    def _receive(self, sample: zenoh.Sample, model: type[BaseModel], handler) -> None:
        try:
            robot_id = keys.parse_robot_id(str(sample.key_expr), prefix=self.prefix)
            message = decode(sample.payload, model)
        except (ValueError, MessageError):
            with self._lock:
                self.rejected += 1
            return
        with self._lock:
            view = self._robots.get(robot_id)
            if view is None:
                view = self._robots[robot_id] = RobotView(robot_id)
            view.seen = time.monotonic()
            handler(view, message)

    @staticmethod
    def _on_status(view: RobotView, status: Status) -> None:
        before = view.status
        if before is not None and status.state != before.state and status.state in EVENT_STATES:
            view.events.append((time.time(), status.state))
        view.status = status
        if status.round_trip is not None:
            view.round_trips.append((time.time(), status.round_trip))

    @staticmethod
    def _on_odometry(view: RobotView, odometry: Odometry) -> None:
        view.pose = (odometry.x, odometry.y, odometry.yaw)
        view.trail.append((odometry.x, odometry.y))

    @staticmethod
    def _on_goal(view: RobotView, goal: Goal) -> None:
        view.goal = (goal.x, goal.y)

    @staticmethod
    def _on_waypoint(view: RobotView, waypoint: Waypoint) -> None:
        view.plan = _thinned(waypoint.path, PLAN_POINTS)
        view.waypoints = [(float(x), float(y)) for x, y in waypoint.waypoints]
        view.waypoint = (waypoint.x, waypoint.y)
        view.goal = (waypoint.goal_x, waypoint.goal_y)

    def _poll_health(self, period_s: float) -> None:
        selector = keys.service_health_wildcard(prefix=self.prefix)
        while not self._stop.is_set():
            try:
                for reply in self.session.get(selector, timeout=period_s):
                    if reply.ok is None:
                        continue
                    name, instance = str(reply.ok.key_expr).split("/")[-3:-1]
                    health = json.loads(reply.ok.payload.to_bytes())
                    if isinstance(health, dict):
                        with self._lock:
                            self._services[f"{name}/{instance}"] = (health, time.monotonic())
            except (ValueError, zenoh.ZError) as err:  # a bad reply, or the session closing
                log.debug("health poll: %s", err)
            self._stop.wait(period_s)


def _thinned(path: np.ndarray, most: int) -> list[tuple[float, float]]:
    """At most `most` points of `path`, evenly spaced, the last one kept."""
    if len(path) > most:
        index = np.unique(np.linspace(0, len(path) - 1, most).round().astype(int))
        path = path[index]
    return [(float(x), float(y)) for x, y in path]
