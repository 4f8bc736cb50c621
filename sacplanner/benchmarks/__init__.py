"""Benchmarks behind ``sacplanner bench <name>``.

Each benchmark is a module in this package, listed in ``BENCHES`` (name -> module),
exposing ``DESCRIPTION`` (one line), ``add_arguments(parser)`` and ``run(args) -> dict``
of flat figures (numbers or strings). Heavy imports go inside ``run`` so that building
the CLI stays fast. To add one: write the module and add a line here.
"""

from __future__ import annotations

BENCHES: dict[str, str] = {
    "costmap": "sacplanner.benchmarks.costmap_bench",
    "polar": "sacplanner.benchmarks.polar_bench",
    "env": "sacplanner.benchmarks.env_bench",
    "train": "sacplanner.benchmarks.train_bench",
    "policy": "sacplanner.benchmarks.policy_bench",
    "imitation": "sacplanner.benchmarks.imitation_bench",
    "planners": "sacplanner.benchmarks.planners_bench",
    "ros2_latency": "sacplanner.benchmarks.ros2_latency",
    "latency": "sacplanner.benchmarks.latency_bench",
    "fleet": "sacplanner.benchmarks.fleet_bench",
    "failover": "sacplanner.benchmarks.failover_bench",
    "stress": "sacplanner.benchmarks.stress_bench",
}
