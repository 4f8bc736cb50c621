"""Admission: a worker serves only as many robots as it can answer in time.

Past capacity, answering every robot late would leave the whole fleet standing (the agent
drops every stale command); refusing the robots beyond capacity keeps the others fresh.

A worker's capacity is `max_robots` when set, else what its measured cost allows. A batch
of k ticks takes about ``a + b * k`` of wall time: a fixed part ``a`` per batch (the
policy's forward pass has one) and a marginal part ``b`` per tick (a costmap, a waypoint,
a state, decoding, a publish). Under load the ticks that arrive during one batch make up
the next, so a worker keeps up as long as a tick period's ticks cost less than the period
in marginal time alone: the capacity is `utilisation` of a tick period (`tick_period_s`,
the robots' scan period) divided by ``b``, and at that load a batch takes about
``a / (1 - utilisation)``. ``a`` and ``b`` are a least-squares line through the recent
batches (`CostModel`, exponentially forgotten); while the batches are all of one size the
line is undetermined and the cost per tick is their mean time per tick (``a`` counted in
full, so never an optimistic figure). Until a cost is measured every robot is admitted.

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

COST_MEMORY_BATCHES = 50.0  # batches the cost model remembers (exponential forgetting)
MIN_SIZE_SPREAD = 0.5  # batch sizes must vary by this much (std) before a line is fitted
# A fitted marginal cost is taken as at least this share of the mean time per tick: a few
# noisy batches must not make the worker admit far more robots than it can serve.
MIN_MARGINAL_SHARE = 0.4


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


class CostModel:
    """Wall time of a batch of k ticks as ``overhead_s + per_tick_s * k``, fitted by least
    squares to the recent batches, each weighing ``1 / COST_MEMORY_BATCHES`` more than the
    one before it. Not thread-safe (Admission's lock guards it)."""

    def __init__(self, memory_batches: float = COST_MEMORY_BATCHES) -> None:
        self._keep = 1.0 - 1.0 / memory_batches
        self._sums = [0.0] * 5  # weights, k, k^2, t, t*k

    @property
    def measured(self) -> bool:
        return self._sums[0] > 0.0

    def add(self, seconds: float, ticks: int) -> None:
        keep, k = self._keep, float(ticks)
        for i, term in enumerate((1.0, k, k * k, seconds, seconds * k)):
            self._sums[i] = keep * self._sums[i] + term

    def fit(self) -> tuple[float, float] | None:
        """(overhead_s, per_tick_s), or None before any batch. Falls back to the mean time
        per tick (no overhead) when the sizes barely vary or the line makes no sense."""
        w, sk, skk, st, stk = self._sums
        if w <= 0.0 or sk <= 0.0:
            return None
        mean_k, mean_per_tick = sk / w, st / sk
        variance = skk / w - mean_k * mean_k
        if variance >= MIN_SIZE_SPREAD**2:
            per_tick = (stk / w - mean_k * st / w) / variance
            per_tick = max(per_tick, MIN_MARGINAL_SHARE * mean_per_tick)
            overhead = st / w - per_tick * mean_k
            if overhead >= 0.0:
                return overhead, per_tick
        return 0.0, mean_per_tick


class Admission:
    """The robots admitted by one worker, in the order they were admitted. Thread-safe."""

    def __init__(self, params: AdmissionParams | None = None) -> None:
        self.params = params or AdmissionParams()
        self._lock = threading.Lock()
        self._admitted: dict[str, None] = {}  # insertion-ordered set
        self._model = CostModel()
        self._fit: tuple[float, float] | None = None  # (overhead_s, per_tick_s)

    @property
    def cost_s(self) -> float | None:
        """The marginal wall time of one more robot tick in a batch, s (None until measured)."""
        with self._lock:
            return None if self._fit is None else self._fit[1]

    @property
    def overhead_s(self) -> float | None:
        """The fixed wall time of a batch, s (None until measured)."""
        with self._lock:
            return None if self._fit is None else self._fit[0]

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
        with self._lock:
            self._model.add(seconds, robots)
            self._fit = self._model.fit()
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
        if self._fit is None or self._fit[1] <= 0:
            return None
        # The epsilon keeps 0.16 / 0.004 at 40, not the 39.999... floating point makes of it.
        return max(1, math.floor(p.utilisation * p.tick_period_s / self._fit[1] + 1e-9))
