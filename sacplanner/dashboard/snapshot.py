"""What the dashboard page is sent: the map once, then the fleet's state a few times a second,
as JSON-ready dicts built from the fleet view (sacplanner.fleet_view)."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from common.grid import OccupancyGrid
from sacplanner.fleet_view import RobotView

MAP_CELLS_PER_SIDE = 400  # the page's map is pooled down to at most this many cells a side
TRAIL_SENT = 150  # trail points sent per robot (thinned evenly)
ROUND_TRIPS_SENT = 60


def map_payload(grid: OccupancyGrid | None) -> dict[str, Any] | None:
    """The occupied cells of `grid`, pooled (a coarse cell is occupied if any of its cells
    is) to at most MAP_CELLS_PER_SIDE a side: rows bottom-up (row index = y), 1 occupied."""
    if grid is None:
        return None
    occupied = grid.occupied()
    k = max(1, int(np.ceil(max(occupied.shape) / MAP_CELLS_PER_SIDE)))
    rows, cols = -(-occupied.shape[0] // k), -(-occupied.shape[1] // k)
    padded = np.zeros((rows * k, cols * k), bool)
    padded[: occupied.shape[0], : occupied.shape[1]] = occupied
    pooled = padded.reshape(rows, k, cols, k).any(axis=(1, 3))
    cell = grid.resolution * k
    return {
        "x0": grid.origin_x + cell / 2,
        "y0": grid.origin_y + cell / 2,
        "cell": cell,
        "extent": list(grid.extent),
        "occupied": pooled.astype(np.uint8).tolist(),
    }


def robot_payload(view: RobotView, now_mono: float) -> dict[str, Any]:
    s = view.status
    return {
        "id": view.robot_id,
        "seen_s": round(now_mono - view.seen, 2),
        "pose": None if view.pose is None else [round(v, 3) for v in view.pose],
        "trail": _thin(list(view.trail), TRAIL_SENT),
        "goal": view.goal,
        "plan": view.plan,
        "waypoints": view.waypoints,
        "waypoint": view.waypoint,
        "status": None if s is None else s.model_dump(mode="json"),
        "round_trips_ms": [
            [round(t, 2), round(1000 * rt, 1)]
            for t, rt in list(view.round_trips)[-ROUND_TRIPS_SENT:]
        ],
        "events": [[round(t, 2), what] for t, what in view.events],
    }


def service_payload(key: str, health: dict[str, Any]) -> dict[str, Any]:
    admission = health.get("admission") or {}
    return {
        "key": key,
        "serving": health.get("serving") is True,
        "robots": len(health.get("robots", [])),
        "owned": len(health["owned"]) if "owned" in health else None,
        "admitted": admission.get("admitted"),
        "capacity": admission.get("capacity"),
        "cost_ms": admission.get("cost_ms"),
        "processed": health.get("processed", 0),
        "rejected": sum((health.get("rejected") or {}).values()),
        "refused": health.get("refused", 0),
        "dropped": health.get("dropped_stale", 0) + health.get("dropped_late", 0),
    }


def fleet_payload(
    robots: dict[str, RobotView], services: dict[str, dict[str, Any]], rejected: int
) -> dict[str, Any]:
    now = time.monotonic()
    return {
        "time": time.time(),
        "robots": [robot_payload(v, now) for _, v in sorted(robots.items())],
        "services": [service_payload(k, h) for k, h in sorted(services.items())],
        "rejected": rejected,
    }


def _thin(points: list, most: int) -> list:
    if len(points) <= most:
        return [[round(x, 3), round(y, 3)] for x, y in points]
    step = len(points) / most
    picked = [points[int(i * step)] for i in range(most - 1)] + [points[-1]]
    return [[round(x, 3), round(y, 3)] for x, y in picked]
