"""The paper's reward: distance and bearing progress (doubled when negative),
-R_max on collision, +R_max at the waypoint, minus G(s'), a truncated Gaussian
kernel at the robot times the occupancy grid."""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from pydantic import BaseModel, Field

from common.costmap import LETHAL, UNKNOWN, CostmapGrid


class RewardParams(BaseModel):
    r_max: float = Field(20.0, gt=0, description="Reward at the waypoint / penalty on collision.")
    goal_tolerance: float = Field(
        0.2,
        gt=0,
        description="Distance to the episode's target that counts as d_new = 0, m: "
        "tighter than the deployed goal tolerance (common.robot.GOAL_TOLERANCE_M), so a "
        "policy trained to it stops inside the deployed one.",
    )
    negative_progress_factor: float = Field(2.0, description="Multiplier of negative progress.")
    kernel_sigma: float = Field(0.25, gt=0, description="Gaussian kernel sigma, m.")
    kernel_half_width: float = Field(0.5, gt=0, description="Kernel truncated to this square, m.")
    kernel_weight: float = Field(0.5, ge=0, description="Scale of G(s').")


def progress(old: float, new: float, factor: float) -> float:
    """old - new, multiplied by ``factor`` when negative (moving away costs double)."""
    gain = old - new
    return gain if gain >= 0 else factor * gain


@lru_cache(maxsize=8)
def gaussian_kernel(sigma: float, half_width: float, resolution: float) -> np.ndarray:
    """Truncated Gaussian over a square of cells, normalised to sum 1."""
    n = int(round(half_width / resolution))
    d = (np.arange(-n, n + 1)) * resolution
    k = np.exp(-(d[:, None] ** 2 + d[None, :] ** 2) / (2 * sigma * sigma))
    return k / k.sum()


def obstacle_proximity(costmap: CostmapGrid, x: float, y: float, params: RewardParams) -> float:
    """G(s'): the kernel centred at the robot times the occupancy (cost / 254, unknown = 1)."""
    k = gaussian_kernel(params.kernel_sigma, params.kernel_half_width, costmap.resolution)
    n = k.shape[0] // 2
    row, col = costmap.world_to_cell(x, y)
    row, col = int(row), int(col)
    rows, cols = costmap.data.shape
    r0, c0 = max(row - n, 0), max(col - n, 0)
    r1, c1 = min(row + n + 1, rows), min(col + n + 1, cols)
    if r0 >= r1 or c0 >= c1:  # the robot outside its own window: nothing to weigh
        return 0.0
    patch = costmap.data[r0:r1, c0:c1].astype(np.float64)
    kern = k[r0 - (row - n) : r1 - (row - n), c0 - (col - n) : c1 - (col - n)]
    occ = np.where(patch == UNKNOWN, 1.0, np.minimum(patch, LETHAL) / LETHAL)
    return params.kernel_weight * float((kern * occ).sum())


def reward(
    d_old: float,
    b_old: float,
    d_new: float,
    b_new: float,
    collided: bool,
    reached: bool,
    proximity: float,
    params: RewardParams,
) -> float:
    f = params.negative_progress_factor
    r = progress(d_old, d_new, f) + progress(abs(b_old), abs(b_new), f)
    if collided:
        r -= params.r_max
    if reached:
        r += params.r_max
    return r - proximity


def timeout_steps(
    path_length: float, v_max: float, dt: float, factor: float = 3.0, slack: int = 30
) -> int:
    """Episode cap from the start-to-waypoint path length: ``factor`` x the time at top speed."""
    return int(math.ceil(factor * path_length / (v_max * dt))) + slack
