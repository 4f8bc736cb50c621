"""Local costmaps for planner tests: lethal boxes on an empty window, inflated as the
costmap stage inflates them."""

from __future__ import annotations

import numpy as np

from common.costmap import CostmapGrid, CostmapParams, inflate


def boxes_costmap(boxes=(), size: int = 160, resolution: float = 0.05) -> CostmapGrid:
    """A ``size`` x ``size`` window at origin (0, 0); boxes are (x0, x1, y0, y1) in metres."""
    centres = (np.arange(size) + 0.5) * resolution
    gx, gy = np.meshgrid(centres, centres)
    lethal = np.zeros((size, size), bool)
    for x0, x1, y0, y1 in boxes:
        lethal |= (gx >= x0) & (gx <= x1) & (gy >= y0) & (gy <= y1)
    return CostmapGrid(inflate(lethal, CostmapParams()), resolution, 0.0, 0.0)
