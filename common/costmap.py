"""A layered rolling-window costmap with the semantics of ROS costmap_2d.

Layers: static (from a map), obstacle (marking and ray-trace clearing from a
LaserScan) and inflation. Values: 0 free, 1..252 inflated, 253 inscribed,
254 lethal, 255 unknown; inflation ``252 * exp(-k * (d - r_inscribed))``.
Arrays are (rows = y, cols = x) with cell [0, 0] at ``origin``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np
from pydantic import BaseModel, Field

from common.grid import OCCUPIED_THRESHOLD, OccupancyGrid, crop_window
from common.robot import DEFAULT_ROBOT, Footprint

FREE = 0
MAX_INFLATED = 252
INSCRIBED = 253
LETHAL = 254
UNKNOWN = 255


class CostmapParams(BaseModel):
    """Local costmap parameters, named as in costmap_2d / Nav2."""

    width_m: float = Field(8.0, gt=0, description="Rolling window width (paper: 8 m).")
    height_m: float = Field(8.0, gt=0, description="Rolling window height (paper: 8 m).")
    resolution: float = Field(0.05, gt=0, description="Cell size, m.")
    footprint_length: float = Field(
        DEFAULT_ROBOT.footprint.length, gt=0, description="Robot length along x, m."
    )
    footprint_width: float = Field(
        DEFAULT_ROBOT.footprint.width, gt=0, description="Robot width along y, m."
    )
    inflation_radius: float = Field(0.5, ge=0, description="Inflation radius, m (paper: 0.5).")
    cost_scaling_factor: float = Field(
        0.5, ge=0, description="k in 252*exp(-k*(d-r_inscribed)), 1/m (paper: 0.5)."
    )
    obstacle_range: float = Field(4.0, gt=0, description="Mark hits closer than this, m.")
    raytrace_range: float = Field(4.5, gt=0, description="Clear free space up to this, m.")
    inf_is_valid: bool = Field(True, description="Treat inf ranges as max-range (clears).")
    track_unknown_space: bool = Field(False, description="Unseen obstacle-layer cells are 255.")

    @property
    def footprint(self) -> Footprint:
        return Footprint(length=self.footprint_length, width=self.footprint_width)

    @property
    def inscribed_radius(self) -> float:
        return self.footprint.inscribed_radius

    @property
    def circumscribed_radius(self) -> float:
        return self.footprint.circumscribed_radius

    @property
    def shape(self) -> tuple[int, int]:
        return (
            int(round(self.height_m / self.resolution)),
            int(round(self.width_m / self.resolution)),
        )


@dataclass
class CostmapGrid:
    """The master grid of a costmap: what planners and the polar state read."""

    data: np.ndarray  # uint8 (rows, cols)
    resolution: float
    origin_x: float
    origin_y: float

    def world_to_cell(self, x, y):
        col = np.floor((np.asarray(x) - self.origin_x) / self.resolution).astype(np.int64)
        row = np.floor((np.asarray(y) - self.origin_y) / self.resolution).astype(np.int64)
        return row, col

    def cell_to_world(self, row, col):
        return (
            self.origin_x + (np.asarray(col) + 0.5) * self.resolution,
            self.origin_y + (np.asarray(row) + 0.5) * self.resolution,
        )

    def cost_at(self, x, y, outside: int = FREE) -> np.ndarray:
        """Cost at world points; ``outside`` for points beyond the window."""
        row, col = self.world_to_cell(x, y)
        return read_cells(self.data, row, col, outside)


def read_cells(values: np.ndarray, row: np.ndarray, col: np.ndarray, outside) -> np.ndarray:
    """``values[row, col]``, ``outside`` where the cell is beyond the grid."""
    rows, cols = values.shape
    inside = (row >= 0) & (row < rows) & (col >= 0) & (col < cols)
    out = np.full(np.shape(row), outside, values.dtype)
    out[inside] = values[row[inside], col[inside]]
    return out


_LUT_STEPS = 16  # distance-table entries per cell: costs within 1/16 cell of exact


@lru_cache(maxsize=16)
def _inflation_table(resolution: float, r_ins: float, r_inf: float, k: float) -> np.ndarray:
    """Cost by distance in 1/16 cells: 253 within r_inscribed, decay to r_inflation, 0 after."""
    reach = max(r_inf, r_ins)
    d = np.arange(int(np.ceil(reach / resolution * _LUT_STEPS)) + 2) / _LUT_STEPS * resolution
    decay = MAX_INFLATED * np.exp(-k * np.maximum(d - r_ins, 0.0))
    cost = np.where(d <= r_inf, decay, 0.0).astype(np.uint8)
    cost[d <= r_ins] = INSCRIBED
    cost[-1] = 0  # the last entry stands for every distance beyond the reach
    return cost


def inflate(lethal: np.ndarray, params: CostmapParams) -> np.ndarray:
    """Inflation costs (uint8) for a boolean lethal mask, as costmap_2d's inflation layer."""
    free = np.ascontiguousarray(~lethal).view(np.uint8)  # 1 off the obstacles, 0 on them
    return _inflate_free(free, params)


