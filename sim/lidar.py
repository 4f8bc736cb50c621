"""Vectorised 2D LiDAR ray casting on an occupancy grid."""

from __future__ import annotations

import math

import cv2
import numpy as np
from pydantic import BaseModel, Field


class LidarParams(BaseModel):
    beams: int = Field(360, ge=8, description="Beams per scan.")
    fov: float = Field(2 * math.pi, gt=0, le=2 * math.pi, description="Field of view, rad.")
    range_min: float = Field(0.05, ge=0, description="Minimum range, m.")
    range_max: float = Field(8.0, gt=0, description="Maximum range, m; no return reads inf.")
    rate_hz: float = Field(5.0, gt=0, description="Scan rate (paper: 5 Hz).")
    range_noise_std: float = Field(0.0, ge=0, description="Gaussian range noise, m.")

    @property
    def angle_min(self) -> float:
        return -math.pi if self.fov >= 2 * math.pi - 1e-9 else -self.fov / 2

    @property
    def angle_increment(self) -> float:
        full = self.fov >= 2 * math.pi - 1e-9
        return self.fov / self.beams if full else self.fov / (self.beams - 1)

    @property
    def angle_max(self) -> float:
        return self.angle_min + self.angle_increment * (self.beams - 1)


class Lidar:
    """Samples each ray at half a cell (one ``cv2.remap`` for all beams), then refines
    each first hit by bisection."""

    REFINE_STEPS = 4

    def __init__(self, params: LidarParams | None = None):
        self.params = p = params or LidarParams()
        self.angles = p.angle_min + p.angle_increment * np.arange(p.beams)
        self._cos, self._sin = np.cos(self.angles), np.sin(self.angles)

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
        step = 0.5 * resolution
        t = (np.arange(1, int(p.range_max / step) + 1) * step).astype(np.float32)
        c, s = math.cos(yaw), math.sin(yaw)
        dx = c * self._cos - s * self._sin
        dy = s * self._cos + c * self._sin
        # Continuous cell coordinates; remap's nearest pixel of (u - 0.5) is floor(u).
        fx, fy = (x - origin[0]) / resolution - 0.5, (y - origin[1]) / resolution - 0.5
        grid = occupied.view(np.uint8) if occupied.dtype == bool else occupied.astype(np.uint8)
        tc = t / np.float32(resolution)
        map_x = np.float32(fx) + dx.astype(np.float32)[:, None] * tc[None, :]
        map_y = np.float32(fy) + dy.astype(np.float32)[:, None] * tc[None, :]
        samples = cv2.remap(
            grid, map_x, map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0
        )
        hits = samples > 0
        any_hit = hits.any(axis=1)
        hi = t[np.argmax(hits, axis=1)].astype(np.float64)
        lo = np.maximum(hi - step, 0.0)
        rows, cols = occupied.shape
        for _ in range(self.REFINE_STEPS):
            mid = 0.5 * (lo + hi)
            col = np.floor(fx + 0.5 + dx * mid / resolution).astype(np.int64)
            row = np.floor(fy + 0.5 + dy * mid / resolution).astype(np.int64)
            inside = (row >= 0) & (row < rows) & (col >= 0) & (col < cols)
            h = np.zeros(mid.shape, bool)
            h[inside] = occupied[row[inside], col[inside]]
            hi = np.where(h, mid, hi)
            lo = np.where(h, lo, mid)
        ranges = np.where(any_hit, hi, np.inf)
        if rng is not None and p.range_noise_std > 0:
            ranges = ranges + rng.normal(0.0, p.range_noise_std, ranges.shape)
        ranges = np.where(ranges > p.range_max, np.inf, ranges)
        ranges = np.where(ranges < p.range_min, p.range_min, ranges)
        return ranges.astype(np.float32)
