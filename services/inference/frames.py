"""Per-robot history of states, stacked: the one stacking rule of training and serving.

A policy trained on ``frames`` states ``period`` apart gets, for each robot, its newest
state and the ones it saw about ``period``, ``2 * period``, ... before, by the robot's own
stamps: the edge stamps states with the robot's scan stamps and a period of the training
env's control period times its ``frame_gap``; the training env itself stamps them with its
step count and a period of ``frame_gap`` steps. Where no state of that age is at hand
(the robot's first ticks, a gap in its stream, a restart) the oldest newer one stands in,
so an episode's first state is repeated until there is a past: a policy never sees a
stale past as if it were recent.
"""

from __future__ import annotations

from collections import deque

import numpy as np

MAX_KEPT = 256  # states per robot: 0.6 s apart at a 100 Hz stream, with room


class FrameHistory:
    def __init__(self, frames: int, period: float, tolerance: float | None = None):
        if frames < 1 or period <= 0:
            raise ValueError(f"need frames >= 1 and period > 0, got {frames}, {period}")
        self.frames, self.period = int(frames), float(period)
        self.tolerance = period / 2 if tolerance is None else float(tolerance)
        self._seen: dict[str, deque[tuple[float, np.ndarray]]] = {}

    def stack(self, robot_id: str, stamp: float | None, image: np.ndarray) -> np.ndarray:
        """(C * frames, H, W): the robot's past states, oldest first, then ``image``.
        Without a stamp nothing is remembered and ``image`` is repeated."""
        if self.frames == 1:
            return image
        if stamp is None:
            return np.concatenate([image] * self.frames, axis=0)
        # Pruned by age below; the cap only bounds a robot that floods stamps.
        seen = self._seen.setdefault(robot_id, deque(maxlen=MAX_KEPT))
        if seen and stamp == seen[-1][0]:  # the same scan planned again
            seen.pop()
        elif seen and stamp < seen[-1][0]:  # the robot's clock went back: a restart
            seen.clear()
        chosen = [image]
        for k in range(1, self.frames):
            past = self._pick(seen, stamp - k * self.period)
            chosen.append(chosen[-1] if past is None else past)
        seen.append((stamp, image))
        horizon = stamp - (self.frames - 1) * self.period - self.tolerance
        while seen and seen[0][0] < horizon:
            seen.popleft()
        return np.concatenate(chosen[::-1], axis=0)

    def _pick(self, seen, when: float) -> np.ndarray | None:
        """The state nearest to `when` within the tolerance, else the oldest newer one
        (None: there is none, the newest stands in)."""
        best = min(seen, key=lambda f: abs(f[0] - when), default=None)
        if best is not None and abs(best[0] - when) <= self.tolerance:
            return best[1]
        return next((image for t, image in seen if t > when), None)

    def forget(self, robot_id: str) -> None:
        self._seen.pop(robot_id, None)