def _inflate_free(free: np.ndarray, params: CostmapParams) -> np.ndarray:
    """`inflate` of the uint8 mask that is 1 off the obstacles and 0 on them."""
    if free.all():
        return np.zeros(free.shape, np.uint8)
    table = _inflation_table(
        params.resolution,
        params.inscribed_radius,
        params.inflation_radius,
        params.cost_scaling_factor,
    )
    reach = _reach_lookup(table.tobytes())
    if reach is not None:
        return _inflate_within_reach(free, reach)
    dist = cv2.distanceTransform(free, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)  # exact, in cells
    steps = np.multiply(dist, _LUT_STEPS, out=dist)
    np.minimum(steps, len(table) - 1, out=steps)
    if len(table) <= 256:
        # An 8-bit index, one table lookup in OpenCV. Distance 0 is an obstacle cell (any
        # other is 1 cell or more), so the table's first entry is LETHAL.
        return cv2.LUT(steps.astype(np.uint8), _lut256(table))
    cost = table[steps.astype(np.int32)]
    cost[free == 0] = LETHAL
    return cost


@lru_cache(maxsize=16)
def _lut256_cached(table_bytes: bytes) -> np.ndarray:
    lut = np.zeros(256, np.uint8)
    lut[: len(table_bytes)] = np.frombuffer(table_bytes, np.uint8)
    lut[0] = LETHAL  # distance 0: the obstacle cell itself
    return lut


def _lut256(table: np.ndarray) -> np.ndarray:
    """`table` padded to the 256 entries cv2.LUT takes, entry 0 (an obstacle cell) LETHAL."""
    return _lut256_cached(table.tobytes())


@dataclass(frozen=True)
class _ReachLookup:
    """What `_inflate_within_reach` needs of one inflation table."""

    cells: int  # the farthest whole-cell offset that can still have a cost
    cost_of_squared: np.ndarray  # uint8[256]: cost by squared distance in cells (255: far)


_SATURATED_SQUARE = np.minimum(np.arange(256) ** 2, 255).astype(np.uint8)  # n*n, 255 from 16


@lru_cache(maxsize=16)
def _reach_lookup(table_bytes: bytes) -> _ReachLookup | None:
    """The lookup when every cost lies within a squared distance below 255 cells (the
    defaults': 101, 10 cells), else None. Its costs are the distance transform's: the same
    float32 square root, scaling and truncation, so both paths give the same grid."""
    table = np.frombuffer(table_bytes, np.uint8)
    if len(table) > 256:
        return None
    squared = np.arange(256, dtype=np.float32)
    steps = np.minimum(np.sqrt(squared) * np.float32(_LUT_STEPS), np.float32(len(table) - 1))
    index = steps.astype(np.uint8)
    if index[255] != len(table) - 1:  # a cost beyond the saturated 255: too far to reach
        return None
    cost_of_squared = _lut256(table)[index]
    costly = np.flatnonzero(index < len(table) - 1)
    cells = math.isqrt(int(costly[-1]))
    return _ReachLookup(cells, cost_of_squared)


