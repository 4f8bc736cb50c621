"""``sacplanner bench stress``: the fleet driving to its goals through an impaired link.

The edge is ``sacplanner serve --workers 1`` in a subprocess on a free loopback port; the
robots are simulated in this process (one world per scenario: C1-C4 of the UNIX maze and the
open room, ``--robots-per-scenario`` robots each), each driven by its real ``RobotAgent``
connected to the edge through one `ImpairedLink` (sacplanner.link; every robot's connection
gets its own random draws, the partitions are the same for all). Each cell of the matrix is
one impairment: an added round trip (split evenly over the two directions, with the jitter
split likewise) x a loss rate, plus cells of a partition schedule or a bandwidth cap (each
connection's own, both ways) on an otherwise clean link; every cell starts a fresh fleet.

Each matrix runs once per ``--mitigations`` mode against an edge of its own: ``off`` (the
agent's watchdog alone, the edge plans from the scanned pose), ``guard`` (the agent's
latency guard), ``compensation`` (the edge's latency compensation) or ``on`` (both); off and
on by default. The clean cell of the first mode runs first: it is the baseline the time
ratios are taken against.

Per cell: goals reached, collisions, mean time to goal and its ratio to the baseline (per
robot, mean over the robots that reached in both), the share of robot time stopped by the
watchdog (stopped_timeout / _stale / _session), commands dropped as stale, the oldest
command applied (and ``stale_applied``: robots that applied one older than their age limit),
the median round trip, the least clearance from the footprint to a static obstacle (walls,
C2's box; not pedestrians or other robots), shield interventions (entries into shield_slow /
shield_stop) and the share of time the shield held the robot, and commands the latency
guard slowed.

A robot has its cell's ``--max-time`` to reach its goal, and is given up earlier when it has
not moved 5 cm in ``--stall-s`` (a link too slow for its commands to be followed). The run
prints progress to stderr; ``--png`` draws goals reached and time ratio over delay x loss.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sacplanner.benchmarks.common import loopback_endpoint, machine

DESCRIPTION = "fleet to goals through an impaired link: goals, collisions, time ratio, stops"

SCENARIOS = ("c1", "c2", "c3", "c4", "open")
# Mode -> (the agent's latency guard, the edge's latency compensation).
MITIGATIONS = {
    "off": (False, False),
    "guard": (True, False),
    "compensation": (False, True),
    "on": (True, True),
}
STALL_MOVE_M = 0.05
POLL_S = 0.25
CLEARANCE_SAMPLE_S = 0.1  # trajectory points this far apart are checked for clearance
CLEARANCE_RADIUS_M = 1.5  # obstacles further from the centre do not matter for the minimum
STOPPED = ("stopped_timeout", "stopped_stale", "stopped_session")
SHIELD = ("shield_slow", "shield_stop")
EDGE_INSTANCE = "stress"
# Two cells of one robot in the open room, mitigations on: about 45 s with the edge's start.
QUICK = {
    "scenarios": ["open"],
    "delays_ms": [0.0, 200.0],
    "losses": [0.0],
    "partitions": [],
    "bandwidths_mbps": [],
    "mitigations": ["on"],
    "robots_per_scenario": 1,
}
CELL_KEYS = (
    "mitigation",
    "delay_ms",
    "jitter_ms",
    "loss",
    "partition",
    "bandwidth_mbps",
    "robots",
    "reached",
    "collisions",
    "mean_time_s",
    "time_ratio",
    "watchdog_stopped_share",
    "stale_dropped",
    "stale_applied",
    "oldest_applied_ms",
    "rtt_p50_ms",
    "min_clearance_m",
    "shield_interventions",
    "shield_share",
    "guard_slowed",
    "wall_s",
)


def add_arguments(parser) -> None:
    parser.add_argument("--quick", action="store_true", help="a tiny matrix (about a minute)")
    parser.add_argument(
        "--delays-ms",
        type=_floats,
        default=[0.0, 100.0, 200.0],
        metavar="MS,...",
        help="added round trips, ms (half each way)",
    )
    parser.add_argument(
        "--jitter-ms",
        type=float,
        default=30.0,
        help="+- jitter of the round trip in delayed cells, ms (half each way, uniform)",
    )
    parser.add_argument(
        "--losses", type=_floats, default=[0.0, 0.05], metavar="P,...", help="loss each way"
    )
    parser.add_argument(
        "--partitions",
        type=_partitions,
        default=[(2.0, 10.0)],
        metavar="T/P,...",
        help='outages of T s every P s, cells of their own on a clean link ("" none)',
    )
    parser.add_argument(
        "--bandwidths-mbps",
        type=_floats_or_none,
        default=[0.1],
        metavar="MBPS,...",
        help='bandwidth caps each way, cells of their own on a clean link ("" none); a robot '
        "sends about 0.08 Mbit/s",
    )
    parser.add_argument(
        "--mitigations",
        type=_names(tuple(MITIGATIONS)),
        default=["off", "on"],
        metavar="MODE,...",
        help="off: the watchdog alone; guard: + the agent's latency guard; compensation: + the "
        "edge's latency compensation; on: both",
    )
    parser.add_argument(
        "--scenarios", type=_names(SCENARIOS), default=list(SCENARIOS), metavar="c1,...,open"
    )
    parser.add_argument("--robots-per-scenario", type=int, default=1)
    parser.add_argument("--planner", choices=("sac", "dwa", "sp"), default="sac")
    parser.add_argument("--max-time", type=float, default=90.0, help="longest drive, s")
    parser.add_argument("--stall-s", type=float, default=15.0, help="give up a robot standing")
    parser.add_argument("--physics-hz", type=float, default=20.0, help="simulation step rate")
    parser.add_argument("--seed", type=int, default=0, help="the link's random draws")
    parser.add_argument("--png", type=Path, default=None, help="heat maps over delay x loss")


def _floats(text: str) -> list[float]:
    try:
        values = [float(part) for part in text.split(",") if part.strip()]
    except ValueError:
        values = []
    if not values or min(values) < 0:
        raise argparse.ArgumentTypeError(f"expected non-negative numbers A,B,..., got {text!r}")
    return values


def _floats_or_none(text: str) -> list[float]:
    if not text.strip():
        return []
    values = _floats(text)
    if min(values) <= 0:
        raise argparse.ArgumentTypeError(f"bandwidths must be positive, got {text!r}")
    return values


def _partitions(text: str) -> list[tuple[float, float]]:
    pairs = []
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        down, sep, every = part.partition("/")
        try:
            pair = (float(down), float(every))
        except ValueError:
            pair = (0.0, 0.0)
        if not sep or not 0 < pair[0] < pair[1]:
            raise argparse.ArgumentTypeError(f"partition {part!r} is not T/P with 0 < T < P")
        pairs.append(pair)
    return pairs


def _names(allowed: tuple[str, ...]):
    def parse(text: str) -> list[str]:
        names = [part.strip() for part in text.split(",") if part.strip()]
        unknown = sorted(set(names) - set(allowed))
        if not names or unknown:
            raise argparse.ArgumentTypeError(f"choose from {', '.join(allowed)}, got {text!r}")
        return names

    return parse


# -- the matrix ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class Cell:
    """One impairment of the matrix, both directions alike."""

    delay_ms: float = 0.0  # added round trip
    jitter_ms: float = 0.0  # +- on the round trip
    loss: float = 0.0
    partition: tuple[float, float] | None = None  # (down s, every s)
    bandwidth_mbps: float | None = None  # each way

    @property
    def clean(self) -> bool:
        return self == Cell()

    def impairment(self):
        from sacplanner.link.impairment import Impairment

        down, every = self.partition or (0.0, 0.0)
        return Impairment(
            delay_s=self.delay_ms / 2000.0,
            jitter_s=self.jitter_ms / 2000.0,
            loss=self.loss,
            partition_s=down,
            partition_every_s=every,
            bandwidth_bps=None if self.bandwidth_mbps is None else self.bandwidth_mbps * 1e6,
        )

    def label(self) -> str:
        if self.partition is not None:
            return f"down {self.partition[0]:g} s every {self.partition[1]:g} s"
        if self.bandwidth_mbps is not None:
            return f"capped at {self.bandwidth_mbps:g} Mbit/s"
        return f"rtt +{self.delay_ms:g}+-{self.jitter_ms:g} ms, loss {self.loss:g}"


def matrix(args) -> list[Cell]:
    """The cells, the clean one first."""
    cells = [Cell()]
    for delay in args.delays_ms:
        for loss in args.losses:
            cell = Cell(delay, args.jitter_ms if delay > 0 else 0.0, loss)
            if cell not in cells:
                cells.append(cell)
    cells += [Cell(partition=p) for p in args.partitions]
    cells += [Cell(bandwidth_mbps=b) for b in args.bandwidths_mbps]
    return cells


def run(args) -> dict[str, Any]:
    import logging

    if args.quick:
        for key, value in QUICK.items():
            setattr(args, key, value)
    if args.robots_per_scenario < 1:
        raise SystemExit("--robots-per-scenario must be at least 1")
    logging.getLogger("robot_agent").setLevel(logging.ERROR)  # every stop of every robot
    logging.getLogger("sacplanner.link").setLevel(logging.ERROR)
    cells = matrix(args)
    results: list[dict[str, Any]] = []
    baseline: dict[str, float] | None = None
    started = time.monotonic()
    for mitigation in args.mitigations:
        guard, compensation = MITIGATIONS[mitigation]
        with edge_serving(args.planner, compensation) as endpoint:
            for index, cell in enumerate(cells):
                _progress(f"[{mitigation}] cell {index + 1}/{len(cells)}: {cell.label()}")
                robots, wall = drive_cell(endpoint, cell, guard, args)
                if baseline is None:  # the first mode's clean cell
                    baseline = {r["robot"]: r["time_s"] for r in robots if r["reached"]}
                result = cell_figures(cell, mitigation, robots, baseline, wall)
                results.append(result)
                _progress(
                    f"[{mitigation}] {cell.label()}: {result['reached']}/{result['robots']} "
                    f"reached, ratio {result['time_ratio']}, {wall:.0f} s"
                )
    figures = {
        "cells": results,
        "aims": aims(results),
        "settings": {
            "quick": args.quick,
            "delays_ms": args.delays_ms,
            "jitter_ms": args.jitter_ms,
            "losses": args.losses,
            "partitions": args.partitions,
            "bandwidths_mbps": args.bandwidths_mbps,
            "mitigations": args.mitigations,
            "scenarios": args.scenarios,
            "robots_per_scenario": args.robots_per_scenario,
            "planner": args.planner,
            "max_time_s": args.max_time,
            "stall_s": args.stall_s,
            "jitter": "uniform, +- half the round trip's jitter each way",
            "loss": "each way, per TCP chunk; a lost chunk arrives one 200 ms RTO later",
        },
        "machine": machine(),
        "wall_s": round(time.monotonic() - started, 1),
    }
    if args.png is not None:
        write_png(args.png, figures)
        _progress(f"wrote {args.png}")
    return figures


@contextmanager
def edge_serving(planner: str, compensation: bool) -> Iterator[str]:
    """`sacplanner serve --workers 1` on a free port, latency compensation on or off."""
    from common.config import ZenohSettings
    from common.transport import open_session_retrying
    from sacplanner.benchmarks.fleet_bench import PinnedEdge, wait_for_edge

    endpoint = loopback_endpoint()
    edge = PinnedEdge(
        endpoint,
        ["--workers", "1", "--planner", planner, "--instance", EDGE_INSTANCE],
        env={"SACP_LATENCY_COMPENSATION": "true" if compensation else "false"},
    )
    try:
        observer = ZenohSettings(listen=[], connect=[endpoint])
        with open_session_retrying(observer, timeout_s=30) as session:
            wait_for_edge(session, edge)
        yield endpoint
        edge.check_running()
    finally:
        edge.close()


# -- one cell -------------------------------------------------------------------------------------


def drive_cell(endpoint: str, cell: Cell, guard: bool, args) -> tuple[list[dict[str, Any]], float]:
    """A fresh fleet to its goals through a link impaired as `cell`: per robot figures."""
    from common.config import AgentZenohSettings
    from robot_agent.agent import AgentSettings, RobotAgent
    from robot_agent.latency_guard import LatencyGuardSettings
    from sacplanner.benchmarks.latency_bench import in_parallel
    from sacplanner.link.proxy import ImpairedLink, parse_address
    from sim.driver import SimWorld

    impairment = cell.impairment()
    with ExitStack() as stack:
        link = stack.enter_context(
            ImpairedLink(parse_address(endpoint), impairment, impairment, seed=args.seed)
        )
        settings = AgentSettings(
            zenoh=AgentZenohSettings(connect=[link.endpoint]),
            planner=args.planner,
            latency_guard=LatencyGuardSettings(enabled=guard),
        )
        worlds = {}
        for scenario in args.scenarios:
            ids = [f"{scenario}-{k + 1}" for k in range(args.robots_per_scenario)]
            world = SimWorld.from_scenario(scenario, robot_ids=ids, physics_hz=args.physics_hz)
            worlds[scenario] = stack.enter_context(world)
        robots = {rid: robot for w in worlds.values() for rid, robot in w.robots.items()}
        agents = {rid: RobotAgent(rid, robot, settings) for rid, robot in robots.items()}
        stack.callback(in_parallel, RobotAgent.stop, list(agents.values()))
        started = time.monotonic()
        in_parallel(RobotAgent.start, list(agents.values()))
        ended = _wait_for_the_fleet(robots, settings.goal_tolerance, started, args)
        in_parallel(RobotAgent.stop, list(agents.values()))
        wall = time.monotonic() - started
        figures = []
        for world in worlds.values():
            clearance = Clearance(world.world)
            for rid, robot in world.robots.items():
                figures.append(
                    robot_figures(rid, robot, agents[rid], clearance, started, ended[rid])
                )
    return figures, wall


def _wait_for_the_fleet(robots: dict, tolerance: float, started: float, args) -> dict[str, float]:
    """Until every robot reached its goal, collided, stood `stall_s` or ran out of time;
    when each was done (robot clock)."""
    ended: dict[str, float] = {}
    last_moved = {rid: (started, robot.pose) for rid, robot in robots.items()}
    while len(ended) < len(robots):
        time.sleep(POLL_S)
        now = time.monotonic()
        for rid, robot in robots.items():
            if rid in ended:
                continue
            x, y, _ = pose = robot.pose
            goal = robot.goal()
            at_goal = goal is not None and math.hypot(goal.x - x, goal.y - y) <= tolerance
            since, where = last_moved[rid]
            if math.hypot(x - where[0], y - where[1]) > STALL_MOVE_M:
                last_moved[rid] = (now, pose)
            elif now - since > args.stall_s:
                ended[rid] = now
            if at_goal or robot.collision is not None or now - started > args.max_time:
                ended[rid] = now
    return ended


def robot_figures(rid: str, robot, agent, clearance, started: float, ended: float) -> dict:
    """One robot's drive: reached, time, stopped and shield shares, drops, clearance."""
    from common.robot import GOAL_TOLERANCE_M

    points = [p for p in robot.trajectory() if started <= p.t <= ended]
    goal = robot.goal()
    reached_at = next(
        (p.t for p in points if math.hypot(goal.x - p.x, goal.y - p.y) <= GOAL_TOLERANCE_M),
        None,
    )
    until = reached_at if reached_at is not None else ended
    time_in: dict[str, float] = {}
    shield_entries = 0
    for before, after in zip(points, points[1:], strict=False):
        if before.t >= until:
            break
        time_in[before.state] = time_in.get(before.state, 0.0) + after.t - before.t
        shield_entries += after.state in SHIELD and before.state not in SHIELD
    total = sum(time_in.values())
    ages = np.asarray(agent.metrics.latencies, dtype=np.float64)
    return {
        "robot": rid,
        "reached": reached_at is not None and robot.collision is None,
        "collided": robot.collision is not None,
        "time_s": None if reached_at is None else round(reached_at - started, 2),
        "stopped_s": round(sum(time_in.get(s, 0.0) for s in STOPPED), 2),
        "shield_s": round(sum(time_in.get(s, 0.0) for s in SHIELD), 2),
        "driven_s": round(total, 2),
        "shield_interventions": shield_entries,
        "stale_dropped": agent.metrics.dropped["stale"],
        "accepted": agent.metrics.accepted,
        "oldest_applied_ms": round(1000 * agent.watchdog.oldest_accepted, 1),
        "age_limit_ms": round(1000 * agent.watchdog.max_command_age, 1),
        "guard_slowed": agent.latency_guard.slowed,
        "rtt_p50_ms": round(1000 * float(np.median(ages)), 1) if ages.size else None,
        "min_clearance_m": clearance.minimum(points),
    }


