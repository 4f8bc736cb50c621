"""The one CLI: ``sacplanner <command> ...``.

Each sub-command lives in ``sacplanner/commands/<name>.py`` and exposes
``register(subparsers)``, adding its parser with ``set_defaults(func=...)``; the
function takes the parsed arguments and returns an exit code.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys

from common.logs import FORMAT_VARIABLE, LOG_FORMATS, setup_logging
from sacplanner.extras import install_hint, missing_extra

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
    "top",
    "dashboard",
)
# A module whose command has another name (for the stand-in of a missing extra).
COMMAND_NAMES = {"evaluate": "eval"}


class _CommandUnavailable(Exception):
    """A command module that cannot be imported or registered for want of an extra."""

    def __init__(self, module: str, exc: ModuleNotFoundError) -> None:
        super().__init__(module)
        self.module, self.exc = module, exc


def build_parser() -> argparse.ArgumentParser:
    # A command that fails to register for want of an extra (the thin agent install) may
    # have added half its parser: build again with a stand-in for it instead.
    unavailable: dict[str, ModuleNotFoundError] = {}
    while True:
        try:
            return _build_parser(unavailable)
        except _CommandUnavailable as missing:
            unavailable[missing.module] = missing.exc


def _build_parser(unavailable: dict[str, ModuleNotFoundError]) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="sacplanner", description="SACPlanner Edge: cloud-offloaded local planning."
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    parser.add_argument(
        "--log-format",
        choices=LOG_FORMATS,
        default=os.environ.get(FORMAT_VARIABLE) or "text",
        help="text lines, or one JSON object a line (SACP_LOG_FORMAT; default text)",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMAND_MODULES:
        if name in unavailable:
            _register_missing(sub, COMMAND_NAMES.get(name, name), unavailable[name])
            continue
        try:
            module = importlib.import_module(f"sacplanner.commands.{name}")
            module.register(sub)
        except ModuleNotFoundError as exc:
            if missing_extra(exc) is not None:
                raise _CommandUnavailable(name, exc) from exc
            if exc.name != f"sacplanner.commands.{name}":
                raise
            continue  # a command whose module is not there yet
    return parser


def _register_missing(sub: argparse._SubParsersAction, command: str, exc: ModuleNotFoundError):
    """A stand-in for a command whose extra is not installed: any arguments, exit 2, the hint."""
    hint = install_hint(f"`sacplanner {command}`", exc)
    parser = sub.add_parser(
        command, help=f"(needs the `{missing_extra(exc)}` extra)", add_help=False
    )

    def refuse(_args: argparse.Namespace) -> int:
        print(f"error: {hint}", file=sys.stderr)
        return 2

    parser.set_defaults(func=refuse, takes_any_arguments=True)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args, unknown = parser.parse_known_args(argv)
    if unknown and not getattr(args, "takes_any_arguments", False):
        parser.error(f"unrecognized arguments: {' '.join(unknown)}")
    os.environ[FORMAT_VARIABLE] = args.log_format  # the processes it starts log alike
    setup_logging(logging.DEBUG if args.verbose else logging.INFO, args.log_format, args.command)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
