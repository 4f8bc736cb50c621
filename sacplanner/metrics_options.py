"""The options every long-running command has for its Prometheus endpoint (common.metrics)."""

from __future__ import annotations

from common.metrics import MetricsSettings


def add_metrics_options(parser, per_process: str = "") -> None:
    """--metrics-port and --metrics-addr: where this process serves Prometheus metrics."""
    parser.add_argument(
        "--metrics-port",
        type=int,
        metavar="PORT",
        help="serve Prometheus metrics at http://ADDR:PORT/metrics (SACP_METRICS__PORT; off by "
        "default: the endpoint has no access control)"
        + (f"; {per_process}" if per_process else ""),
    )
    parser.add_argument(
        "--metrics-addr",
        metavar="ADDR",
        help="address of the metrics endpoint (SACP_METRICS__ADDR; default 127.0.0.1)",
    )


def metrics_settings(args, settings: MetricsSettings) -> MetricsSettings:
    """`settings` with --metrics-port / --metrics-addr on top, where given."""
    given = {"port": args.metrics_port, "addr": args.metrics_addr}
    return settings.model_copy(update={k: v for k, v in given.items() if v is not None})