class Clearance:
    """Least distance from the robot's footprint to a static obstacle cell of a world."""

    def __init__(self, world) -> None:
        from scipy.spatial import cKDTree

        rows, cols = np.nonzero(world.static)  # the open room has its walls: never empty
        res, (ox, oy) = world.resolution, world.origin
        self._cells = np.column_stack([ox + (cols + 0.5) * res, oy + (rows + 0.5) * res])
        self._tree = cKDTree(self._cells)
        self._half_cell = 0.5 * res
        self._half = (0.5 * world.footprint.length, 0.5 * world.footprint.width)
        self._circumscribed = world.footprint.circumscribed_radius

    def minimum(self, points: list) -> float | None:
        best, last_t = math.inf, -math.inf
        for p in points:
            if p.t - last_t < CLEARANCE_SAMPLE_S:
                continue
            last_t = p.t
            near = self._tree.query_ball_point((p.x, p.y), CLEARANCE_RADIUS_M)
            if not near:  # nothing close: the nearest cell past the corner bounds it from below
                nearest, _ = self._tree.query((p.x, p.y))
                best = min(best, float(nearest) - self._circumscribed - self._half_cell)
                continue
            d = self._cells[near] - (p.x, p.y)
            c, s = math.cos(p.yaw), math.sin(p.yaw)
            along, across = d[:, 0] * c + d[:, 1] * s, -d[:, 0] * s + d[:, 1] * c
            outside = np.hypot(
                np.maximum(np.abs(along) - self._half[0], 0.0),
                np.maximum(np.abs(across) - self._half[1], 0.0),
            )
            best = min(best, float(outside.min()) - self._half_cell)
        return None if best == math.inf else round(max(best, 0.0), 3)


