"""Admission: a worker serves only as many robots as it can answer in time.

Past capacity, answering every robot late would leave the whole fleet standing (the agent
drops every stale command); refusing the robots beyond capacity keeps the others fresh.
A worker's capacity is `max_robots` when set, else what its measured cost per robot tick
allows: `utilisation` of a tick period (`tick_period_s`, the robots' scan period) divided
by the cost (an exponential average, `COST_SMOOTHING`, of the time from taking a batch of
ticks to sending its commands, per robot). Until a cost is measured every robot is
admitted.

Robots are admitted first come, first served. When the capacity falls below the robots
admitted (the cost rose), the ones admitted last are released first, so the robots that
were served keep being served. A refused robot is told so at each of its ticks (a
`Refusal` on its `refusal` key, with `retry_after_s`; a worker decides at the tick's
odometry and does not decode the scan of a robot it refused) and asked again at each of them:
a slot freed (a robot left or moved to another worker) goes to the next robot that asks.
"""

from __future__ import annotations

import math
import threading

from pydantic import BaseModel, Field

from common.robot import CONTROL_PERIOD_S

COST_SMOOTHING = 0.1  # weight of the newest batch in the average cost per robot tick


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


class Admission:
    """The robots admitted by one worker, in the order they were admitted. Thread-safe."""

    def __init__(self, params: AdmissionParams | None = None) -> None:
        self.params = params or AdmissionParams()
        self._lock = threading.Lock()
        self._admitted: dict[str, None] = {}  # insertion-ordered set
        self._cost_s: float | None = None

    @property
    def cost_s(self) -> float | None:
        """The average compute time per robot tick, s (None until measured)."""
        with self._lock:
            return self._cost_s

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

    def record_cost(self, seconds: float, robots: int) -> list[str]:
        """Account one batch of `robots` ticks that took `seconds`; the robots released
        because the capacity fell below the robots admitted, last admitted first."""
        if robots <= 0:
            return []
        per_tick = seconds / robots
        with self._lock:
            if self._cost_s is None:
                self._cost_s = per_tick
            else:
                self._cost_s += COST_SMOOTHING * (per_tick - self._cost_s)
            capacity = self._capacity()
            excess = len(self._admitted) - capacity if capacity is not None else 0
            released = list(self._admitted)[len(self._admitted) - excess :] if excess > 0 else []
            for robot_id in released:
                del self._admitted[robot_id]
            return released

    def _capacity(self) -> int | None:
        p = self.params
        if p.max_robots is not None:
            return p.max_robots
        if self._cost_s is None or self._cost_s <= 0:
            return None
        return max(1, math.floor(p.utilisation * p.tick_period_s / self._cost_s))