def _inflate_within_reach(free: np.ndarray, reach: _ReachLookup) -> np.ndarray:
    """Exact inflation from squared distances bounded to the table's reach.

    The squared distance to the nearest obstacle is the minimum over the columns within
    reach of (column offset^2 + that column's distance to its nearest obstacle^2): first
    the distance along each column (by doubling shifts, each `s` cells at cost `s`), then
    the minimum across the columns within reach, all in saturating uint8 arithmetic (255:
    farther than any cost reaches). A few dozen vector operations instead of the full
    Euclidean transform, and exactly its costs wherever there is a cost.
    """
    rows, cols = free.shape
    along = cv2.multiply(free, 255)  # 0 on obstacles, 255 ("far") elsewhere
    shift = 1
    while shift <= reach.cells and shift < rows:
        cv2.min(along[shift:], cv2.add(along[:-shift], shift), dst=along[shift:])
        cv2.min(along[:-shift], cv2.add(along[shift:], shift), dst=along[:-shift])
        shift *= 2
    # Rows of the transposed array are the columns: the offsets across are row slices.
    along_sq = cv2.transpose(cv2.LUT(along, _SATURATED_SQUARE))
    squared = along_sq.copy()
    for offset in range(1, min(reach.cells, cols - 1) + 1):
        extra = offset * offset
        cv2.min(squared[offset:], cv2.add(along_sq[:-offset], extra), dst=squared[offset:])
        cv2.min(squared[:-offset], cv2.add(along_sq[offset:], extra), dst=squared[:-offset])
    return cv2.LUT(cv2.transpose(squared), reach.cost_of_squared)


_SHIFT = 4  # fixed-point bits for sub-cell polygon vertices
_SUBPIXEL = 1 << _SHIFT


@lru_cache(maxsize=16)
def _beam_directions(angle_min: float, angle_increment: float, n: int) -> tuple[np.ndarray, ...]:
    angles = angle_min + angle_increment * np.arange(n)
    return np.cos(angles), np.sin(angles)


