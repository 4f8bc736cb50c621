"""The 2D world: a static occupancy grid, moving obstacles, and robots that see each other."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from common.geometry import to_robot_frame, to_world_frame
from common.grid import OccupancyGrid
from common.robot import Footprint


@dataclass
class MovingObstacle:
    """A disc (a pedestrian, a cart) that walks along waypoints at a constant speed.

    ``stop_distance``: the obstacle halts when a robot is closer than this in front
    of it (a pedestrian who stops in front of the robot, case C3).
    """

    x: float
    y: float
    radius: float = 0.25
    speed: float = 0.5
    waypoints: list[tuple[float, float]] = field(default_factory=list)
    stop_distance: float | None = None
    start_delay: float = 0.0
    loop: bool = False
    name: str = "pedestrian"
    _target: int = 0
    _elapsed: float = 0.0

    def _heading_to_target(self, robots: list[tuple[float, float]]):
        """(tx, ty, dist) of the waypoint it walks to now, or None while it stands: before
        its start, after its last waypoint, or held by a robot in front of it."""
        if self._elapsed < self.start_delay or self._target >= len(self.waypoints):
            return None
        tx, ty = self.waypoints[self._target]
        dist = math.hypot(tx - self.x, ty - self.y)
        if self.stop_distance is not None and dist > 1e-9:
            for rx, ry in robots:
                ahead = ((rx - self.x) * (tx - self.x) + (ry - self.y) * (ty - self.y)) / dist
                if ahead > 0 and math.hypot(rx - self.x, ry - self.y) < self.stop_distance:
                    return None
        return tx, ty, dist

    def velocity(self, robots: list[tuple[float, float]]) -> tuple[float, float]:
        """Its velocity now (m/s), as the next step would move it."""
        heading = self._heading_to_target(robots)
        if heading is None or heading[2] <= 1e-9:
            return 0.0, 0.0
        tx, ty, dist = heading
        return self.speed * (tx - self.x) / dist, self.speed * (ty - self.y) / dist

    def step(self, dt: float, robots: list[tuple[float, float]]) -> None:
        self._elapsed += dt
        heading = self._heading_to_target(robots)
        if heading is None:
            return
        tx, ty, dist = heading
        move = self.speed * dt
        if move >= dist:
            self.x, self.y = tx, ty
            self._target += 1
            if self.loop and self._target >= len(self.waypoints):
                self._target = 0
        else:
            self.x += (tx - self.x) / dist * move
            self.y += (ty - self.y) / dist * move


@dataclass(frozen=True)
class Contact:
    """What a footprint at (x, y, yaw) touches: a moving obstacle (which one), the static
    grid (or the outside of the map), or another robot's body."""

    kind: Literal["obstacle", "static", "robot"]
    x: float
    y: float
    yaw: float
    obstacle: MovingObstacle | None = None


