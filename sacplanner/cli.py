"""The one CLI: ``sacplanner <command> ...``.

Each sub-command lives in ``sacplanner/commands/<name>.py`` and exposes
``register(subparsers)``, adding its parser with ``set_defaults(func=...)``; the
function takes the parsed arguments and returns an exit code.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

COMMAND_MODULES = (
    "render",
    "train",
    "evaluate",
    "average",
    "bench",
    "scenarios",
    "barn",
    "serve",
    "router",
    "goal",
    "health",
    "agent",
    "demo",
    "link",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="sacplanner", description="SACPlanner Edge: cloud-offloaded local planning."
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(f"sacplanner.commands.{name}")
        except ModuleNotFoundError as exc:  # a command whose module is not there yet
            if exc.name != f"sacplanner.commands.{name}":
                raise
            continue
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