# -- figures --------------------------------------------------------------------------------------


def cell_figures(
    cell: Cell, mitigation: str, robots: list[dict], baseline: dict[str, float], wall: float
) -> dict[str, Any]:
    times = [r["time_s"] for r in robots if r["reached"]]
    ratios = [
        r["time_s"] / baseline[r["robot"]]
        for r in robots
        if r["reached"] and baseline.get(r["robot"])
    ]
    driven = sum(r["driven_s"] for r in robots)
    clearances = [r["min_clearance_m"] for r in robots if r["min_clearance_m"] is not None]
    rtts = [r["rtt_p50_ms"] for r in robots if r["rtt_p50_ms"] is not None]
    return {
        "mitigation": mitigation,
        "delay_ms": cell.delay_ms,
        "jitter_ms": cell.jitter_ms,
        "loss": cell.loss,
        "partition": None if cell.partition is None else list(cell.partition),
        "bandwidth_mbps": cell.bandwidth_mbps,
        "robots": len(robots),
        "reached": sum(r["reached"] for r in robots),
        "collisions": sum(r["collided"] for r in robots),
        "mean_time_s": round(float(np.mean(times)), 2) if times else None,
        "time_ratio": round(float(np.mean(ratios)), 3) if ratios else None,
        "watchdog_stopped_share": round(sum(r["stopped_s"] for r in robots) / driven, 4)
        if driven
        else None,
        "stale_dropped": sum(r["stale_dropped"] for r in robots),
        "stale_applied": sum(r["oldest_applied_ms"] > r["age_limit_ms"] for r in robots),
        "oldest_applied_ms": max(r["oldest_applied_ms"] for r in robots),
        "rtt_p50_ms": round(float(np.median(rtts)), 1) if rtts else None,
        "min_clearance_m": min(clearances) if clearances else None,
        "shield_interventions": sum(r["shield_interventions"] for r in robots),
        "shield_share": round(sum(r["shield_s"] for r in robots) / driven, 4) if driven else None,
        "guard_slowed": sum(r["guard_slowed"] for r in robots),
        "wall_s": round(wall, 1),
        "per_robot": robots,
    }


