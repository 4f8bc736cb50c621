"""Which worker serves which robot: rendezvous (highest-random-weight) hashing, balanced.

Every worker of every edge box computes the owner of a robot from the same things: the
robot's id, the set of live workers (their Zenoh liveliness tokens) and, when balanced,
the set of alive robots (theirs). Each robot ranks the workers by the weight
hash(worker, robot); no coordinator is needed, every member agrees once it sees the same
tokens, and a worker joining or leaving moves only the robots whose highest weight it
holds (about 1/N of them).

Plain rendezvous leaves the shares as uneven as coin tosses: 70 robots over two workers
split 26 / 44 in one fleet benchmark, and the fuller worker's admission refused robots
while the other had room. Balanced (the default) caps every worker at its fair share,
ceil(robots x replicas / workers): robots, taken in an order fixed by their own hash, go
to their highest-ranked workers that are under the cap (rendezvous with bounded loads).
No worker then has more than its fair share (rounded up; a second replica each stays
within 10% of it). The price is a little churn: a robot arriving or leaving moves at most
one other robot between two workers (a few between more; its costmap starts anew from
the next scan there), and a worker leaving moves its robots and under 1% of the others
(tests/test_workers.py). `EdgeSettings.balance_robots` False gives plain rendezvous.
"""

from __future__ import annotations

import hashlib
import logging
import math
import threading
from collections.abc import Callable, Iterable
from typing import Any

import zenoh

from common import keys

log = logging.getLogger(__name__)

WORKER_SERVICE = "worker"  # the service name under which workers announce themselves


def weight(worker: str, robot_id: str) -> int:
    """A stable pseudo-random weight of the pair: the same on every machine and run."""
    digest = hashlib.blake2b(f"{worker}\x00{robot_id}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "big")


def owners(robot_id: str, workers: Iterable[str], count: int = 1) -> list[str]:
    """The `count` workers with the highest weight for `robot_id`, highest first."""
    ranked = sorted(workers, key=lambda w: (weight(w, robot_id), w), reverse=True)
    return ranked[:count]


def _robot_order(robot_id: str) -> bytes:
    """The order robots claim their workers in when balanced: fixed by the id alone."""
    return hashlib.blake2b(robot_id.encode(), digest_size=8).digest()


def balanced_owners(
    robots: Iterable[str], workers: Iterable[str], count: int = 1
) -> dict[str, list[str]]:
    """Each robot's `count` workers, highest-ranked first (rendezvous with bounded loads):
    in each of `count` rounds, robots in a fixed order take their highest-ranked worker
    not yet theirs that has fewer than ceil(robots / workers) of that round's robots."""
    workers = sorted(set(workers))
    robots = sorted(set(robots), key=_robot_order)
    count = min(count, len(workers))
    ranked = {robot: owners(robot, workers, len(workers)) for robot in robots}
    chosen: dict[str, list[str]] = {robot: [] for robot in robots}
    if not workers:
        return chosen
    cap = math.ceil(len(robots) / len(workers))
    for _ in range(count):
        load = dict.fromkeys(workers, 0)
        for robot in robots:
            free = [w for w in ranked[robot] if w not in chosen[robot]]
            # Room may be left only on workers the robot has already: then the least loaded.
            worker = next((w for w in free if load[w] < cap), None)
            if worker is None:
                worker = min(free, key=lambda w: load[w])
            load[worker] += 1
            chosen[robot].append(worker)
    return {robot: sorted(ws, key=ranked[robot].index) for robot, ws in chosen.items()}


class Membership:
    """The live workers, from their liveliness tokens, and (when `balanced`) the alive
    robots, from the service's; says which robots this worker owns.

    `me` is always a member: a worker owns its share from the start, before its own token
    has come back to it. `on_change` is called (with no lock held) when the workers change.
    A robot not (yet) known alive is owned by plain rendezvous.
    """

    def __init__(
        self,
        me: str,
        replicas: int = 1,
        on_change: Callable[[frozenset[str]], None] | None = None,
        balanced: bool = True,
    ) -> None:
        if replicas < 1:
            raise ValueError(f"replicas must be >= 1, got {replicas}")
        self.me = me
        self.replicas = replicas
        self.balanced = balanced
        self._on_change = on_change
        self._lock = threading.Lock()
        self._workers: frozenset[str] = frozenset({me})
        self._robots: set[str] = set()
        # Asked for every odometry, scan and tick: computed once per change of the workers
        # (or, balanced, of the robots) and remembered.
        self._owns: dict[str, bool] = {}  # plain rendezvous: robot id -> owned here
        self._assigned: dict[str, list[str]] | None = None  # balanced: every robot's owners

    @property
    def workers(self) -> frozenset[str]:
        with self._lock:
            return self._workers

    def owns(self, robot_id: str) -> bool:
        """Is this worker among the robot's `replicas` owners?"""
        with self._lock:
            if self.balanced and robot_id in self._robots:
                if self._assigned is None:
                    self._assigned = balanced_owners(self._robots, self._workers, self.replicas)
                return self.me in self._assigned[robot_id]
            owned = self._owns.get(robot_id)
            if owned is None:
                owned = self.me in owners(robot_id, self._workers, self.replicas)
                self._owns[robot_id] = owned
            return owned

    def robot_arrived(self, robot_id: str) -> bool:
        """A robot is alive; True where that may move other robots (balanced)."""
        with self._lock:
            if robot_id in self._robots:
                return False
            self._robots.add(robot_id)
            self._assigned = None
            return self.balanced

    def forget(self, robot_id: str) -> bool:
        """Drop what is remembered of a robot that left; True where that may move other
        robots (balanced)."""
        with self._lock:
            self._owns.pop(robot_id, None)
            if robot_id not in self._robots:
                return False
            self._robots.discard(robot_id)
            self._assigned = None
            return self.balanced

    def join(self, worker: str) -> None:
        self._update(lambda workers: workers | {worker})

    def leave(self, worker: str) -> None:
        if worker != self.me:
            self._update(lambda workers: workers - {worker})

    def watch(self, session: zenoh.Session, prefix: str = keys.DEFAULT_PREFIX) -> Any:
        """Follow the workers' tokens on `session`; returns the subscriber (undeclare it)."""
        return session.liveliness().declare_subscriber(
            keys.service_alive_wildcard(WORKER_SERVICE, prefix=prefix),
            self._on_token,
            history=True,
        )

    def _on_token(self, sample: Any) -> None:
        worker = str(sample.key_expr).rsplit("/", 1)[-1]  # .../alive/service/worker/<instance>
        if sample.kind == zenoh.SampleKind.PUT:
            self.join(worker)
        else:
            self.leave(worker)

    def _update(self, change: Callable[[frozenset[str]], frozenset[str]]) -> None:
        with self._lock:
            before = self._workers
            self._workers = change(before)
            after = self._workers
            if after != before:
                self._owns.clear()
                self._assigned = None
        if after != before:
            log.info("workers now: %s", ", ".join(sorted(after)))
            if self._on_change is not None:
                self._on_change(after)
