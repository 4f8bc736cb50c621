"""The BARN Challenge worlds (Benchmark for Autonomous Robot Navigation) as occupancy grids.

The worlds live outside the repository, in ``shared/barn/cylinders.json`` beside it (see
its README): per world index, the centres of its static cylinders (radius 0.075 m), on a
0.15 m lattice that walls the field on both sides and behind the start. The robot starts
at (-2.25, 3.0) facing +y and drives through the field to (-2.25, 13.0), beyond it.

Each world becomes a map at the project's costmap resolution (0.05 m) that covers every
cylinder, the start and the goal with ``MARGIN`` of free floor around them; each cylinder
is stamped as a disc: every cell the disc overlaps, so that no gap opens in the map where
the cylinders close one. The centres lie on cell centres (0.075 + 0.15 k m is an odd
multiple of 0.025 m), so a cylinder is a 3 x 3-cell block and neighbouring cylinders
touch, as they do in BARN. Every obstacle is in the known map: a contact with it is a collision
that ends the run (``sim.runner.ClosedLoop``'s rule for the map), and so is leaving it.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np

from common.grid import OccupancyGrid, empty_grid, save_map
from common.gridpath import path_length
from services.waypoint.global_planner import GlobalPlanner, GlobalPlannerParams
from sim.scenarios.unix_maze import Pose, Scenario
from sim.shapes import fill_discs_overlapped
from sim.world import World

# shared/ lies beside the repository's root, not in it.
DEFAULT_CYLINDERS = Path(__file__).resolve().parents[2].parent / "shared/barn/cylinders.json"
RESOLUTION = 0.05  # m, the costmap's: its static layer reads the map cell for cell
MARGIN = 1.5  # m of free floor around the field, the start and the goal
TIME_LIMIT_S = 100.0  # BARN's rule: a run not at its goal after 100 s fails


class BarnFileMissing(FileNotFoundError):
    """The cylinders file is not where it was looked for."""


@dataclass(frozen=True)
class BarnWorld:
    index: int
    cylinders: np.ndarray  # (N, 2) centres, world frame, m
    radius: float
    start: Pose
    goal: Pose

    def grid(self, resolution: float = RESOLUTION) -> OccupancyGrid:
        """The world's occupancy grid: free floor with every cylinder stamped as a disc."""
        xs = [*self.cylinders[:, 0], self.start[0], self.goal[0]]
        ys = [*self.cylinders[:, 1], self.start[1], self.goal[1]]
        pad = MARGIN + self.radius
        # The origin on the resolution's lattice keeps cylinder centres on cell centres.
        x0 = math.floor((min(xs) - pad) / resolution) * resolution
        y0 = math.floor((min(ys) - pad) / resolution) * resolution
        x1 = math.ceil((max(xs) + pad) / resolution) * resolution
        y1 = math.ceil((max(ys) + pad) / resolution) * resolution
        grid = empty_grid(x1 - x0, y1 - y0, resolution, origin=(x0, y0))
        fill_discs_overlapped(grid, self.cylinders, self.radius)
        return grid

    def scenario(self, resolution: float = RESOLUTION) -> Scenario:
        """The world as a closed-loop scenario: the true world is the known map."""
        known = self.grid(resolution)
        return Scenario(
            name=f"barn_{self.index}",
            map=known,
            world_factory=partial(_static_world, known),
            start=self.start,
            goal=self.goal,
            description=f"BARN world {self.index}: through a field of "
            f"{len(self.cylinders)} cylinders from {self.start[:2]} to {self.goal[:2]}.",
        )

    def save_map(self, directory: str | Path, resolution: float = RESOLUTION) -> Path:
        """Write map_server files ``barn_world_N.yaml`` + ``.pgm``; returns the YAML path."""
        return save_map(self.grid(resolution), Path(directory) / f"barn_world_{self.index}.yaml")


def _static_world(grid: OccupancyGrid) -> World:
    return World(grid.copy())


class BarnWorlds:
    """The worlds of a cylinders file, by index."""

    def __init__(self, path: str | Path | None = None):
        self.path = Path(path) if path is not None else DEFAULT_CYLINDERS
        if not self.path.is_file():
            raise BarnFileMissing(
                f"BARN cylinders file not found: {self.path} (the BARN worlds as cylinder "
                "centres, see shared/barn/README.md beside the repository; pass its path)"
            )
        data = json.loads(self.path.read_text())
        self.radius = float(data["radius_m"])
        sx, sy, syaw = (float(v) for v in data["start"])
        gx, gy = (float(v) for v in data["goal"][:2])
        self.start: Pose = (sx, sy, syaw)
        self.goal: Pose = (gx, gy, math.atan2(gy - sy, gx - sx))  # facing on: BARN sets none
        self._cylinders = {
            int(k): np.asarray(v, dtype=np.float64).reshape(-1, 2)
            for k, v in data["worlds"].items()
        }

    @property
    def indices(self) -> list[int]:
        return sorted(self._cylinders)

    def __len__(self) -> int:
        return len(self._cylinders)

    def __getitem__(self, index: int) -> BarnWorld:
        if index not in self._cylinders:
            raise KeyError(
                f"BARN world {index} is not in {self.path} "
                f"(it holds {min(self._cylinders)}-{max(self._cylinders)})"
            )
        return BarnWorld(index, self._cylinders[index], self.radius, self.start, self.goal)


def optimal_path_length(world: BarnWorld, grid: OccupancyGrid | None = None) -> float:
    """Length of the global plan from start to goal on the world's map, m: the deployed
    waypoint stage's planner (NavFn-style, smoothed), the path the robot is sent along."""
    grid = grid if grid is not None else world.grid()
    plan = GlobalPlanner(grid, GlobalPlannerParams()).plan(world.start[:2], world.goal[:2])
    if not plan.ok:
        raise ValueError(f"BARN world {world.index}: no global plan ({plan.status})")
    return path_length(plan.points)


def barn_score(success: bool, time_s: float, t_opt: float) -> float:
    """BARN's score of one run: ``success * t_opt / clip(t, 2 t_opt, 8 t_opt)``."""
    if not success:
        return 0.0
    return t_opt / min(max(time_s, 2.0 * t_opt), 8.0 * t_opt)