def aims(cells: list[dict]) -> dict[str, Any]:
    """The issue's aims, judged per mitigation mode on the cells that were run."""
    verdicts: dict[str, Any] = {}
    for mode in sorted({c["mitigation"] for c in cells}):
        mine = [c for c in cells if c["mitigation"] == mode]
        everyone = [c["reached"] == c["robots"] and c["collisions"] == 0 for c in mine]
        target = [c for c in mine if c["delay_ms"] == 100 and c["loss"] == 0.05 and _on_the_grid(c)]
        parted = [c for c in mine if c["partition"] == [2.0, 10.0]]
        verdicts[mode] = {
            "all_cells_all_reached_no_collision": all(everyone),
            "no_stale_command_applied": all(c["stale_applied"] == 0 for c in mine),
            "rtt100_loss5_all_reached_ratio_ge_0.7": (
                None
                if not target
                else target[0]["reached"] == target[0]["robots"]
                and target[0]["collisions"] == 0
                and (target[0]["time_ratio"] or math.inf) <= 1 / 0.7
            ),
            "partition_2s_every_10s_all_reached": None
            if not parted
            else parted[0]["reached"] == parted[0]["robots"] and parted[0]["collisions"] == 0,
        }
    return verdicts


def _on_the_grid(cell: dict) -> bool:
    """A cell of the delay x loss grid (not a partition or bandwidth cell)."""
    return not cell["partition"] and cell["bandwidth_mbps"] is None


