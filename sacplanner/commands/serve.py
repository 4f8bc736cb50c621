"""``sacplanner serve``: the edge services in this process until Ctrl-C or SIGTERM.

With no options: one pipeline worker process per core (services.supervisor), sharing the
robots, behind a Zenoh router listening on tcp/127.0.0.1:7447, multicast scouting off, the
SAC policy as the default planner. `--only NAME` runs the named stages as separate
services instead (all three: `--only costmap --only waypoint --only inference`). Options
override the `SACP_*` variables (see services.edge.EdgeSettings), which override the
defaults.
"""

from __future__ import annotations

import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import zenoh

from common.config import ZenohSettings
from common.grid import MapFormatError
from sacplanner.metrics_options import add_metrics_options, metrics_settings
from services.edge import SERVICE_NAMES, EdgeSettings, run_edge
from services.inference.registry import PLANNER_NAMES
from services.supervisor import WorkerStartError, default_workers, serve_workers


def register(sub) -> None:
    p = sub.add_parser("serve", help="run the edge: pipeline workers, or the separate services")
    p.add_argument(
        "--only",
        action="append",
        choices=SERVICE_NAMES,
        help="run this stage as a separate service (repeatable) instead of pipeline workers",
    )
    p.add_argument("--map", type=Path, help="static map, ROS map_server YAML (SACP_MAP_PATH)")
    p.add_argument(
        "--planner", choices=PLANNER_NAMES, help="default local planner (SACP_PLANNER; sac)"
    )
    p.add_argument("--policy", type=Path, help="SAC policy checkpoint (SACP_POLICY_PATH)")
    p.add_argument(
        "--listen", action="append", metavar="EP", help="Zenoh endpoint to listen on (repeatable)"
    )
    p.add_argument(
        "--connect", action="append", metavar="EP", help="Zenoh endpoint to connect to (repeatable)"
    )
    p.add_argument("--mode", choices=["peer", "client"], help="Zenoh mode (default peer)")
    p.add_argument("--instance", help="instance name in liveliness and health keys")
    p.add_argument(
        "--workers",
        type=int,
        metavar="N",
        help="pipeline worker processes (default: one per core): each serves its share of "
        "the robots, a robot's whole pipeline in one process (services.worker)",
    )
    p.add_argument(
        "--replicas-per-robot",
        type=int,
        default=1,
        metavar="K",
        help="with --workers: each robot served by its K highest workers (default 1)",
    )
    add_metrics_options(p, "each worker serves on PORT + its index (0..N-1)")
    p.set_defaults(func=run)


def edge_settings(args) -> EdgeSettings:
    """Settings from the environment, with the options that were given on top."""
    zenoh_given = {"mode": args.mode, "listen": args.listen, "connect": args.connect}
    given = {
        "map_path": args.map,
        "planner": args.planner,
        "policy_path": str(args.policy) if args.policy else None,
        "instance": args.instance,
    }
    settings = EdgeSettings(
        zenoh=ZenohSettings(**_present(zenoh_given)),
        **_present(given),
    )
    return settings.model_copy(update={"metrics": metrics_settings(args, settings.metrics)})


def _present(options: dict) -> dict:
    return {name: value for name, value in options.items() if value is not None}


@contextmanager
def stop_on_signals(stop: threading.Event) -> Iterator[None]:
    """SIGINT and SIGTERM set `stop` (so the process shuts down cleanly) while inside."""
    handled = (signal.SIGINT, signal.SIGTERM)
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in handled}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def run(args) -> int:
    stop = threading.Event()
    try:
        settings = edge_settings(args)
        if args.workers is not None and args.only:
            raise ValueError("--workers runs whole pipelines; it does not combine with --only")
        with stop_on_signals(stop):
            if args.only:
                run_edge(settings, args.only, stop, freeze_heap=True)
            else:
                workers = args.workers if args.workers is not None else default_workers()
                serve_workers(settings, workers, args.replicas_per_robot, stop, freeze_heap=True)
    except (FileNotFoundError, MapFormatError, ValueError) as err:
        print(f"sacplanner serve: {err}", file=sys.stderr)
        return 2
    except WorkerStartError as err:
        print(f"sacplanner serve: {err}", file=sys.stderr)
        return 1
    except zenoh.ZError as err:  # e.g. the listen port is taken by another edge
        print(f"sacplanner serve: cannot open the Zenoh session: {err}", file=sys.stderr)
        return 1
    except OSError as err:  # the metrics port is taken
        print(f"sacplanner serve: cannot serve metrics: {err}", file=sys.stderr)
        return 1
    return 0
