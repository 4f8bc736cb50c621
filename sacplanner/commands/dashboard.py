"""``sacplanner dashboard``: the fleet in a web browser, live from Zenoh.

The page shows the map with every robot's pose, footprint, recent trajectory, plan and
selected waypoint; per robot its state, goal outcome, round-trip sparkline and its
watchdog and shield events; per service and worker its load and tick cost. With
``--allow-goals`` a click on the map sends the selected robot a goal (off by default: the
page has no login, so whoever reaches it could move the robots).
"""

from __future__ import annotations

import sys
import threading
from pathlib import Path

from common.grid import MapFormatError, load_map
from common.transport import open_session_retrying
from sacplanner.edge_options import add_connect_option, client_settings


def register(sub) -> None:
    p = sub.add_parser("dashboard", help="live fleet dashboard in a web browser (from Zenoh)")
    p.add_argument("--map", type=Path, help="ROS map_server YAML to draw under the robots")
    p.add_argument(
        "--listen", default="127.0.0.1:8080", metavar="HOST:PORT", help="where the page is served"
    )
    p.add_argument(
        "--allow-goals",
        action="store_true",
        help="a click on the map sends the selected robot a goal (off: the page has no login)",
    )
    add_connect_option(p)
    p.add_argument("--timeout", type=float, default=30.0, help="seconds to reach the edge")
    p.set_defaults(func=run)


def parse_listen(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"--listen {text!r}: expected HOST:PORT, e.g. 127.0.0.1:8080")
    return host.strip("[]"), int(port)


def run(args, stop: threading.Event | None = None) -> int:
    from sacplanner.commands.serve import stop_on_signals
    from sacplanner.dashboard.server import Dashboard, serve
    from sacplanner.fleet_view import FleetView

    try:
        host, port = parse_listen(args.listen)
        grid = None if args.map is None else load_map(args.map)
    except (ValueError, FileNotFoundError, MapFormatError) as err:
        print(f"sacplanner dashboard: {err}", file=sys.stderr)
        return 2
    settings = client_settings(args)
    stop = stop or threading.Event()
    try:
        with (
            stop_on_signals(stop),
            open_session_retrying(settings, timeout_s=args.timeout) as session,
            FleetView(session) as view,
        ):
            dashboard = Dashboard(view, session, grid, allow_goals=args.allow_goals)
            serve(dashboard, host, port, stop, lambda url: print(f"dashboard on {url}", flush=True))
    except TimeoutError as err:
        print(f"sacplanner dashboard: {err}", file=sys.stderr)
        return 1
    except OSError as err:  # the port is taken
        print(f"sacplanner dashboard: cannot listen on {args.listen}: {err}", file=sys.stderr)
        return 1
    return 0
