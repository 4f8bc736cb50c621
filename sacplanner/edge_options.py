"""The option every operator's command has for reaching the edge (health, goal, top,
dashboard): the Zenoh endpoints to connect to, as a client."""

from __future__ import annotations

from common.config import AgentZenohSettings


def add_connect_option(parser) -> None:
    """--connect EP (repeatable): the edge's or a router's endpoint."""
    parser.add_argument(
        "--connect",
        action="append",
        metavar="EP",
        help="edge or router endpoint (repeatable; default tcp/127.0.0.1:7447)",
    )


def client_settings(args, config_file: str | None = None) -> AgentZenohSettings:
    """The Zenoh client settings of --connect (and a config file), else the defaults
    (SACP_ZENOH__* variables, tcp/127.0.0.1:7447)."""
    given = {"connect": args.connect, "config_file": config_file}
    return AgentZenohSettings(**{k: v for k, v in given.items() if v})
