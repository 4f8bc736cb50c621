"""The "crossing" scene: a fleet that shares one room (the demo's default).

Up to four robots in the walled 12 x 8 m room, each bound for the far side, their paths
crossing one another's at different times (so they meet in passing rather than all at once
in the middle), while a pedestrian walks across the room and back. The pedestrian stops for
a robot right in front of it, as people do, so a collision is the robot's doing. Each path
is 8 to 10 m: at 0.5 m/s every robot arrives well within a minute.
"""

from __future__ import annotations

from common.grid import OccupancyGrid, empty_grid
from sim.shapes import border_walls
from sim.world import MovingObstacle, World

ROOM_M = (12.0, 8.0)
WALL_M = 0.15
Pose = tuple[float, float, float]
# (start, goal) of each robot in turn: two diagonals, then two paths that cut across them.
PATHS: tuple[tuple[Pose, Pose], ...] = (
    ((1.5, 2.0, 0.42), (10.5, 6.0, 0.42)),
    ((1.5, 6.0, -0.42), (10.5, 2.0, -0.42)),
    ((4.0, 7.2, -1.5708), (4.5, 0.8, -1.5708)),
    ((10.5, 4.0, 3.1416), (1.0, 4.2, 3.1416)),
)
PEDESTRIAN_WALK = [(8.0, 0.6), (8.0, 7.4)]  # across the room, then back (looping)
PEDESTRIAN_SPEED = 0.6  # m/s, a slow walk
PEDESTRIAN_DELAY_S = 4.0  # starts once the robots are under way
PEDESTRIAN_STOP_M = 0.9  # stops for a robot closer than this in front of it


def crossing_world(robots: int) -> tuple[World, OccupancyGrid, list[tuple[Pose, Pose]]]:
    """The true world (with the pedestrian), the known map (walls only), and the start and
    goal of each of `robots` robots (1 to 4)."""
    if not 1 <= robots <= len(PATHS):
        raise ValueError(f"the crossing scene has room for 1 to {len(PATHS)} robots, not {robots}")
    grid = empty_grid(*ROOM_M, 0.05)
    border_walls(grid, WALL_M)
    start = PEDESTRIAN_WALK[0]
    pedestrian = MovingObstacle(
        start[0],
        start[1],
        radius=0.25,
        speed=PEDESTRIAN_SPEED,
        waypoints=list(PEDESTRIAN_WALK[1:]) + [start],
        stop_distance=PEDESTRIAN_STOP_M,
        start_delay=PEDESTRIAN_DELAY_S,
        loop=True,
    )
    return World(grid.copy(), [pedestrian]), grid, list(PATHS[:robots])
