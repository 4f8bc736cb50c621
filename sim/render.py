"""Pictures of the simulation for people: the world with robots and LiDAR rays,
the local costmap and the state image. Pure OpenCV, RGB uint8 arrays."""

from __future__ import annotations

import math

import cv2
import numpy as np

from common.costmap import INSCRIBED, LETHAL, UNKNOWN, CostmapGrid
from common.geometry import to_world_frame

ROBOT = (40, 90, 220)
RAY = (255, 170, 60)
WAYPOINT = (220, 30, 30)
PATH = (40, 170, 60)
PEDESTRIAN = (150, 60, 200)


class WorldCanvas:
    """Draws in world coordinates onto an image (y up), ``scale`` pixels per metre."""

    def __init__(
        self,
        occupied: np.ndarray,
        resolution: float,
        origin: tuple[float, float],
        scale: float = 60.0,
    ):
        self.resolution, self.origin, self.scale = resolution, origin, scale
        rows, cols = occupied.shape
        self.height = int(round(rows * resolution * scale))
        self.width = int(round(cols * resolution * scale))
        grey = np.where(occupied, 60, 245).astype(np.uint8)
        big = cv2.resize(
            np.flipud(grey), (self.width, self.height), interpolation=cv2.INTER_NEAREST
        )
        self.image = np.repeat(big[:, :, None], 3, axis=2).copy()

    def px(self, x, y) -> tuple[int, int]:
        return (
            int(round((x - self.origin[0]) * self.scale)),
            int(round(self.height - (y - self.origin[1]) * self.scale)),
        )

    def polyline(self, pts: np.ndarray, color, thickness: int = 2) -> None:
        if len(pts) < 2:
            return
        p = np.array([self.px(x, y) for x, y in pts], np.int32)
        cv2.polylines(self.image, [p], False, color, thickness, cv2.LINE_AA)

    def rays(
        self, x: float, y: float, yaw: float, angles: np.ndarray, ranges: np.ndarray, every: int = 4
    ) -> None:
        for a, r in zip(angles[::every], ranges[::every], strict=True):
            if not np.isfinite(r):
                continue
            ex, ey = x + r * math.cos(yaw + a), y + r * math.sin(yaw + a)
            cv2.line(self.image, self.px(x, y), self.px(ex, ey), RAY, 1, cv2.LINE_AA)
            cv2.circle(self.image, self.px(ex, ey), 2, (230, 90, 0), -1)

    def robot(
        self, x: float, y: float, yaw: float, length: float, width: float, color=ROBOT
    ) -> None:
        corners = np.array(
            [
                [length / 2, width / 2],
                [-length / 2, width / 2],
                [-length / 2, -width / 2],
                [length / 2, -width / 2],
            ]
        )
        w = to_world_frame(corners, x, y, yaw)
        cv2.fillPoly(self.image, [np.array([self.px(*c) for c in w], np.int32)], color)
        nose = to_world_frame(np.array([[length * 0.8, 0.0]]), x, y, yaw)[0]
        cv2.arrowedLine(
            self.image,
            self.px(x, y),
            self.px(*nose),
            (255, 255, 255),
            2,
            cv2.LINE_AA,
            tipLength=0.4,
        )

    def disc(self, x: float, y: float, r: float, color, filled: bool = True) -> None:
        cv2.circle(
            self.image,
            self.px(x, y),
            max(2, int(r * self.scale)),
            color,
            -1 if filled else 2,
            cv2.LINE_AA,
        )

    def marker(self, x: float, y: float, color, size: float = 0.12) -> None:
        a, b = self.px(x - size, y - size), self.px(x + size, y + size)
        cv2.rectangle(self.image, a, b, color, -1)


def costmap_image(costmap: CostmapGrid, scale: int = 4) -> np.ndarray:
    """Costmap as RGB: free white, inflation shaded, inscribed orange, lethal red, unknown blue."""
    d = costmap.data
    shade = (255 - d.astype(np.int32) * 200 // 252).clip(0, 255).astype(np.uint8)
    rgb = np.repeat(shade[:, :, None], 3, axis=2)
    rgb[d == INSCRIBED] = (255, 150, 0)
    rgb[d == LETHAL] = (200, 0, 0)
    rgb[d == UNKNOWN] = (120, 140, 200)
    rgb = np.flipud(rgb)
    return cv2.resize(
        rgb, (d.shape[1] * scale, d.shape[0] * scale), interpolation=cv2.INTER_NEAREST
    )


def state_image(image: np.ndarray, scale: int = 8) -> np.ndarray:
    """State channels as RGB: costs in red, waypoint (and arrow) in white."""
    c, h, w = image.shape
    rgb = np.zeros((h, w, 3), np.uint8)
    rgb[..., 0] = image[0]
    for ch in range(1, c):
        rgb = np.maximum(rgb, np.repeat(image[ch][:, :, None], 3, axis=2) * (ch == 1))
    if c > 2:  # orientation channel shown as a bar on the right
        bar = np.repeat(image[2][:, :1, None], 3, axis=2)
        rgb = np.concatenate([rgb, bar], axis=1)
    return cv2.resize(
        rgb, (rgb.shape[1] * scale, rgb.shape[0] * scale), interpolation=cv2.INTER_NEAREST
    )


def render_env_frame(env) -> np.ndarray:
    """World view of a PolarNavEnv: grid, robot, rays, waypoint, path, pedestrians."""
    ep = env.episode
    world = ep.world
    canvas = WorldCanvas(world.occupancy(), world.resolution, world.origin, scale=50)
    canvas.polyline(ep.path, PATH)
    traj = np.array([(t[0], t[1]) for t in env.trajectory])
    canvas.polyline(traj, ROBOT, 1)
    r = env.robot
    canvas.rays(r.x, r.y, r.yaw, env.lidar.angles, env.last_ranges)
    for ob in world.obstacles:
        canvas.disc(ob.x, ob.y, ob.radius, PEDESTRIAN)
    canvas.marker(*ep.waypoint, WAYPOINT)
    canvas.robot(r.x, r.y, r.yaw, world.footprint.length, world.footprint.width)
    return canvas.image
