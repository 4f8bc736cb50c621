"""``sacplanner health``: ask the edge services whether they serve; the Docker healthcheck.

Prints each instance's health as one JSON line. Exit code 0 only if every asked service
(default: costmap, waypoint and inference) answered, and every instance that answered
says it is serving; 1 otherwise. Keys are under SACP_KEY_PREFIX, as the services' are.

``--this-host`` counts only the instances this host runs (their default names begin with
the host's name): a replica's own healthcheck when several edge replicas share a mesh,
each of which would otherwise pass on the others' workers.

``--router`` asks no service: exit 0 once a session reaches a Zenoh router (the router
container's own healthcheck, which runs before any service is up).
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Sequence
from typing import Any

import zenoh

from common import keys
from common.transport import open_session_retrying
from sacplanner.edge_options import add_connect_option, client_settings
from services.base import host_chunk
from services.edge import SERVICE_NAMES
from services.sharding import WORKER_SERVICE

RETRY_S = 0.1  # a service just reached may not have announced its queryable yet


def register(sub) -> None:
    p = sub.add_parser("health", help="query the edge services' health (exit 0 if all serve)")
    p.add_argument(
        "--service",
        action="append",
        choices=(*SERVICE_NAMES, WORKER_SERVICE),
        help="service to ask (repeatable); default: the edge's pipeline (workers, or else "
        "the three services)",
    )
    add_connect_option(p)
    p.add_argument(
        "--config",
        metavar="FILE",
        help="Zenoh client config to check with (default SACP_ZENOH__CONFIG_FILE)",
    )
    p.add_argument(
        "--router",
        action="store_true",
        help="only check that a Zenoh router answers (a link to it opens); ask no service",
    )
    p.add_argument(
        "--this-host",
        action="store_true",
        help="count only this host's instances (default names <host>-<pid>...): a replica's "
        "own healthcheck",
    )
    p.add_argument("--timeout", type=float, default=3.0, help="seconds to wait for answers")
    p.set_defaults(func=run)


def query_health(
    session: zenoh.Session,
    names: Sequence[str],
    timeout_s: float,
    prefix: str = keys.DEFAULT_PREFIX,
    instance_prefix: str = "",
) -> dict[str, dict[str, Any]]:
    """Health of every instance that answered, by "service/instance" (only those whose
    name begins with `instance_prefix`); asks again until each of `names` (at least one
    service, when `names` is empty) answered or `timeout_s` passed."""
    deadline = time.monotonic() + timeout_s
    selector = keys.service_health_wildcard(prefix=prefix)
    answers: dict[str, dict[str, Any]] = {}
    while True:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            return answers
        for reply in session.get(selector, timeout=min(remaining, 1.0)):
            if reply.ok is None:
                continue
            instance = _instance_of(str(reply.ok.key_expr))
            if instance.split("/", 1)[1].startswith(instance_prefix):
                answers[instance] = _parse(reply.ok.payload.to_bytes())
        if answers and set(names) <= {health.get("service") for health in answers.values()}:
            return answers
        time.sleep(min(RETRY_S, max(0.0, deadline - time.monotonic())))


def _instance_of(health_key: str) -> str:
    # {prefix}/service/{name}/{instance}/health
    name, instance = health_key.split("/")[-3:-1]
    return f"{name}/{instance}"


def _parse(payload: bytes) -> dict[str, Any]:
    try:
        health = json.loads(payload)
    except ValueError:
        return {"serving": False, "error": "health reply is not JSON"}
    return health if isinstance(health, dict) else {"serving": False, "error": "not a JSON map"}


def verdict(names: Sequence[str], answers: dict[str, dict[str, Any]]) -> list[str]:
    """What is wrong (empty: healthy): services that did not answer or do not serve."""
    problems = []
    for name in names:
        mine = {key: h for key, h in answers.items() if key.split("/")[0] == name}
        if not mine:
            problems.append(f"{name}: no answer")
        problems += [
            f"{key}: not serving" for key, h in mine.items() if h.get("serving") is not True
        ]
    return problems


def pipeline_names(answers: dict[str, dict[str, Any]]) -> list[str]:
    """What must answer for the edge to plan: its workers when it runs any, else the three
    services (and every other service that answered)."""
    answered = {key.split("/")[0] for key in answers}
    if WORKER_SERVICE in answered:
        return sorted(answered)
    return sorted(answered | set(SERVICE_NAMES))


def run(args) -> int:
    names = args.service or []
    try:
        prefix = keys.prefix_from_env()
    except ValueError as err:
        print(f"sacplanner health: {err}", file=sys.stderr)
        return 2
    settings = client_settings(args, args.config)
    started = time.monotonic()
    try:
        with open_session_retrying(settings, timeout_s=args.timeout) as session:
            if args.router:
                return _router_answers(session)
            left = max(0.0, args.timeout - (time.monotonic() - started))
            mine = f"{host_chunk()}-" if args.this_host else ""
            answers = query_health(session, names, left, prefix, mine)
    except (TimeoutError, zenoh.ZError) as err:
        print(f"sacplanner health: {err}", file=sys.stderr)
        return 1
    for key in sorted(answers):
        print(json.dumps(answers[key], sort_keys=True))
    problems = verdict(names or pipeline_names(answers), answers)
    for problem in problems:
        print(f"sacplanner health: {problem}", file=sys.stderr)
    return 1 if problems else 0


def _router_answers(session: zenoh.Session) -> int:
    """0 when the session's link is to a router (not a peer), printed as one JSON line."""
    routers = [str(zid) for zid in session.info.routers_zid()]
    print(json.dumps({"routers": routers}))
    if routers:
        return 0
    print("sacplanner health: linked, but to no router", file=sys.stderr)
    return 1
