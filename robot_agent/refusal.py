"""How a robot answers a full edge's refusals (docs/protocol.md, Refusal).

Refused, the robot stands (its watchdog stops it as no command comes). Refused a second
time with no command in between, no other worker answers it either (replicas per robot),
so it holds its ticks back for the refusal's `retry_after_s`: a full edge is asked again
once per retry, not sent every tick. The agent and `bench fleet`'s virtual robots both
follow it.
"""

from __future__ import annotations

import math


class RefusalBackoff:
    """One robot's refusals and whether its ticks are held back now. Not thread-safe."""

    def __init__(self) -> None:
        self.refused = False  # a refusal came, and no command since
        self._held_until = -math.inf  # no tick is sent before this (the caller's clock)

    def refusal(self, now: float, retry_after_s: float) -> None:
        """A refusal of one of this robot's ticks came at `now`."""
        if self.refused:
            self._held_until = now + retry_after_s
        self.refused = True

    def command(self) -> None:
        """A command for this robot came: it is served again."""
        self.refused, self._held_until = False, -math.inf

    def holds(self, now: float) -> bool:
        """Is the tick due at `now` held back?"""
        return now < self._held_until
