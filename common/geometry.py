"""Planar geometry shared by the stages: angle wrapping and frame transforms (REP 103)."""

from __future__ import annotations

import math

import numpy as np


def wrap_angle(angle):
    """Wrap an angle (scalar or array) to (-pi, pi]."""
    wrapped = np.mod(np.asarray(angle, dtype=np.float64) + math.pi, 2.0 * math.pi) - math.pi
    wrapped = np.where(wrapped <= -math.pi, wrapped + 2.0 * math.pi, wrapped)
    return float(wrapped) if np.ndim(wrapped) == 0 else wrapped


def to_robot_frame(points_xy: np.ndarray, x: float, y: float, yaw: float) -> np.ndarray:
    """World points (N, 2) -> robot frame (x forward, y left)."""
    c, s = math.cos(yaw), math.sin(yaw)
    d = np.asarray(points_xy, dtype=np.float64) - (x, y)
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


def to_world_frame(points_xy: np.ndarray, x: float, y: float, yaw: float) -> np.ndarray:
    """Robot-frame points (N, 2) -> world frame."""
    c, s = math.cos(yaw), math.sin(yaw)
    p = np.asarray(points_xy, dtype=np.float64)
    return np.stack([x + c * p[..., 0] - s * p[..., 1], y + s * p[..., 0] + c * p[..., 1]], axis=-1)


def distance_and_bearing(
    x: float, y: float, yaw: float, tx: float, ty: float
) -> tuple[float, float]:
    """Distance to a target and its bearing relative to the yaw, wrapped to (-pi, pi]."""
    dx, dy = tx - x, ty - y
    return math.hypot(dx, dy), wrap_angle(math.atan2(dy, dx) - yaw)


def rectangle_points(length: float, width: float, spacing: float) -> np.ndarray:
    """Points filling a rectangle centred on the origin (x along length), edges included."""
    nx = max(2, int(math.ceil(length / spacing)) + 1)
    ny = max(2, int(math.ceil(width / spacing)) + 1)
    xs = np.linspace(-length / 2, length / 2, nx)
    ys = np.linspace(-width / 2, width / 2, ny)
    gx, gy = np.meshgrid(xs, ys, indexing="xy")
    return np.stack([gx.ravel(), gy.ravel()], axis=-1)
