"""Vectorised 2D LiDAR ray casting on an occupancy grid."""

from __future__ import annotations

import math

import cv2
import numpy as np

from common.robot import LidarParams


class Lidar:
    """Samples each ray at half a cell (one ``cv2.remap`` for all beams), then finds where,
    between the last free sample and the first occupied one, the ray enters an occupied
    cell: exact, where bisection was within 1.6 mm."""

    def __init__(self, params: LidarParams | None = None):
        self.params = p = params or LidarParams()
        self.angles = p.angle_min + p.angle_increment * np.arange(p.beams)
        self._cos, self._sin = np.cos(self.angles), np.sin(self.angles)
        self._rays: dict[float, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    def _ray_samples(self, resolution: float):
        """Sample distances and their offsets (cells) along every beam, sensor frame."""
        rays = self._rays.get(resolution)
        if rays is None:
            step = 0.5 * resolution
            t = np.arange(1, int(self.params.range_max / step) + 1) * step
            tc = t / resolution
            rays = (
                t,
                (self._cos[:, None] * tc[None, :]).astype(np.float32),
                (self._sin[:, None] * tc[None, :]).astype(np.float32),
            )
            self._rays[resolution] = rays
        return rays

    def cast(
        self,
        occupied: np.ndarray,
        resolution: float,
        origin: tuple[float, float],
        x: float,
        y: float,
        yaw: float,
        rng: np.random.Generator | None = None,
    ) -> np.ndarray:
        """Ranges (float32) from sensor pose (x, y, yaw) on a boolean grid (rows = y)."""
        p = self.params
        t, px, py = self._ray_samples(resolution)
        step = 0.5 * resolution
        c, s = math.cos(yaw), math.sin(yaw)
        dx = c * self._cos - s * self._sin
        dy = s * self._cos + c * self._sin
        # Continuous cell coordinates; remap's nearest pixel of (u - 0.5) is floor(u).
        u0, v0 = (x - origin[0]) / resolution, (y - origin[1]) / resolution
        grid = occupied.view(np.uint8) if occupied.dtype == bool else (occupied != 0).view(np.uint8)
        map_x = cv2.addWeighted(px, c, py, -s, u0 - 0.5)
        map_y = cv2.addWeighted(px, s, py, c, v0 - 0.5)
        samples = cv2.remap(
            grid, map_x, map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0
        )
        first = samples.argmax(axis=1)  # the first 1 of each row (0 when none)
        any_hit = samples[np.arange(p.beams), first] > 0
        hi = t[first]
        lo = np.maximum(hi - step, 0.0)
        # Half a cell apart, consecutive samples straddle at most one x and one y grid
        # line: walk those crossings (DDA) from the last free sample for the exact entry.
        du, dv = dx / resolution, dy / resolution
        cu, cv = np.floor(u0 + du * lo), np.floor(v0 + dv * lo)
        with np.errstate(divide="ignore", invalid="ignore"):
            tx = np.where(du != 0, (cu + (du > 0) - u0) / du, np.inf)
            ty = np.where(dv != 0, (cv + (dv > 0) - v0) / dv, np.inf)
        x_first = tx <= ty
        ca = cu + np.where(x_first, np.sign(du), 0.0)
        ra = cv + np.where(x_first, 0.0, np.sign(dv))
        entry = np.where(
            self._solid(grid, cv, cu),
            lo,
            np.where(self._solid(grid, ra, ca), np.minimum(tx, ty), np.maximum(tx, ty)),
        )
        ranges = np.where(any_hit, np.clip(entry, lo, hi), np.inf)
        if rng is not None and p.range_noise_std > 0:
            ranges = ranges + rng.normal(0.0, p.range_noise_std, ranges.shape)
        ranges = np.where(ranges > p.range_max, np.inf, ranges)
        ranges = np.where(ranges < p.range_min, p.range_min, ranges)
        return ranges.astype(np.float32)

    @staticmethod
    def _solid(grid: np.ndarray, row: np.ndarray, col: np.ndarray) -> np.ndarray:
        """Occupancy at float cell indices; outside the grid is free (as remap's border)."""
        r, c = row.astype(np.int64), col.astype(np.int64)
        inside = (r >= 0) & (r < grid.shape[0]) & (c >= 0) & (c < grid.shape[1])
        out = np.zeros(r.shape, bool)
        out[inside] = grid[r[inside], c[inside]] > 0
        return out
