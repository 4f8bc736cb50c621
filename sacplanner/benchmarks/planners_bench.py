"""Per-call latency of the local planners (DWA, SP, SAC) on an 8 m local costmap and of a
global plan across a 20 m x 20 m map at 0.05 m."""

from __future__ import annotations

DESCRIPTION = "plan() latency of DWA, SP, SAC and a 20 m x 20 m global plan"


def add_arguments(parser) -> None:
    parser.add_argument("--calls", type=int, default=50)
    parser.add_argument("--policy", default=None)


def _global_map():
    from common.grid import empty_grid
    from sim.shapes import border_walls, fill_segment

    grid = empty_grid(20.0, 20.0, 0.05)
    border_walls(grid)
    for i, x in enumerate((4.0, 8.0, 12.0, 16.0)):  # a zig-zag of walls with gaps
        y0, y1 = (0.0, 16.0) if i % 2 == 0 else (4.0, 20.0)
        fill_segment(grid, x, y0, x, y1, 0.15)
    return grid


def run(args) -> dict:
    import torch

    from common.costmap import CostmapParams, LayeredCostmap
    from sacplanner.benchmarks.common import single_thread, summary, time_calls
    from sacplanner.benchmarks.scene import build_scene
    from services.inference.planners.base import PlannerInput
    from services.inference.registry import make_planner
    from services.waypoint.global_planner import GlobalPlanner

    single_thread(torch=True)
    torch.set_num_threads(1)
    scene = build_scene()
    lp = scene.lidar.params
    costmap = LayeredCostmap(CostmapParams(), scene.episode.known_map)
    x, y, yaw = scene.poses[0]
    grid = costmap.update(
        scene.scans[0], lp.angle_min, lp.angle_increment, lp.range_min, lp.range_max, x, y, yaw
    )
    path = scene.episode.path.astype("float32")
    inp = PlannerInput(grid, x, y, yaw, 0.2, 0.0, scene.episode.waypoint, path)
    figures: dict = {}
    for name in ("dwa", "sp", "sac"):
        try:
            planner = make_planner(name, args.policy)
        except FileNotFoundError as exc:
            figures[f"{name}_error"] = str(exc)
            continue
        figures |= summary(name, time_calls(lambda i, p=planner: p.plan(inp), args.calls, 3))
    gp = GlobalPlanner(_global_map())
    figures |= summary(
        "global_plan_20m",
        time_calls(lambda i: gp.plan((1.0, 1.0), (19.0, 19.0)), max(5, args.calls // 5), 1),
    )
    return figures
