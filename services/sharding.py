"""Which worker serves which robot: rendezvous (highest-random-weight) hashing.

Every worker of every edge box computes the owner of a robot from the same two things:
the robot's id and the set of live workers (their Zenoh liveliness tokens). The owner is
the worker with the highest weight hash(worker, robot); no coordinator is needed, every
member agrees once it sees the same tokens, and a worker joining or leaving moves only the
robots whose highest weight it holds (about 1/N of them).
"""

from __future__ import annotations

import hashlib
import logging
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


class Membership:
    """The live workers, from their liveliness tokens; says which robots this worker owns.

    `me` is always a member: a worker owns its share from the start, before its own token
    has come back to it. `on_change` is called (with no lock held) when the set changes.
    """

    def __init__(
        self,
        me: str,
        replicas: int = 1,
        on_change: Callable[[frozenset[str]], None] | None = None,
    ) -> None:
        if replicas < 1:
            raise ValueError(f"replicas must be >= 1, got {replicas}")
        self.me = me
        self.replicas = replicas
        self._on_change = on_change
        self._lock = threading.Lock()
        self._workers: frozenset[str] = frozenset({me})
        # robot id -> owned here, for the current workers: asked for every odometry, scan
        # and tick, so the hashes are computed once per robot and membership change.
        self._owns: dict[str, bool] = {}

    @property
    def workers(self) -> frozenset[str]:
        with self._lock:
            return self._workers

    def owns(self, robot_id: str) -> bool:
        """Is this worker among the robot's `replicas` owners?"""
        with self._lock:
            owned = self._owns.get(robot_id)
            if owned is None:
                owned = self.me in owners(robot_id, self._workers, self.replicas)
                self._owns[robot_id] = owned
            return owned

    def forget(self, robot_id: str) -> None:
        """Drop what is remembered of a robot that left."""
        with self._lock:
            self._owns.pop(robot_id, None)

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
        if after != before:
            log.info("workers now: %s", ", ".join(sorted(after)))
            if self._on_change is not None:
                self._on_change(after)
