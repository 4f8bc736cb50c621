"""``sacplanner bench failover``: a worker killed under load, and how soon its robots are
served again.

The edge is ``sacplanner serve --workers N`` (pinned to ``--edge-cores``); a virtual
fleet (the ``bench fleet`` generator, recorded ticks) drives it at ``--rate``. After the
warm-up one worker is killed with SIGKILL, as a crash would. For each robot: the time from
the kill to the first of its scans sent after the kill that is answered, split by whether
the killed worker served it; the answered and stale fractions before and after; and
whether the supervisor brought the worker back.
"""

from __future__ import annotations

import json
import math
import os
import signal
import time
from contextlib import ExitStack
from typing import Any

import numpy as np

from sacplanner.benchmarks.common import loopback_endpoint
from sacplanner.benchmarks.fleet_bench import DEFAULT_CACHE, PinnedEdge, _cores, wait_for_edge

DESCRIPTION = "kill one of N workers under load: time until its robots are answered again"


def add_arguments(parser) -> None:
    parser.add_argument("--robots", type=int, default=40, help="virtual robots")
    parser.add_argument("--workers", type=int, default=2, help="worker processes")
    parser.add_argument("--rate", type=float, default=5.0, help="ticks per robot per second")
    parser.add_argument("--warmup", type=float, default=5.0, help="seconds before the kill")
    parser.add_argument("--after", type=float, default=6.0, help="seconds measured after it")
    parser.add_argument("--edge-cores", type=_cores, default=None, help="cores of the edge")
    parser.add_argument("--planner", default="sac", help="the robots' planner choice")
    parser.add_argument("--seed", type=int, default=0, help="robots' recordings and phases")


def run(args) -> dict[str, Any]:
    from common.config import ZenohSettings
    from common.transport import open_session_retrying
    from robot_agent.watchdog import DEFAULT_MAX_COMMAND_AGE
    from sacplanner.benchmarks.fleet_load import (
        START_DELAY_S,
        EncodedTicks,
        VirtualFleet,
        plan_fleet,
    )
    from sim.recording import load_or_record

    recordings = load_or_record(DEFAULT_CACHE, seed=args.seed)
    ticks = [EncodedTicks.of(recording) for recording in recordings]
    robots = plan_fleet(ticks, args.robots, args.rate, args.seed)
    total_s = START_DELAY_S + args.warmup + args.after + 2.0
    endpoint = loopback_endpoint()
    serve_args = ["--workers", str(args.workers), "--instance", "failover"]
    with ExitStack() as stack:
        edge = PinnedEdge(endpoint, serve_args, args.edge_cores)
        stack.callback(edge.close)
        session = stack.enter_context(
            open_session_retrying(ZenohSettings(listen=[], connect=[endpoint]), timeout_s=30)
        )
        wait_for_edge(session, edge)
        fleet = VirtualFleet(session, robots, args.rate, math.ceil(total_s * args.rate) + 2)
        stack.callback(fleet.stop)
        fleet.start()
        time.sleep(START_DELAY_S + args.warmup)
        victim = _workers(session)[f"failover-w{args.workers - 1}"]
        before = fleet.window(time.monotonic() - args.warmup, time.monotonic())
        os.kill(victim["pid"], signal.SIGKILL)
        killed_at = time.monotonic()
        time.sleep(args.after)
        after = fleet.window(killed_at, time.monotonic())
        restarted = _workers(session).get(victim["instance"], {}).get("pid") not in (
            None,
            victim["pid"],
        )
        back = fleet.first_answered_after(killed_at)
        fleet.stop()
    ids = [robot.robot_id for robot in robots]
    orphaned = set(victim["owned"])
    gaps = {rid: None if t is None else t - killed_at for rid, t in zip(ids, back, strict=True)}

    def worst(selected: list[str]) -> float | None:
        values = [gaps[r] for r in selected]
        return None if None in values or not values else round(1000 * max(values), 1)

    before_figures = before.figures(DEFAULT_MAX_COMMAND_AGE)
    after_figures = after.figures(DEFAULT_MAX_COMMAND_AGE)
    return {
        "robots": args.robots,
        "workers": args.workers,
        "orphaned_robots": len(orphaned),
        "orphaned_served_again_max_ms": worst(sorted(orphaned)),
        "orphaned_served_again_p50_ms": _median_ms([gaps[r] for r in orphaned]),
        "others_served_again_max_ms": worst([r for r in ids if r not in orphaned]),
        "never_served_again": sum(gap is None for gap in gaps.values()),
        "answered_before": before_figures["answered_fraction"],
        "answered_after": after_figures["answered_fraction"],
        "stale_before": before_figures["stale_fraction"],
        "stale_after": after_figures["stale_fraction"],
        "p99_after_ms": after_figures["p99_ms"],
        "worker_restarted": restarted,
    }


def _workers(session) -> dict[str, dict]:
    from common import keys

    found = {}
    for reply in session.get(keys.service_health_wildcard("worker"), timeout=2.0):
        if reply.ok is not None:
            health = json.loads(reply.ok.payload.to_bytes())
            found[health["instance"]] = health
    return found


def _median_ms(values: list[float | None]) -> float | None:
    known = [v for v in values if v is not None]
    return round(1000 * float(np.median(known)), 1) if known else None