class World:
    """Static grid + moving obstacles + robot bodies; answers occupancy and collisions."""

    def __init__(
        self,
        grid: OccupancyGrid,
        obstacles: list[MovingObstacle] | None = None,
        footprint: Footprint | None = None,
    ):
        self.grid = grid
        self.static = grid.occupied()
        self.obstacles = obstacles or []
        self.footprint = footprint or Footprint()
        self._fp_points = self.footprint.points(0.5 * grid.resolution)
        # margin -> (points, half diagonal) of the footprint grown by it
        self._grown: dict[float, tuple[np.ndarray, float]] = {
            0.0: (self._fp_points, self.footprint.circumscribed_radius)
        }
        self.robots: dict[str, tuple[float, float, float]] = {}
        self.time = 0.0

    @property
    def resolution(self) -> float:
        return self.grid.resolution

    @property
    def origin(self) -> tuple[float, float]:
        return (self.grid.origin_x, self.grid.origin_y)

    def step(self, dt: float) -> None:
        positions = [(x, y) for x, y, _ in self.robots.values()]
        for ob in self.obstacles:
            ob.step(dt, positions)
        self.time += dt

    def occupancy(self, exclude_robot: str | None = None) -> np.ndarray:
        """Boolean grid of everything solid now: walls, moving obstacles, other robots."""
        occ = self.static.copy()
        for ob in self.obstacles:
            self._stamp_disc(occ, ob.x, ob.y, ob.radius)
        for rid, (x, y, yaw) in self.robots.items():
            if rid != exclude_robot:
                self._stamp_points(occ, to_world_frame(self._fp_points, x, y, yaw))
        return occ

    def _stamp_disc(self, occ: np.ndarray, x: float, y: float, r: float) -> None:
        res = self.resolution
        ox, oy = self.origin
        c0, c1 = int((x - r - ox) / res), int(math.ceil((x + r - ox) / res))
        r0, r1 = int((y - r - oy) / res), int(math.ceil((y + r - oy) / res))
        rows, cols = occ.shape
        c0, c1, r0, r1 = max(c0, 0), min(c1, cols), max(r0, 0), min(r1, rows)
        if c0 >= c1 or r0 >= r1:
            return
        cx = ox + (np.arange(c0, c1) + 0.5) * res
        cy = oy + (np.arange(r0, r1) + 0.5) * res
        inside = (cx[None, :] - x) ** 2 + (cy[:, None] - y) ** 2 <= r * r
        occ[r0:r1, c0:c1] |= inside

    def _stamp_points(self, occ: np.ndarray, pts: np.ndarray) -> None:
        row, col = self.grid.world_to_cell(pts[:, 0], pts[:, 1])
        ok = self.grid.in_bounds(row, col)
        occ[row[ok], col[ok]] = True

    def collides(
        self,
        x: float,
        y: float,
        yaw: float,
        occupied: np.ndarray | None = None,
        margin: float = 0.0,
        discs: bool = True,
    ) -> bool:
        """Does the footprint at this pose, grown by ``margin`` on every side, overlap
        anything solid (or leave the map)? ``discs`` False: the grid only, not the moving
        obstacles where they stand now (for a pose some time ahead)."""
        occ = self.static if occupied is None else occupied
        fp_points, fp_r = self._grown_footprint(margin)
        pts = to_world_frame(fp_points, x, y, yaw)
        row, col = self.grid.world_to_cell(pts[:, 0], pts[:, 1])
        ok = self.grid.in_bounds(row, col)
        if not ok.all():
            return True
        if occ[row, col].any():
            return True
        if not discs:
            return False
        # Discs are checked exactly: rasterising them to cells is coarser than contact.
        return any(
            math.hypot(ob.x - x, ob.y - y) < ob.radius + fp_r and self._disc_hits(ob, pts)
            for ob in self.obstacles
        )

    def contact(
        self, x: float, y: float, yaw: float, margin: float = 0.0, robot_id: str | None = None
    ) -> Contact | None:
        """What the footprint at this pose, grown by ``margin``, touches first: a moving
        obstacle (exactly, as a disc), then the static grid or the map's edge, then a robot
        of ``self.robots`` other than ``robot_id``; None when nothing."""
        fp_points, fp_r = self._grown_footprint(margin)
        pts = to_world_frame(fp_points, x, y, yaw)
        for ob in self.obstacles:
            if math.hypot(ob.x - x, ob.y - y) < ob.radius + fp_r and self._disc_hits(ob, pts):
                return Contact("obstacle", x, y, yaw, ob)
        row, col = self.grid.world_to_cell(pts[:, 0], pts[:, 1])
        if not self.grid.in_bounds(row, col).all() or self.static[row, col].any():
            return Contact("static", x, y, yaw)
        for rid, (ox, oy, oyaw) in self.robots.items():
            if rid != robot_id and self._bodies_overlap(pts, (x, y, yaw), (ox, oy, oyaw), margin):
                return Contact("robot", x, y, yaw)
        return None

    def _bodies_overlap(self, pts: np.ndarray, pose, other, margin: float) -> bool:
        """Do the footprint points `pts` (grown by `margin`, at `pose`) and the footprint at
        `other` overlap? Each body's points are tested inside the other's rectangle."""
        fp = self.footprint
        reach = fp.circumscribed_radius + self._grown_footprint(margin)[1]
        if math.hypot(other[0] - pose[0], other[1] - pose[1]) > reach:
            return False
        grown = fp.grown(margin)
        theirs = to_world_frame(self._fp_points, *other)
        return _inside(pts, other, fp.length, fp.width) or _inside(
            theirs, pose, grown.length, grown.width
        )

    def _grown_footprint(self, margin: float) -> tuple[np.ndarray, float]:
        if margin not in self._grown:
            grown = self.footprint.grown(margin)
            points = grown.points(0.5 * self.resolution)
            self._grown[margin] = (points, grown.circumscribed_radius)
        return self._grown[margin]

    @staticmethod
    def _disc_hits(ob: MovingObstacle, pts: np.ndarray) -> bool:
        return bool((((pts[:, 0] - ob.x) ** 2 + (pts[:, 1] - ob.y) ** 2) <= ob.radius**2).any())

    def nearest_front_obstacle(
        self,
        x: float,
        y: float,
        yaw: float,
        occupied: np.ndarray,
        max_range: float = 8.0,
        half_angle: float = math.pi / 4,
    ) -> float:
        """Nearest solid cell within +-half_angle of the yaw, m (the paper's front distance)."""
        rows, cols = np.nonzero(occupied)
        if rows.size == 0:
            return math.inf
        wx, wy = self.grid.cell_to_world(rows, cols)
        dx, dy = wx - x, wy - y
        d = np.hypot(dx, dy)
        ang = np.abs(np.angle(np.exp(1j * (np.arctan2(dy, dx) - yaw))))
        sel = (ang <= half_angle) & (d <= max_range)
        return float(d[sel].min()) if sel.any() else math.inf


def _inside(points: np.ndarray, pose, length: float, width: float) -> bool:
    """Is any world point inside the rectangle of `length` x `width` centred at `pose`?"""
    local = to_robot_frame(points, *pose)
    return bool(((np.abs(local[:, 0]) <= length / 2) & (np.abs(local[:, 1]) <= width / 2)).any())
