"""Costmap update from one LiDAR scan: ray-trace clearing, marking, rolling, inflation."""

from __future__ import annotations

DESCRIPTION = "LayeredCostmap.update from a 720-beam scan (static map + obstacle + inflation)"


def add_arguments(parser) -> None:
    parser.add_argument("--calls", type=int, default=500, help="timed updates")
    parser.add_argument("--beams", type=int, default=720, help="beams per scan")


def run(args) -> dict:
    from common.costmap import CostmapParams, LayeredCostmap
    from sacplanner.benchmarks.common import summary, time_calls
    from sacplanner.benchmarks.scene import build_scene

    scene = build_scene(beams=args.beams)
    lp = scene.lidar.params
    costmap = LayeredCostmap(CostmapParams(), scene.episode.known_map)
    n = len(scene.poses)

    def update(i: int):
        k = i % n
        return costmap.update(
            scene.scans[k],
            lp.angle_min,
            lp.angle_increment,
            lp.range_min,
            lp.range_max,
            *scene.poses[k],
        )

    figures = {"beams": args.beams, "window_cells": "x".join(map(str, costmap.params.shape))}
    figures |= summary("update", time_calls(update, args.calls))
    figures |= summary("master", time_calls(lambda i: costmap.master(), args.calls))
    return figures
