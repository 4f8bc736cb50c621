"""Admission: a worker serves only as many robots as it can answer in time.

Past capacity, answering every robot late would leave the whole fleet standing (the agent
drops every stale command); refusing the robots beyond capacity keeps the others fresh.

A worker's capacity is `max_robots` when set, else what its measured cost per tick allows:
`utilisation` of a tick period (`tick_period_s`, the robots' scan period) divided by the
cost, the wall time from taking a batch of ticks to sending its commands per tick, over
the last few seconds (`cost_memory_s`, exponentially forgotten in time: a memory of a few
hundred ticks follows the planner process's bursts and the collector's pauses, and a
capacity that follows them releases and re-admits robots for nothing). That is the cost at
the current load: a batch's forward pass has a fixed part, shared by more ticks as the
load grows, so the capacity rises with the robots admitted until the worker spends
`utilisation` of its time on them, and no further: a worker near 100% busy answers late
(its queue's tail grows; docs/results.md). Until a cost is measured every robot is
admitted.

Robots are admitted first come, first served. When the capacity falls clearly below the
robots admitted (by more than `RELEASE_MARGIN`: the cost rose), the ones admitted last are
released first, so the robots that were served keep being served; a smaller dip only stops
new admissions, so a cost that wavers around the capacity does not make the last robots
come and go. A refused robot is told so once per `retry_after_s` (a `Refusal` on its
`refusal` key; a worker decides at the tick's odometry, never decodes the scan of a robot
it refused, nor its odometry until the next refusal is due: services.worker) and its
ticks keep asking: a slot freed (a robot left or moved to another worker) goes to the
next robot whose tick comes.
"""

from __future__ import annotations

import math
import threading
import time

from pydantic import BaseModel, Field

from common.robot import CONTROL_PERIOD_S

RELEASE_MARGIN = 0.05  # admitted robots are released only beyond capacity * (1 + this)


class AdmissionParams(BaseModel):
    """How many robots one worker takes on."""

    max_robots: int | None = Field(
        None, ge=1, description="Robots one worker serves at most (None: from its measured cost)."
    )
    utilisation: float = Field(
        0.8, gt=0, le=1, description="Share of a tick period a worker may spend computing."
    )
    tick_period_s: float = Field(
        CONTROL_PERIOD_S, gt=0, description="The robots' scan period, s: each needs one answer."
    )
    retry_after_s: float = Field(
        1.0, gt=0, description="What a refusal tells the robot: ask again after this, s."
    )
    cost_memory_s: float = Field(
        5.0, gt=0, description="Time constant of the measured cost's exponential average, s."
    )


class Admission:
    """The robots admitted by one worker, in the order they were admitted. Thread-safe."""

    def __init__(self, params: AdmissionParams | None = None) -> None:
        self.params = params or AdmissionParams()
        self._lock = threading.Lock()
        self._admitted: dict[str, None] = {}  # insertion-ordered set
        self._batch_s = 0.0  # recent batches' wall time, exponentially weighted in time
        self._ticks = 0.0  # and their ticks
        self._recorded_at: float | None = None  # when the last batch was accounted

    @property
    def cost_s(self) -> float | None:
        """The recent batches' wall time per robot tick, s (None until measured)."""
        with self._lock:
            return self._cost()

    @property
    def capacity(self) -> int | None:
        """Robots this worker can serve now (None: unlimited until a cost is measured)."""
        with self._lock:
            return self._capacity()

    @property
    def admitted(self) -> list[str]:
        with self._lock:
            return list(self._admitted)

    def admit(self, robot_id: str) -> bool:
        """Is the robot served (admitted before, or now into a free slot)?"""
        with self._lock:
            if robot_id in self._admitted:
                return True
            capacity = self._capacity()
            if capacity is not None and len(self._admitted) >= capacity:
                return False
            self._admitted[robot_id] = None
            return True

    def would_admit(self, robot_id: str) -> bool:
        """Would `admit` say yes now (admitted, or a slot free)? Takes no slot."""
        with self._lock:
            if robot_id in self._admitted:
                return True
            capacity = self._capacity()
            return capacity is None or len(self._admitted) < capacity

    def release(self, robot_id: str) -> None:
        """The robot no longer needs this worker (it left, or moved to another)."""
        with self._lock:
            self._admitted.pop(robot_id, None)

    def record_cost(self, seconds: float, robots: int, now: float | None = None) -> list[str]:
        """Account one batch of `robots` ticks that took `seconds`, ending at `now`
        (time.monotonic() if None); the robots released because the capacity fell below the
        robots admitted, last admitted first."""
        if robots <= 0:
            return []
        now = time.monotonic() if now is None else now
        with self._lock:
            elapsed = 0.0 if self._recorded_at is None else max(0.0, now - self._recorded_at)
            keep = math.exp(-elapsed / self.params.cost_memory_s)
            self._recorded_at = now
            self._batch_s = keep * self._batch_s + seconds
            self._ticks = keep * self._ticks + robots
            capacity = self._capacity()
            if capacity is None or len(self._admitted) <= capacity * (1.0 + RELEASE_MARGIN):
                return []
            released = list(self._admitted)[capacity:]
            for robot_id in released:
                del self._admitted[robot_id]
            return released

    def _cost(self) -> float | None:
        return self._batch_s / self._ticks if self._ticks > 0.0 else None

    def _capacity(self) -> int | None:
        p = self.params
        if p.max_robots is not None:
            return p.max_robots
        cost = self._cost()
        if cost is None or cost <= 0:
            return None
        # The epsilon keeps 0.16 / 0.004 at 40, not the 39.999... floating point makes of it.
        return max(1, math.floor(p.utilisation * p.tick_period_s / cost + 1e-9))
