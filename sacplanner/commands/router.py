"""``sacplanner router``: a Zenoh router in this process (no zenohd needed) until stopped.

Zenoh's own log (a refused certificate or login, a link that drops) goes to stderr at the
level of RUST_LOG, warnings by default.
"""

from __future__ import annotations

import threading

import zenoh

from common.config import ZenohSettings
from common.metrics import MetricsSettings, metrics_endpoint
from common.transport import run_router
from sacplanner.commands.serve import stop_on_signals
from sacplanner.metrics_options import add_metrics_options, metrics_settings


def register(sub) -> None:
    p = sub.add_parser("router", help="run a Zenoh router that robots and services connect to")
    p.add_argument(
        "--listen",
        action="append",
        metavar="EP",
        help="endpoint to listen on (repeatable; default SACP_ZENOH__LISTEN or tcp/127.0.0.1:7447)",
    )
    add_metrics_options(p, "the router's process figures (CPU, memory, open files)")
    p.set_defaults(func=run)


def run(args) -> int:
    zenoh.init_log_from_env_or("warn")
    settings = ZenohSettings(listen=args.listen) if args.listen else ZenohSettings()
    stop = threading.Event()
    with stop_on_signals(stop), metrics_endpoint(metrics_settings(args, MetricsSettings())):
        run_router(settings, stop)
    return 0
