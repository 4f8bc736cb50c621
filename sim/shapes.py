"""Drawing solid shapes into occupancy grids (world coordinates)."""

from __future__ import annotations

import math

import cv2
import numpy as np

from common.grid import OCCUPIED, OccupancyGrid


def box_corners(cx: float, cy: float, length: float, width: float, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    hl, hw = length / 2, width / 2
    local = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
    return np.stack(
        [cx + c * local[:, 0] - s * local[:, 1], cy + s * local[:, 0] + c * local[:, 1]], axis=-1
    )


def fill_polygon(grid: OccupancyGrid, corners_xy: np.ndarray, value: int = OCCUPIED) -> None:
    """Fill a polygon given in world coordinates (cells whose centre lies inside)."""
    px = (corners_xy - (grid.origin_x, grid.origin_y)) / grid.resolution - 0.5
    pts = np.round(px * 16).astype(np.int32)
    cv2.fillPoly(grid.data, [pts], int(value), lineType=cv2.LINE_8, shift=4)


def fill_box(
    grid: OccupancyGrid,
    cx: float,
    cy: float,
    length: float,
    width: float,
    angle: float = 0.0,
    value: int = OCCUPIED,
) -> None:
    fill_polygon(grid, box_corners(cx, cy, length, width, angle), value)


def fill_segment(
    grid: OccupancyGrid,
    x0: float,
    y0: float,
    x1: float,
    y1: float,
    thickness: float,
    value: int = OCCUPIED,
) -> None:
    """A wall from (x0, y0) to (x1, y1) of the given thickness."""
    length = math.hypot(x1 - x0, y1 - y0)
    fill_box(
        grid,
        (x0 + x1) / 2,
        (y0 + y1) / 2,
        length + thickness,
        thickness,
        math.atan2(y1 - y0, x1 - x0),
        value,
    )


def fill_disc(
    grid: OccupancyGrid, cx: float, cy: float, radius: float, value: int = OCCUPIED
) -> None:
    centre = (
        (cx - grid.origin_x) / grid.resolution - 0.5,
        (cy - grid.origin_y) / grid.resolution - 0.5,
    )
    cv2.circle(
        grid.data,
        (int(round(centre[0] * 16)), int(round(centre[1] * 16))),
        int(round(radius / grid.resolution * 16)),
        int(value),
        -1,
        cv2.LINE_8,
        shift=4,
    )


def fill_discs_overlapped(grid: OccupancyGrid, centres: np.ndarray, radius: float) -> None:
    """Mark occupied every cell that a disc of ``radius`` at any of ``centres`` overlaps.

    Conservative where ``fill_disc`` is not: a disc one and a half cells
    across, drawn by cell centres, comes out as a plus sign that the LiDAR and the robot's
    corners could slip into between two touching cylinders.
    """
    res = grid.resolution
    reach = int(math.ceil(radius / res)) + 1
    offsets = np.arange(-reach, reach + 1)
    for cx, cy in np.asarray(centres, dtype=np.float64).reshape(-1, 2):
        r0, c0 = (int(v) for v in grid.world_to_cell(cx, cy))
        rows, cols = np.meshgrid(r0 + offsets, c0 + offsets, indexing="ij")
        # The point of each cell nearest the centre, and whether it lies inside the disc.
        x_lo, y_lo = grid.origin_x + cols * res, grid.origin_y + rows * res
        dx = np.clip(cx, x_lo, x_lo + res) - cx
        dy = np.clip(cy, y_lo, y_lo + res) - cy
        inside = np.hypot(dx, dy) < radius - 1e-9  # a cell the disc only touches stays free
        hit = inside & grid.in_bounds(rows, cols)
        grid.data[rows[hit], cols[hit]] = OCCUPIED


def border_walls(grid: OccupancyGrid, thickness: float = 0.1) -> None:
    n = max(1, int(round(thickness / grid.resolution)))
    grid.data[:n, :] = OCCUPIED
    grid.data[-n:, :] = OCCUPIED
    grid.data[:, :n] = OCCUPIED
    grid.data[:, -n:] = OCCUPIED
