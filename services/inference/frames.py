"""Per-robot history of polar states, stacked as the policy was trained on them.

A policy trained on ``frames`` states ``period`` seconds apart (the training env's
control period times its ``frame_gap``) gets, for each robot, its newest state and the
ones it saw about ``period``, ``2 * period``, ... seconds before, by the robot's own scan
stamps. Where no state of that age is at hand (the robot's first tick, a gap in its
stream, a restart) the next newer one stands in, as the training env repeats its first
state at a reset: a policy never sees a stale past as if it were recent.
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
            past = self._nearest(seen, stamp - k * self.period)
            chosen.append(chosen[-1] if past is None else past)
        seen.append((stamp, image))
        horizon = stamp - (self.frames - 1) * self.period - self.tolerance
        while seen and seen[0][0] < horizon:
            seen.popleft()
        return np.concatenate(chosen[::-1], axis=0)

    def _nearest(self, seen, when: float) -> np.ndarray | None:
        best = min(seen, key=lambda f: abs(f[0] - when), default=None)
        if best is None or abs(best[0] - when) > self.tolerance:
            return None
        return best[1]

    def forget(self, robot_id: str) -> None:
        self._seen.pop(robot_id, None)
