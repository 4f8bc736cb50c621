"""Occupancy grids and ROS map_server maps (YAML + PGM).

Convention (as nav_msgs/OccupancyGrid): ``data[row, col]`` with row = y and col = x,
cell [0, 0] at ``origin`` (its lower-left corner), values -1 unknown, 0..100 occupancy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import yaml

UNKNOWN = -1
FREE = 0
OCCUPIED = 100
# A cell is an obstacle at this occupancy (0-100) and above: map_server's default
# occupied_thresh of 0.65, used by every reader of a grid (costmap, planners, simulator).
OCCUPIED_THRESHOLD = 65
FREE_THRESHOLD = 19.6  # map_server's free_thresh (0.196): a cell below it is free


@dataclass
class OccupancyGrid:
    data: np.ndarray  # int8 (rows, cols)
    resolution: float
    origin_x: float = 0.0
    origin_y: float = 0.0
    origin_yaw: float = 0.0

    @property
    def shape(self) -> tuple[int, int]:
        return self.data.shape

    @property
    def width_m(self) -> float:
        return self.data.shape[1] * self.resolution

    @property
    def height_m(self) -> float:
        return self.data.shape[0] * self.resolution

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) of the grid in the world, m (matplotlib's extent)."""
        return (
            self.origin_x,
            self.origin_x + self.width_m,
            self.origin_y,
            self.origin_y + self.height_m,
        )

    def occupied(self) -> np.ndarray:
        return self.data >= OCCUPIED_THRESHOLD

    def unknown(self) -> np.ndarray:
        return self.data < 0

    def world_to_cell(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """World coordinates -> (row, col) integer indices (may be out of bounds)."""
        col = np.floor((np.asarray(x) - self.origin_x) / self.resolution).astype(np.int64)
        row = np.floor((np.asarray(y) - self.origin_y) / self.resolution).astype(np.int64)
        return row, col

    def cell_to_world(self, row, col) -> tuple[np.ndarray, np.ndarray]:
        """(row, col) -> world coordinates of the cell centre."""
        x = self.origin_x + (np.asarray(col) + 0.5) * self.resolution
        y = self.origin_y + (np.asarray(row) + 0.5) * self.resolution
        return x, y

    def in_bounds(self, row, col) -> np.ndarray:
        rows, cols = self.data.shape
        return (row >= 0) & (row < rows) & (col >= 0) & (col < cols)

    def copy(self) -> OccupancyGrid:
        return OccupancyGrid(
            self.data.copy(), self.resolution, self.origin_x, self.origin_y, self.origin_yaw
        )


def empty_grid(
    width_m: float, height_m: float, resolution: float, origin=(0.0, 0.0)
) -> OccupancyGrid:
    rows, cols = int(round(height_m / resolution)), int(round(width_m / resolution))
    return OccupancyGrid(np.zeros((rows, cols), np.int8), resolution, origin[0], origin[1])


class MapFormatError(ValueError):
    """A map_server YAML or image that cannot be read, naming the file and the problem."""


def load_map(yaml_path: str | Path) -> OccupancyGrid:
    """Load a ROS map_server map (trinary mode: occupied, free, unknown)."""
    yaml_path = Path(yaml_path)
    try:
        meta = yaml.safe_load(yaml_path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise MapFormatError(f"{yaml_path}: {exc}") from exc
    for key in ("image", "resolution", "origin"):
        if not isinstance(meta, dict) or key not in meta:
            raise MapFormatError(f"{yaml_path}: missing key '{key}'")
    image_path = (yaml_path.parent / meta["image"]).resolve()
    pixels = cv2.imread(str(image_path), cv2.IMREAD_GRAYSCALE)
    if pixels is None:
        raise MapFormatError(f"{yaml_path}: cannot read image {image_path}")
    negate = int(meta.get("negate", 0))
    occupied_thresh = float(meta.get("occupied_thresh", OCCUPIED_THRESHOLD / 100))
    free_thresh = float(meta.get("free_thresh", FREE_THRESHOLD / 100))
    p = pixels.astype(np.float64)
    occ = p / 255.0 if negate else (255.0 - p) / 255.0
    data = np.full(pixels.shape, UNKNOWN, np.int8)
    data[occ > occupied_thresh] = OCCUPIED
    data[occ < free_thresh] = FREE
    origin = meta["origin"]
    # The image's first row is the top of the map (largest y): flip to row = y.
    return OccupancyGrid(
        np.flipud(data).copy(),
        float(meta["resolution"]),
        float(origin[0]),
        float(origin[1]),
        float(origin[2]) if len(origin) > 2 else 0.0,
    )


def save_map(grid: OccupancyGrid, yaml_path: str | Path) -> Path:
    """Save as map_server YAML + PGM (254 free, 0 occupied, 205 unknown, as map_saver)."""
    yaml_path = Path(yaml_path)
    yaml_path.parent.mkdir(parents=True, exist_ok=True)
    image_path = yaml_path.with_suffix(".pgm")
    pixels = np.full(grid.data.shape, 205, np.uint8)
    pixels[grid.data == FREE] = 254
    pixels[grid.data >= OCCUPIED_THRESHOLD] = 0
    if not cv2.imwrite(str(image_path), np.flipud(pixels)):
        raise MapFormatError(f"cannot write {image_path}")
    meta = {
        "image": image_path.name,
        "resolution": float(grid.resolution),
        "origin": [float(grid.origin_x), float(grid.origin_y), float(grid.origin_yaw)],
        "negate": 0,
        "occupied_thresh": OCCUPIED_THRESHOLD / 100,
        "free_thresh": FREE_THRESHOLD / 100,
        "mode": "trinary",
    }
    yaml_path.write_text(yaml.safe_dump(meta, sort_keys=False))
    return yaml_path


def crop_window(
    grid: OccupancyGrid, origin_x: float, origin_y: float, rows: int, cols: int, fill: int = UNKNOWN
) -> np.ndarray:
    """A (rows, cols) window of ``grid`` whose lower-left corner is at (origin_x, origin_y).

    The window origin must lie on the grid's cell lattice (rolling windows snap to it).
    """
    r0 = int(math.floor((origin_y - grid.origin_y) / grid.resolution + 0.5))
    c0 = int(math.floor((origin_x - grid.origin_x) / grid.resolution + 0.5))
    out = np.full((rows, cols), fill, grid.data.dtype)
    gr, gc = grid.data.shape
    rs, re = max(r0, 0), min(r0 + rows, gr)
    cs, ce = max(c0, 0), min(c0 + cols, gc)
    if rs < re and cs < ce:
        out[rs - r0 : re - r0, cs - c0 : ce - c0] = grid.data[rs:re, cs:ce]
    return out
