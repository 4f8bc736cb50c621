"""The paper's waypoint generator: the global path cut into waypoints, one selected per tick.

At every tick the generator keeps the paper's list of 8 waypoints, starting with the one
*after* the waypoint closest to the robot (starting with the closest one makes the choice
ping-pong), and selects the first on the list that is not too close to an obstacle in the
current local costmap, so an obstacle that appeared after planning (test case C2) pushes the
target beyond it. The closest-waypoint index never moves backwards for a given plan and is
searched only within ``progress_window`` ahead, so a robot that wiggles, detours or passes
near another leg of the path never drags its target back.

Spacing and look-ahead. The policy was trained on waypoints placed 1.5-3.5 m along the path
(sim.scenarios.training) and sees 4 m around the robot (common.polar: beyond it the waypoint
is "lost sight"). With 0.5 m spacing the list of 8 spans the 4 m the policy can see, so the
target can hop over up to ~2.5 m of blocked path (a 0.5 m person cutout with its inscribed
margin blocks about 0.8 m) and stay in view. The first listed waypoints are only 0.5-1.5 m
ahead, nearer than training episodes place them, and a target that near makes the robot slow
down and chase every path wiggle: candidates less than ``min_distance`` = 1.5 m ahead along the
path are skipped, so an unobstructed target sits 1.5-2.0 m ahead, at the near end of the
trained range, and moves further only past obstacles. The final waypoint (the goal) is always
eligible, however near.

"Too close to an obstacle": the waypoint's cell in the local costmap costs ``max_cost`` or
more; the default, INSCRIBED, rejects waypoints where the robot's inscribed circle would touch
an obstacle (lethal and inscribed cells) and accepts the inflated ring, which a path in a
doorway must use. Unknown cells and waypoints outside the window do not block: the robot has
not seen an obstacle there, and the global plan says the way is free.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, Field

from common.costmap import INSCRIBED, UNKNOWN, CostmapGrid
from common.messages import MAX_WAYPOINTS
from common.robot import GOAL_TOLERANCE_M


class WaypointParams(BaseModel):
    spacing: float = Field(
        0.5, gt=0, description="Distance between waypoints along the path, m (8 span the 4 m view)."
    )
    list_length: int = Field(
        MAX_WAYPOINTS, ge=1, le=MAX_WAYPOINTS, description="Waypoints kept ahead (paper: 8)."
    )
    min_distance: float = Field(
        1.5,
        ge=0,
        description="Skip waypoints closer than this along the path, m (the policy was trained on "
        "waypoints 1.5-3.5 m ahead); the goal is exempt.",
    )
    max_cost: int = Field(
        INSCRIBED,
        ge=1,
        le=UNKNOWN,
        description="A waypoint whose local-costmap cost is at least this is too close to an "
        "obstacle (INSCRIBED: rejects lethal and inscribed cells).",
    )
    progress_window: float = Field(
        4.0,
        gt=0,
        description="How far ahead of the last closest waypoint the next one is searched, m: far "
        "more than a robot moves in a tick, short enough not to jump to a later leg of the path.",
    )
    goal_tolerance: float = Field(
        GOAL_TOLERANCE_M,
        gt=0,
        description="Goal reached within this distance of the path's end, m (about the Jackal's "
        "circumscribed radius; latched until the next plan).",
    )


@dataclass
class WaypointChoice:
    target: tuple[float, float]  # the waypoint the local planner heads for
    target_index: int  # its index in the plan's waypoints
    upcoming: np.ndarray  # (K, 2) the paper's list, K <= list_length
    closest_index: int  # the waypoint closest to the robot (monotone per plan)
    goal_reached: bool
    blocked: bool  # no waypoint on the list far enough and clear: the plan is stale


def cut_waypoints(path: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Waypoints every ``spacing`` metres along the path, its end included, and their arc
    positions: ((K, 2), (K,))."""
    path = np.asarray(path, dtype=np.float64).reshape(-1, 2)
    if len(path) == 0:
        raise ValueError("empty path")
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-9])  # np.interp needs increasing arc positions
    path, seg = path[keep], seg[seg > 1e-9]
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    total = arc[-1]
    s = spacing * np.arange(int(np.ceil(total / spacing)) + 1)
    s = np.append(s[s < total - 1e-6], total)
    points = np.stack([np.interp(s, arc, path[:, 0]), np.interp(s, arc, path[:, 1])], axis=-1)
    return points, s


class WaypointGenerator:
    """Per-robot waypoint state for one global plan."""

    def __init__(self, params: WaypointParams | None = None):
        self.params = params or WaypointParams()
        self.waypoints = np.zeros((0, 2))
        self._arc = np.zeros(0)
        self._closest = 0
        self._reached = False

    def set_path(self, path: np.ndarray) -> None:
        """Cut a new plan into waypoints and start progress from its beginning."""
        self.waypoints, self._arc = cut_waypoints(path, self.params.spacing)
        self._closest = 0
        self._reached = False

    def update(self, x: float, y: float, costmap: CostmapGrid | None = None) -> WaypointChoice:
        """The waypoint list and target for a robot at (x, y), given what it sees now."""
        if len(self.waypoints) == 0:
            raise RuntimeError("no path set")
        p, wp, arc = self.params, self.waypoints, self._arc
        last = len(wp) - 1
        self._closest = closest = self._advance(x, y)
        upcoming = np.arange(closest + 1, min(closest + 1 + p.list_length, last + 1))
        if len(upcoming) == 0:
            upcoming = np.array([last])
        ahead = arc[upcoming] - self._robot_arc(x, y, closest)
        far = (ahead >= p.min_distance) | (upcoming == last)
        clear = np.ones(len(upcoming), bool)
        if costmap is not None:
            cost = costmap.cost_at(wp[upcoming, 0], wp[upcoming, 1])
            clear = (cost < p.max_cost) | (cost == UNKNOWN)
        eligible = far & clear
        # Nothing eligible: aim at the farthest listed waypoint, the likeliest to be past the
        # obstruction, and report the plan as blocked so the stage can replan.
        target = int(upcoming[np.argmax(eligible)] if eligible.any() else upcoming[-1])
        self._reached |= bool(np.hypot(x - wp[last, 0], y - wp[last, 1]) <= p.goal_tolerance)
        if self._reached:
            target = last
        return WaypointChoice(
            target=(float(wp[target, 0]), float(wp[target, 1])),
            target_index=target,
            upcoming=wp[upcoming].copy(),
            closest_index=closest,
            goal_reached=self._reached,
            blocked=not eligible.any(),
        )

    def _advance(self, x: float, y: float) -> int:
        """Closest waypoint within the progress window ahead; never behind the last one."""
        lo = self._closest
        hi = max(
            int(np.searchsorted(self._arc, self._arc[lo] + self.params.progress_window, "right")),
            lo + 1,
        )
        d2 = (self.waypoints[lo:hi, 0] - x) ** 2 + (self.waypoints[lo:hi, 1] - y) ** 2
        return lo + int(np.argmin(d2))

    def _robot_arc(self, x: float, y: float, closest: int) -> float:
        """The robot's arc position: the closest waypoint's, plus its offset along the path."""
        wp, arc = self.waypoints, self._arc
        a, b = (closest, closest + 1) if closest + 1 < len(wp) else (closest - 1, closest)
        if a < 0:
            return float(arc[closest])
        tangent = (wp[b] - wp[a]) / max(float(arc[b] - arc[a]), 1e-9)
        offset = float(np.dot(np.array([x, y]) - wp[closest], tangent))
        half = 0.5 * self.params.spacing
        return float(arc[closest]) + float(np.clip(offset, -half, half))