def flat_figures(figures: dict[str, Any]) -> dict[str, Any]:
    """One line per cell for the terminal."""
    flat: dict[str, Any] = {}
    for c in figures["cells"]:
        if c["partition"]:
            name = f"{c['mitigation']}_down{c['partition'][0]:g}every{c['partition'][1]:g}"
        elif c["bandwidth_mbps"] is not None:
            name = f"{c['mitigation']}_cap{c['bandwidth_mbps']:g}mbps"
        else:
            name = f"{c['mitigation']}_rtt{c['delay_ms']:g}_loss{c['loss']:g}"
        flat[name] = (
            f"reached {c['reached']}/{c['robots']}, collisions {c['collisions']}, "
            f"time {c['mean_time_s']} s (x{c['time_ratio']}), stopped "
            f"{c['watchdog_stopped_share']}, stale {c['stale_dropped']} dropped "
            f"{c['stale_applied']} applied (oldest {c['oldest_applied_ms']} ms), "
            f"rtt {c['rtt_p50_ms']} ms, clearance {c['min_clearance_m']} m, "
            f"shield {c['shield_interventions']}, slowed {c['guard_slowed']}"
        )
    for mode, verdict in figures["aims"].items():
        flat |= {f"aim_{mode}_{key}": value for key, value in verdict.items()}
    flat["wall_s"] = figures["wall_s"]
    return flat


