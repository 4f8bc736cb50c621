"""The RL state build: costmap + pose + waypoint -> the polar image (and its variants)."""

from __future__ import annotations

DESCRIPTION = "StateBuilder.build: polar state (and the Cartesian variants) from a costmap"


def add_arguments(parser) -> None:
    parser.add_argument("--calls", type=int, default=2000, help="timed builds per kind")


def run(args) -> dict:
    from common.costmap import CostmapParams, LayeredCostmap
    from common.polar import StateBuilder, StateParams
    from sacplanner.benchmarks.common import summary, time_calls
    from sacplanner.benchmarks.scene import build_scene
    from training.presets import preset

    scene = build_scene()
    lp = scene.lidar.params
    costmap = LayeredCostmap(CostmapParams(), scene.episode.known_map)
    grids = [
        costmap.update(scan, lp.angle_min, lp.angle_increment, lp.range_min, lp.range_max, *pose)
        for scan, pose in zip(scene.scans, scene.poses, strict=True)
    ]
    wx, wy = scene.episode.waypoint
    n = len(grids)
    figures: dict = {}
    for kind in ("polar", "cart_rotated", "cart_arrow", "cart_channel"):
        builder = StateBuilder(StateParams(kind=kind))

        def build(i: int, builder=builder):
            return builder.build(grids[i % n], *scene.poses[i % n], wx, wy)

        prefix = "build" if kind == "polar" else kind
        figures |= summary(prefix, time_calls(build, args.calls))
        if kind == "polar":
            figures["polar_shape"] = "x".join(map(str, builder.shape))
    # The shipped policy's state (edge-cpu preset): finer angles, costs at a gamma.
    shipped = StateBuilder(preset("edge-cpu").env.state)
    figures |= summary(
        "shipped_polar",
        time_calls(lambda i: shipped.build(grids[i % n], *scene.poses[i % n], wx, wy), args.calls),
    )
    figures["shipped_polar_shape"] = "x".join(map(str, shipped.shape))
    return figures
