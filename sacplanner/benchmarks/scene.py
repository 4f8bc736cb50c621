"""The scene the costmap and polar benchmarks run on: a training episode and poses along
its global path, so the rolling window moves between calls as it does when driving."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.robot import LidarParams
from sim.lidar import Lidar
from sim.scenarios.training import Episode, TrainingScenarioGenerator


@dataclass
class Scene:
    episode: Episode
    lidar: Lidar
    poses: list[tuple[float, float, float]]
    scans: list[np.ndarray]


def build_scene(beams: int = 720, family: str = "doorway", seed: int = 0, n_poses: int = 50):
    ep = TrainingScenarioGenerator().sample("train", seed, 0, family)
    lidar = Lidar(LidarParams(beams=beams))
    path = ep.path.astype(np.float64)
    idx = np.linspace(0, len(path) - 2, n_poses).astype(int)
    poses = []
    for i in idx:
        (x0, y0), (x1, y1) = path[i], path[i + 1]
        poses.append((float(x0), float(y0), math.atan2(y1 - y0, x1 - x0)))
    occ = ep.world.occupancy()
    scans = [lidar.cast(occ, ep.world.resolution, ep.world.origin, *pose) for pose in poses]
    return Scene(ep, lidar, poses, scans)