def write_json(path: Path, figures: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"bench": "stress", **figures, "time": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    path.write_text(json.dumps(payload, indent=2) + "\n")


def write_png(path: Path, figures: dict[str, Any]) -> None:
    """Per mitigation mode: goals reached (share) and time ratio over delay x loss."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cells = [c for c in figures["cells"] if _on_the_grid(c)]
    modes = sorted({c["mitigation"] for c in cells}, key=list(MITIGATIONS).index)
    delays = sorted({c["delay_ms"] for c in cells})
    losses = sorted({c["loss"] for c in cells})
    fig, axes = plt.subplots(
        len(modes), 2, figsize=(9, 3.2 * len(modes)), squeeze=False, constrained_layout=True
    )
    for row, mode in enumerate(modes):
        reached = np.full((len(losses), len(delays)), np.nan)
        ratio = np.full_like(reached, np.nan)
        for c in cells:
            if c["mitigation"] == mode:
                i, j = losses.index(c["loss"]), delays.index(c["delay_ms"])
                reached[i, j] = c["reached"] / c["robots"]
                ratio[i, j] = np.nan if c["time_ratio"] is None else c["time_ratio"]
        for col, (grid, title, cmap, vmin, vmax) in enumerate(
            (
                (reached, "goals reached", "RdYlGn", 0.0, 1.0),
                (ratio, "time to goal / clean", "RdYlGn_r", 1.0, 2.0),
            )
        ):
            ax = axes[row][col]
            image = ax.imshow(grid, cmap=cmap, vmin=vmin, vmax=vmax, origin="lower")
            for (i, j), value in np.ndenumerate(grid):
                ax.text(j, i, "-" if np.isnan(value) else f"{value:.2f}", ha="center", va="center")
            ax.set_xticks(range(len(delays)), [f"{d:g}" for d in delays])
            ax.set_yticks(range(len(losses)), [f"{p:g}" for p in losses])
            ax.set_xlabel("added round trip, ms")
            ax.set_ylabel("loss each way")
            ax.set_title(f"{title} (mitigation {mode})")
            fig.colorbar(image, ax=ax, shrink=0.8)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _progress(message: str) -> None:
    print(f"[stress] {message}", file=sys.stderr, flush=True)
