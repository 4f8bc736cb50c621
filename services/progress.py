"""Progress checking: has a robot with a goal moved, or is it stuck?

Like Nav2's SimpleProgressChecker: the robot must get ``min_progress_m`` away from where it
stood at the start of a window within ``progress_timeout_s``; each time it does, the window
starts anew from where it is. Nav2's defaults (0.5 m in 10 s) suit this robot too: at its
0.5 m/s top speed, even creeping past an obstacle at the shield's quarter speed covers
1.25 m in 10 s.

The robot's shield reports its verdict on the commands of each tick (Odometry.shield). A
tick whose command it refused is not progress, whatever the odometry says (the robot
stood, or crept on a command the planner did not ask for), and ``max_refused_ticks``
refused ticks in a row are stuck at once: the planner keeps asking for a motion the robot
will not make, and waiting out the full window would not change that.

A robot the shield holds back on every tick (each command slowed or refused) for
``held_window_s`` and that covered less than the progress rate asks for in that time
(``min_progress_m`` x ``held_window_s`` / ``progress_timeout_s``) is stuck too: its planner
keeps fighting the shield, a wall at a tight turn creeping by at a few cm/s, and the full
window would only spend the time a recovery needs. Creeping on at the shield's creep speed
(a quarter of the top speed, 0.375 m in 3 s) is progress.

Time is the robot's own clock (the stamps of its odometry), so the checker works the same
on a deployed robot and in the simulated closed loop.
"""

from __future__ import annotations

import math
from collections import deque

from pydantic import BaseModel, Field

from common.messages import ShieldVerdict

# Deadlines are sums of float durations, tick times products of a tick: a tick due at a
# window's end must count as at it, not a rounding error before it.
TIME_TOLERANCE_S = 1e-9


class ProgressParams(BaseModel):
    min_progress_m: float = Field(
        0.5, gt=0, description="Distance to cover within the timeout, m (Nav2's default)."
    )
    progress_timeout_s: float = Field(
        10.0, gt=0, description="Time allowed to cover it, s (Nav2's default)."
    )
    retry_timeout_s: float = Field(
        5.0,
        gt=0,
        description="Time the planner is given after each recovery to show it helped, s (Nav2 "
        "re-checks progress after each recovery too, with its full window): enough to turn "
        "(2 s) and cover min_progress_m at 0.25 m/s, shorter than a fresh window so a robot "
        "that no recovery frees is aborted sooner (GoalParams.abort_bound_s counts it).",
    )
    max_refused_ticks: int = Field(
        10,
        ge=1,
        description="Ticks in a row with a command the shield refused that are stuck at once "
        "(10 = 2 s at 5 Hz: longer than the shield's refusal of a pedestrian crossing close).",
    )

    held_window_s: float = Field(
        3.0,
        gt=0,
        description="Ticks in a row the shield held back (slowed or refused) for this long, s, "
        "with less than the progress rate covered, are stuck.",
    )

    @property
    def held_progress_m(self) -> float:
        """What a robot must cover in held_window_s while the shield holds it back, m."""
        return self.min_progress_m * self.held_window_s / self.progress_timeout_s


class ProgressChecker:
    """One robot's progress since its window started."""

    def __init__(self, params: ProgressParams | None = None):
        self.params = params or ProgressParams()
        self._anchor: tuple[float, float, float] | None = None  # x, y, t of the window's start
        self._timeout_s = self.params.progress_timeout_s  # of the current window
        self.refused_ticks = 0  # in a row
        self.refused_total = 0
        self.progressed = 0  # windows in which the robot covered min_progress_m
        self._held: deque[tuple[float, float, float]] = deque()  # x, y, t of held ticks in a row

    def reset(self, x: float, y: float, t: float, *, after_recovery: bool = False) -> None:
        """Start a new window here and now (a new goal, progress, or a recovery just ended:
        then the window is `retry_timeout_s` long)."""
        self._anchor = (x, y, t)
        self.refused_ticks = 0
        self._held.clear()
        p = self.params
        self._timeout_s = p.retry_timeout_s if after_recovery else p.progress_timeout_s

    def update(self, x: float, y: float, t: float, shield: ShieldVerdict = "clear") -> bool:
        """Record one tick; True when the robot is stuck. A window that made progress starts
        anew; a stuck robot stays stuck until `reset`."""
        if self._anchor is None:
            self.reset(x, y, t)
        if shield == "shield_stop":
            self.refused_ticks += 1
            self.refused_total += 1
        else:
            self.refused_ticks = 0
        x0, y0, t0 = self._anchor
        if shield != "shield_stop" and math.hypot(x - x0, y - y0) >= self.params.min_progress_m:
            self.reset(x, y, t)
            self.progressed += 1
            return False
        return (
            t - t0 >= self._timeout_s - TIME_TOLERANCE_S
            or self.refused_ticks >= self.params.max_refused_ticks
            or self._held_back(x, y, t, shield)
        )

    def _held_back(self, x: float, y: float, t: float, shield: ShieldVerdict) -> bool:
        """Whether the shield has held the robot back for held_window_s, with less than the
        progress rate covered since."""
        if shield == "clear":
            self._held.clear()
            return False
        self._held.append((x, y, t))
        window = self.params.held_window_s
        while len(self._held) > 1 and t - self._held[1][2] >= window - TIME_TOLERANCE_S:
            self._held.popleft()  # keep the newest pose at least a window old
        hx, hy, ht = self._held[0]
        return (
            t - ht >= window - TIME_TOLERANCE_S
            and math.hypot(x - hx, y - hy) < self.params.held_progress_m
        )

    @property
    def deadline(self) -> float | None:
        """Robot time the current window runs out at (None before the first tick)."""
        return None if self._anchor is None else self._anchor[2] + self._timeout_s

    @property
    def window_start(self) -> float | None:
        """Robot time the current window started at (None before the first tick)."""
        return None if self._anchor is None else self._anchor[2]