class LayeredCostmap:
    """Rolling-window costmap centred on the robot, updated from LaserScans."""

    def __init__(
        self, params: CostmapParams | None = None, static_map: OccupancyGrid | None = None
    ):
        self.params = params or CostmapParams()
        self.static_map = static_map
        self.rows, self.cols = self.params.shape
        fill = UNKNOWN if self.params.track_unknown_space else FREE
        self._obstacle = np.full((self.rows, self.cols), fill, np.uint8)
        self._cell = None  # lattice index of the window's lower-left cell
        self._lattice = (static_map.origin_x, static_map.origin_y) if static_map else (0.0, 0.0)
        self._unseen = UNKNOWN if self.params.track_unknown_space else FREE
        # The map's costs, once: each tick's static layer is a crop of them.
        self._static_costs = None if static_map is None else self._map_costs(static_map)

    def _map_costs(self, static_map: OccupancyGrid) -> OccupancyGrid:
        costs = np.zeros(static_map.data.shape, np.uint8)
        costs[static_map.data >= OCCUPIED_THRESHOLD] = LETHAL
        if self.params.track_unknown_space:
            costs[static_map.data < 0] = UNKNOWN
        return dataclasses.replace(static_map, data=costs)

    @property
    def origin(self) -> tuple[float, float]:
        res = self.params.resolution
        return (self._lattice[0] + self._cell[1] * res, self._lattice[1] + self._cell[0] * res)

    def reset(self) -> None:
        self._obstacle[:] = UNKNOWN if self.params.track_unknown_space else FREE
        self._cell = None

    def _roll_to(self, x: float, y: float) -> None:
        """Move the window so the robot is at its centre, keeping overlapping obstacle cells."""
        res = self.params.resolution
        cell = (
            int(math.floor((y - self._lattice[1]) / res)) - self.rows // 2,
            int(math.floor((x - self._lattice[0]) / res)) - self.cols // 2,
        )
        if self._cell is None or cell == self._cell:
            self._cell = cell
            return
        dr, dc = cell[0] - self._cell[0], cell[1] - self._cell[1]
        fill = UNKNOWN if self.params.track_unknown_space else FREE
        shifted = np.full_like(self._obstacle, fill)
        rs, re = max(0, -dr), min(self.rows, self.rows - dr)
        cs, ce = max(0, -dc), min(self.cols, self.cols - dc)
        if rs < re and cs < ce:
            shifted[rs:re, cs:ce] = self._obstacle[rs + dr : re + dr, cs + dc : ce + dc]
        self._obstacle = shifted
        self._cell = cell

    def update(
        self,
        ranges: np.ndarray,
        angle_min: float,
        angle_increment: float,
        range_min: float,
        range_max: float,
        x: float,
        y: float,
        yaw: float,
        sensor_offset: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ) -> CostmapGrid:
        """Integrate one scan taken at robot pose (x, y, yaw); return the master grid."""
        p = self.params
        self._roll_to(x, y)
        ox, oy = self.origin
        res = p.resolution
        c, s = math.cos(yaw), math.sin(yaw)
        sx = x + c * sensor_offset[0] - s * sensor_offset[1]
        sy = y + s * sensor_offset[0] + c * sensor_offset[1]
        ranges = np.asarray(ranges, dtype=np.float64)
        bc, bs = _beam_directions(
            float(angle_min) + float(sensor_offset[2]), float(angle_increment), ranges.shape[0]
        )
        wc, ws = c * bc - s * bs, s * bc + c * bs  # beam directions in the world frame

        with np.errstate(invalid="ignore"):
            hit = np.isfinite(ranges) & (ranges >= range_min) & (ranges <= range_max)
            # inf must not sneak in through "> range_max" when it is not valid.
            over = np.isfinite(ranges) & (ranges > range_max)
            no_return = (np.isposinf(ranges) if p.inf_is_valid else False) | over
        clear_to = np.where(hit, ranges, np.where(no_return, min(range_max, p.raytrace_range), 0.0))
        clear_to = np.minimum(clear_to, p.raytrace_range)
        # Ray-trace clearing: the cells swept by the rays, short of each hit cell, are free.
        # The rays' union is the star-shaped polygon of their end points, so one polygon
        # fill clears them all (dense scans leave no gaps between neighbouring rays).
        shorten = np.maximum(clear_to - res, 0.0)
        ends = np.stack([(sx - ox + wc * shorten) / res, (sy - oy + ws * shorten) / res], axis=-1)
        if self._full_circle(angle_increment, ranges.shape[0]):
            polygon = ends
        else:
            polygon = np.vstack([[(sx - ox) / res, (sy - oy) / res], ends])
        # fillPoly puts pixel centres at integers; cell centres are at +0.5 in cell units.
        pts = np.round((polygon - 0.5) * _SUBPIXEL).astype(np.int32)
        cv2.fillPoly(self._obstacle, [pts], FREE, lineType=cv2.LINE_8, shift=_SHIFT)
        # Mark hits within obstacle range.
        mark = hit & (ranges <= p.obstacle_range)
        mc = np.floor((sx + wc[mark] * ranges[mark] - ox) / res).astype(np.int64)
        mr = np.floor((sy + ws[mark] * ranges[mark] - oy) / res).astype(np.int64)
        inside = (mr >= 0) & (mr < self.rows) & (mc >= 0) & (mc < self.cols)
        self._obstacle[mr[inside], mc[inside]] = LETHAL
        return self.master()

    @staticmethod
    def _full_circle(angle_increment: float, n: int) -> bool:
        return abs(angle_increment) * n >= 2 * math.pi - 1e-6

    def static_layer(self) -> np.ndarray:
        """The static layer in the current window (uint8 costs)."""
        if self._static_costs is None:
            return np.zeros((self.rows, self.cols), np.uint8)
        ox, oy = self.origin
        return crop_window(self._static_costs, ox, oy, self.rows, self.cols, fill=self._unseen)

    def master(self) -> CostmapGrid:
        ox, oy = self.origin
        if self.static_map is None and not self.params.track_unknown_space:
            # The obstacle layer alone, and it holds only FREE and LETHAL cells.
            free = (self._obstacle != LETHAL).view(np.uint8)
            return CostmapGrid(_inflate_free(free, self.params), self.params.resolution, ox, oy)
        static = self.static_layer()
        lethal = (static == LETHAL) | (self._obstacle == LETHAL)
        cost = inflate(lethal, self.params)
        # As costmap_2d's layer merge: a cell is unknown only if no layer knows it (the
        # obstacle layer's unknown never hides the map, and a scan reveals map-unknown cells).
        unknown = self._obstacle == UNKNOWN
        if self.static_map is not None:
            unknown &= static == UNKNOWN
        unknown &= cost < INSCRIBED  # inflation overrides unknown only from inscribed up
        cost[unknown] = UNKNOWN
        return CostmapGrid(cost, self.params.resolution, ox, oy)
