"""The RL state: the local costmap and the next waypoint as a small image.

Polar (the paper's state): columns = distance from the robot (0 .. max_range),
rows = angle relative to the robot's yaw, increasing counter-clockwise, with
straight ahead in the middle row (row n_angle // 2). Channel 0 holds costmap
costs, channel 1 the waypoint as a small square. Each pixel takes the maximum
cost over a supersampled patch, so thin or distant obstacles never vanish.

Cartesian variants (paper, Table II): the window rotated by the yaw, the
window world-aligned with an arrow at the centre, and world-aligned with an
extra orientation channel.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Literal

import cv2
import numpy as np
from pydantic import BaseModel, Field

from common.costmap import INSCRIBED, LETHAL, UNKNOWN, CostmapGrid
from common.geometry import distance_and_bearing, to_robot_frame

WAYPOINT_VALUE = 255
ARROW_VALUE = 128

ObsKind = Literal["polar", "cart_rotated", "cart_arrow", "cart_channel"]


class StateParams(BaseModel):
    kind: ObsKind = Field("polar", description="Which image the state is.")
    n_range: int = Field(32, ge=4, description="Polar: columns (distance bins).")
    n_angle: int = Field(32, ge=4, description="Polar: rows (angle bins).")
    cart_size: int = Field(32, ge=4, description="Cartesian: image side in pixels.")
    max_range: float = Field(4.0, gt=0, description="Distance covered (half the 8 m window).")
    supersample: int = Field(
        4, ge=1, description="Least samples per pixel side (max-pooled); raised to one a cell."
    )
    waypoint_half_size: int = Field(1, ge=0, description="Waypoint square half-side, pixels.")
    cost_gamma: float = Field(
        1.0,
        gt=0,
        description="Inflated costs c (1..252) enter the image as 252 (c / 252)^gamma. With "
        "the paper's inflation (cost scaling 0.5) a 1 m corridor is uniformly 212-253; gamma "
        "g shows it as cost scaling 0.5 g would, without changing the planners' costmap.",
    )


@lru_cache(maxsize=4)
def _gamma_table(gamma: float) -> np.ndarray:
    """uint8 lookup: inflated costs 1..252 raised to ``gamma``; 0 and 253-255 unchanged."""
    table = np.arange(256, dtype=np.float64)
    band = slice(1, INSCRIBED)
    table[band] = (INSCRIBED - 1) * (table[band] / (INSCRIBED - 1)) ** gamma
    return np.round(table).astype(np.uint8)


@dataclass(frozen=True)
class _Pattern:
    lx: np.ndarray  # (K, 1024) float32 sample x offsets, cells (robot or world frame)
    ly: np.ndarray
    starts: np.ndarray  # index of each pixel's first sample, row-major pixels
    count: int  # samples before the padding


@dataclass
class State:
    image: np.ndarray  # uint8 (C, H, W)
    lost_sight: bool  # the waypoint is outside the area the image covers
    waypoint_pixel: tuple[int, int] | None  # (row, col)


class StateBuilder:
    """Builds a state image from a costmap, the robot pose and the waypoint."""

    def __init__(self, params: StateParams | None = None):
        self.params = p = params or StateParams()
        if p.kind == "polar":
            self.height, self.width = p.n_angle, p.n_range
        else:
            self.height = self.width = p.cart_size
        self.rotate = p.kind in ("polar", "cart_rotated")
        self.channels = 3 if p.kind == "cart_channel" else 2
        self._patterns: dict[float, _Pattern] = {}

    @property
    def shape(self) -> tuple[int, int, int]:
        return (self.channels, self.height, self.width)

    def obstacle_channel(self, costmap: CostmapGrid, x: float, y: float, yaw: float) -> np.ndarray:
        res = costmap.resolution
        pat = self._patterns.get(res)
        if pat is None:
            pat = self._patterns[res] = self._pattern(res)
        c, s = (math.cos(yaw), math.sin(yaw)) if self.rotate else (1.0, 0.0)
        # Sample offsets (cells) rotated and shifted to the robot; remap's nearest
        # pixel of (u - 0.5) is cell floor(u).
        map_u = cv2.addWeighted(pat.lx, c, pat.ly, -s, (x - costmap.origin_x) / res - 0.5)
        map_v = cv2.addWeighted(pat.lx, s, pat.ly, c, (y - costmap.origin_y) / res - 0.5)
        sampled = cv2.remap(
            np.ascontiguousarray(costmap.data, dtype=np.uint8),
            map_u,
            map_v,
            cv2.INTER_NEAREST,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=0,
        )
        samples = sampled.ravel()[: pat.count]  # without the padding
        out = np.maximum.reduceat(samples, pat.starts).reshape(self.height, self.width)
        gamma = self.params.cost_gamma
        if gamma != 1.0:  # monotone, so it commutes with the max-pooling
            out = _gamma_table(gamma)[out]
        out[out == UNKNOWN] = LETHAL  # unknown space is shown as an obstacle
        return out

    def _pattern(self, res: float) -> _Pattern:
        """Sample points of every pixel, pixel after pixel, in cells from the robot.

        At least ``supersample`` per pixel side, and at most res / sqrt(2) apart: then
        every cell in the covered area holds a sample (a disc of diameter res always
        does), so no cell falls between samples, however far or thin.
        """
        p = self.params
        gap = res / math.sqrt(2.0)
        per_pixel = []
        if p.kind == "polar":
            depth = p.max_range / p.n_range
            dphi = 2 * math.pi / p.n_angle
            n_rho = max(p.supersample, math.ceil(depth / gap))
            columns = []
            for col in range(p.n_range):
                # Outer arcs are the widest: the angular count grows with the distance.
                n_phi = max(p.supersample, math.ceil((col + 1) * depth * dphi / gap))
                rho = (col + (np.arange(n_rho) + 0.5) / n_rho) * depth
                frac = (np.arange(n_phi) + 0.5) / n_phi - 0.5
                # Row r covers angles centred on (r - n_angle // 2) * dphi.
                phi = (np.arange(p.n_angle)[:, None] - p.n_angle // 2 + frac[None, :]) * dphi
                pr = np.broadcast_to(rho[None, None, :], (p.n_angle, n_phi, n_rho))
                pp = np.broadcast_to(phi[:, :, None], pr.shape)
                columns.append((pr * np.cos(pp), pr * np.sin(pp)))
            for row in range(p.n_angle):
                for lx, ly in columns:
                    per_pixel.append((lx[row].ravel(), ly[row].ravel()))
        else:
            n = p.cart_size
            size = 2 * p.max_range / n
            k = max(p.supersample, math.ceil(size / gap))
            frac = (np.arange(k) + 0.5) / k
            for row in range(n):
                # Image row 0 is "up": robot forward (rotated) or world +y (world-aligned).
                v = np.repeat(p.max_range - (row + frac) * size, k)
                for col in range(n):
                    u = np.tile(-p.max_range + (col + frac) * size, k)
                    # Rotated: up = forward (+x robot), right = -y robot.
                    per_pixel.append((v, -u) if p.kind == "cart_rotated" else (u, v))
        counts = np.array([len(lx) for lx, _ in per_pixel])
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        lx = np.concatenate([lx for lx, _ in per_pixel]) / res
        ly = np.concatenate([ly for _, ly in per_pixel]) / res
        # One 2-D map for remap, padded to whole rows (the padding is not pooled).
        width = 1024
        count = lx.size
        pad = -count % width
        lx = np.concatenate([lx, np.zeros(pad)]).astype(np.float32).reshape(-1, width)
        ly = np.concatenate([ly, np.zeros(pad)]).astype(np.float32).reshape(-1, width)
        return _Pattern(lx, ly, starts.astype(np.intp), count)

    def waypoint_pixel(self, x: float, y: float, yaw: float, wx: float, wy: float):
        """(row, col) of the waypoint, or None when it is outside the covered area."""
        p = self.params
        if p.kind == "polar":
            dist, bearing = distance_and_bearing(x, y, yaw, wx, wy)
            if dist >= p.max_range:
                return None
            col = int(dist / p.max_range * p.n_range)
            row = int(round(bearing / (2 * math.pi / p.n_angle))) + p.n_angle // 2
            return (row % p.n_angle, col)
        if p.kind == "cart_rotated":
            fx, fy = to_robot_frame(np.array([wx, wy]), x, y, yaw)
            u, v = -fy, fx
        else:
            u, v = wx - x, wy - y
        n = p.cart_size
        col = int(math.floor((u + p.max_range) / (2 * p.max_range) * n))
        row = int(math.floor((p.max_range - v) / (2 * p.max_range) * n))
        if not (0 <= row < n and 0 <= col < n):
            return None
        return (row, col)

    def build(
        self, costmap: CostmapGrid, x: float, y: float, yaw: float, wx: float, wy: float
    ) -> State:
        p = self.params
        image = np.zeros(self.shape, np.uint8)
        image[0] = self.obstacle_channel(costmap, x, y, yaw)
        pixel = self.waypoint_pixel(x, y, yaw, wx, wy)
        if pixel is not None:
            self._draw_square(image[1], pixel, p.waypoint_half_size, wrap_rows=p.kind == "polar")
        if p.kind == "cart_arrow":
            self._draw_arrow(image[1], yaw)
        elif p.kind == "cart_channel":
            image[2] = np.uint8(
                round((math.atan2(math.sin(yaw), math.cos(yaw)) + math.pi) / (2 * math.pi) * 255)
            )
        return State(image, pixel is None, pixel)

    @staticmethod
    def _draw_square(channel: np.ndarray, pixel: tuple[int, int], half: int, wrap_rows: bool):
        rows, cols = channel.shape
        r, c = pixel
        rr = np.arange(r - half, r + half + 1)
        rr = rr % rows if wrap_rows else rr[(rr >= 0) & (rr < rows)]
        cc = np.arange(max(c - half, 0), min(c + half + 1, cols))
        channel[np.ix_(rr, cc)] = WAYPOINT_VALUE

    def _draw_arrow(self, channel: np.ndarray, yaw: float):
        n = self.width
        centre = (n / 2, n / 2)
        tip = (centre[0] + 0.3 * n * math.cos(yaw), centre[1] - 0.3 * n * math.sin(yaw))
        cv2.arrowedLine(
            channel,
            (int(centre[0]), int(centre[1])),
            (int(tip[0]), int(tip[1])),
            ARROW_VALUE,
            1,
            tipLength=0.4,
        )
