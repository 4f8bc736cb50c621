"""``sacplanner bench latency``: scan-to-command round trip of a simulated fleet on one edge.

The edge is ``sacplanner serve`` in a subprocess on a free loopback port; the robots are
simulated in this process, each driven by its real ``RobotAgent``, in "open" rooms of
``--robots-per-world`` robots. One robot per room by default: a room casts all its robots'
scans in one step and stamps them at its start, so shared rooms send in-phase bursts and
count the casting of the others' scans as latency; the simulation's cost also grows with the
square of the robots per room. Measured, after a warm-up:

- round trip at the agents: each command's age on arrival (robot clock minus the echoed scan
  stamp), the number the watchdog judges;
- the edge's share, from the commands' traces (read by one extra subscriber session): each
  stage's processing time, the hops between stages and costmap-in to inference-out;
- commands older than ``max_command_age`` (dropped as stale) and watchdog timeouts;
- the floor: two bare Zenoh sessions ping-ponging a scan-sized payload on this machine.

``--transport tcp,tls,quic`` measures the same over each link protocol in one run, a fresh
edge per protocol and size: tls and quic with mutual TLS, certificates made for the run
(``sacplanner.benchmarks.links``); each protocol's figures are keyed ``<protocol>_n<size>_*``,
with its round trip over tcp's (``*_vs_tcp``) and its own floor.

Edge and robots share one host, so the edge's trace clock (``time.time``) and the robots'
(``time.monotonic``) differ by an offset measured here; it splits the round trip into
robot-to-edge, edge and edge-to-robot. The simulated fleet competes with the edge for the
CPU: the load average and both processes' CPU use are reported with the figures.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import queue
import sys
import time
from collections import defaultdict
from concurrent.futures import ThreadPoolExecutor
from contextlib import ExitStack
from typing import Any

import numpy as np

from common.stats import percentiles_ms
from sacplanner.benchmarks.fleet_bench import PinnedEdge
from sacplanner.benchmarks.links import Link, links, parse_protocols

DESCRIPTION = "fleet scan->command round trip on a `sacplanner serve` edge vs the Zenoh floor, ms"

MAX_ROBOTS_PER_WORLD = 20  # the "open" scenario places at most 21 robots
EDGE_START_TIMEOUT_S = 120.0  # importing torch and loading the policy on a busy machine
EDGE_INSTANCE = "bench"
STAGES = ("costmap", "waypoint", "inference")
COMMANDING = ("inference", "worker")  # the services that answer with commands
PROGRESS_S = 5.0
STARTERS = 16  # agents connect in parallel: 100 sequential session opens take long
FLOOR_KEY = "bench/floor"


def add_arguments(parser) -> None:
    parser.add_argument("--robots", type=int, default=1, help="simulated robots on the edge")
    parser.add_argument(
        "--sweep", type=_sizes, default=None, metavar="N,N,...", help="fleet sizes, one edge each"
    )
    parser.add_argument(
        "--rate", type=float, default=5.0, help="scan rate, Hz (above 1/command_timeout)"
    )
    parser.add_argument("--duration", type=float, default=20.0, help="measured seconds per size")
    parser.add_argument("--warmup", type=float, default=3.0, help="unmeasured seconds first")
    parser.add_argument("--planner", choices=("sac", "dwa", "sp"), default="sac")
    parser.add_argument(
        "--robots-per-world",
        type=int,
        default=1,
        help=f"robots sharing one simulated room, 1..{MAX_ROBOTS_PER_WORLD} (default 1: rooms "
        "step on their own threads, so scans are not in phase, as on real robots)",
    )
    parser.add_argument(
        "--physics-hz", type=float, default=10.0, help="simulation step rate (>= --rate)"
    )
    parser.add_argument("--floor-samples", type=int, default=300, help="echo round trips")
    parser.add_argument(
        "--transport",
        type=_protocols,
        default=["tcp"],
        metavar="P,P,...",
        help="link protocols to measure in one run: tcp, tls, quic (mutual TLS, certificates "
        "made for the run); default tcp",
    )


def _protocols(text: str) -> list[str]:
    try:
        return parse_protocols(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from err


def _sizes(text: str) -> list[int]:
    try:
        sizes = [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        sizes = []
    if not sizes or min(sizes) < 1:
        raise argparse.ArgumentTypeError(f"fleet sizes must be positive integers, got {text!r}")
    return sizes


def run(args) -> dict:
    if not 1 <= args.robots_per_world <= MAX_ROBOTS_PER_WORLD:
        raise SystemExit(f"--robots-per-world must be 1..{MAX_ROBOTS_PER_WORLD}")
    if args.physics_hz < args.rate:
        raise SystemExit("--physics-hz must be at least --rate: scans are taken on steps")
    logging.getLogger("robot_agent").setLevel(logging.WARNING)  # N robots' state changes
    figures: dict[str, Any] = {"planner": args.planner, "rate_hz": args.rate}
    named = args.transport != ["tcp"]  # the figures of a tcp-only run keep their names
    with links(args.transport) as by_protocol:
        for protocol, link in by_protocol.items():
            for size in args.sweep or [args.robots]:
                key = f"{protocol}_n{size}" if named else f"n{size}"
                figures |= _measure(size, args, link, key)
                tcp_rtt = figures.get(f"tcp_n{size}_rtt_p50_ms")
                if protocol != "tcp" and tcp_rtt and figures[f"{key}_rtt_p50_ms"] is not None:
                    for q in ("p50", "p99"):
                        ratio = figures[f"{key}_rtt_{q}_ms"] / figures[f"tcp_n{size}_rtt_{q}_ms"]
                        figures[f"{key}_rtt_{q}_vs_tcp"] = round(ratio, 2)
    if named:
        figures["transports"] = args.transport
    return figures


def _measure(size: int, args, link: Link, key: str) -> dict[str, Any]:
    """One fleet size over one link protocol: its figures under `key`_."""
    label = f"{size} robot(s) over {link.protocol}"
    _progress(f"{label}: Zenoh echo floor")
    floor = echo_floor(args.floor_samples, link)
    fleet = _run_fleet(size, args, link)
    figures = {f"{key}_{name}": value for name, value in (fleet | floor).items()}
    rtt, echo = fleet.get("rtt_p50_ms"), floor["floor_p50_ms"]
    if rtt is not None:
        figures[f"{key}_ratio_p50"] = round(rtt / echo, 1)
        figures[f"{key}_ratio_p99"] = round(fleet["rtt_p99_ms"] / floor["floor_p99_ms"], 1)
    _progress(f"{label}: rtt p50 {rtt} ms, floor p50 {echo} ms")
    return figures


# -- the fleet against a fresh edge -----------------------------------------------------------


def _run_fleet(size: int, args, link: Link) -> dict[str, Any]:
    from common.config import AgentZenohSettings, ZenohSettings
    from common.transport import open_session_retrying
    from robot_agent.agent import AgentSettings, RobotAgent

    endpoint = link.endpoint()
    dial = _config_file(link.connect_config)
    settings = AgentSettings(
        zenoh=AgentZenohSettings(connect=[endpoint], **dial),
        rate_hz=args.rate,
        planner=args.planner,
    )
    with ExitStack() as stack:
        edge = PinnedEdge(
            endpoint,
            ["--planner", args.planner, "--instance", EDGE_INSTANCE],
            env={"SACP_ZENOH__CONFIG_FILE": link.listen_config} if link.listen_config else None,
        )
        stack.callback(edge.close)
        observer = stack.enter_context(
            open_session_retrying(
                ZenohSettings(listen=[], connect=[endpoint], **dial), timeout_s=30
            )
        )
        _wait_for_inference(observer, edge)
        traces = TraceCollector(observer)
        worlds = _fleet_worlds(size, args)
        for world in worlds:
            stack.enter_context(world)
        robots = {rid: robot for world in worlds for rid, robot in world.robots.items()}
        agents = [RobotAgent(rid, robot, settings) for rid, robot in robots.items()]
        stack.callback(in_parallel, RobotAgent.stop, agents)  # stopping an unstarted one is ok
        in_parallel(RobotAgent.start, agents)
        _progress(f"{size} robot(s): {len(agents)} agents up, warming up {args.warmup} s")
        time.sleep(args.warmup)
        window = MeasureWindow(agents, edge.pid)
        traces.recording = True
        _sleep_with_progress(args.duration, size, agents)
        traces.recording = False
        used = window.close()
        health = _edge_counters(observer)
        in_parallel(RobotAgent.stop, agents)  # their deques are read once they are still
        figures = window.agent_figures(settings.max_command_age)
        figures |= _timeouts(robots.values(), window.started_at)
        figures |= traces.figures()
    return {"robots": size, **figures, **used, **health}


def _fleet_worlds(size: int, args) -> list:
    from common.robot import LidarParams
    from sim.driver import SimWorld

    ids = [f"r{k + 1}" for k in range(size)]
    per = args.robots_per_world
    lidar = LidarParams(rate_hz=args.rate)
    return [
        SimWorld.from_scenario(
            "open", robot_ids=ids[i : i + per], lidar=lidar, physics_hz=args.physics_hz, seed=i
        )
        for i in range(0, size, per)
    ]


def in_parallel(method, agents: list) -> None:
    """`method(agent)` for every agent at once (starting or stopping a fleet); shared by
    the benches that drive real agents."""
    with ThreadPoolExecutor(STARTERS) as pool:
        for future in [pool.submit(method, agent) for agent in agents]:
            future.result()


class MeasureWindow:
    """The measured part of a run: how many round trips each agent had recorded at its start
    and end, and CPU time."""

    def __init__(self, agents: list, edge_pid: int):
        self.started_at = time.monotonic()
        self._agents = agents
        self._start = [len(a.metrics.latencies) for a in agents]
        self._end = self._start
        self._edge_pid = edge_pid
        self._cpu_before = (time.process_time(), _process_cpu_s(edge_pid))

    def close(self) -> dict[str, Any]:
        """End the window; CPU cores used over it by this process (agents and simulation) and
        by the edge, and the load average."""
        wall = time.monotonic() - self.started_at
        self._end = [len(a.metrics.latencies) for a in self._agents]
        own, edge = time.process_time(), _process_cpu_s(self._edge_pid)
        own0, edge0 = self._cpu_before
        return {
            "load_avg_1m": round(os.getloadavg()[0], 2),
            "fleet_cpu_cores": round((own - own0) / wall, 2),
            "edge_cpu_cores": None if edge is None else round((edge - edge0) / wall, 2),
        }

    def agent_figures(self, max_command_age: float) -> dict[str, Any]:
        """Round trips within the window, and the share of scans answered over the whole run
        (a window's edges would cut scans from their answers). Read once the agents stopped."""
        ages = np.concatenate(
            [
                np.asarray(list(a.metrics.latencies)[first:last], dtype=np.float64)
                for a, first, last in zip(self._agents, self._start, self._end, strict=True)
            ]
        )
        scans = sum(a.metrics.scans_sent for a in self._agents)
        answered = sum(len(a.metrics.latencies) for a in self._agents)
        figures: dict[str, Any] = {
            "commands": int(ages.size),
            "answered_fraction": round(answered / scans, 4) if scans else None,
            "stale_fraction": round(float(np.mean(ages > max_command_age)), 4)
            if ages.size
            else None,
        }
        return figures | _percentiles_ms("rtt", ages, with_max=True)


def _timeouts(robots, since: float) -> dict[str, Any]:
    """Entries into stopped_timeout and the share of robot time spent stopped that way, from
    the states the agents applied (recorded by the simulated robots at every step)."""
    entries, stopped_s, total_s = 0, 0.0, 0.0
    for robot in robots:
        points = [p for p in robot.trajectory() if p.t >= since]
        for before, now in zip(points, points[1:], strict=False):
            dt = now.t - before.t
            total_s += dt
            if before.state == "stopped_timeout":
                stopped_s += dt
            elif now.state == "stopped_timeout":
                entries += 1
    return {
        "timeouts": entries,
        "timeout_time_fraction": round(stopped_s / total_s, 4) if total_s else None,
    }


def _sleep_with_progress(duration: float, size: int, agents: list) -> None:
    end = time.monotonic() + duration
    while (remaining := end - time.monotonic()) > 0:
        time.sleep(min(PROGRESS_S, remaining))
        accepted = sum(a.metrics.accepted for a in agents)
        _progress(f"{size} robot(s): {max(0.0, end - time.monotonic()):.0f} s left, {accepted} ok")


# -- the commands' traces ------------------------------------------------------------------------


class TraceCollector:
    """Subscribes to every robot's commands and keeps each trace while `recording`.

    The trace times are the edge host's wall clock; `_clock_offset` turns the robots'
    monotonic stamps into it (valid because robots and edge run on this one host).
    """

    def __init__(self, session):
        from common import keys

        self.recording = False
        self._clock_offset = time.time() - time.monotonic()
        self._samples: queue.SimpleQueue[tuple[float, bytes]] = queue.SimpleQueue()
        self._subscriber = session.declare_subscriber(
            keys.robot_wildcard(keys.Topic.CMD_VEL), self._on_command
        )

    def _on_command(self, sample) -> None:
        if self.recording:  # decoding waits for figures(): keep the callback short
            self._samples.put((time.time(), sample.payload.to_bytes()))

    def figures(self) -> dict[str, Any]:
        from common.codec import decode
        from common.messages import VelocityCommand

        spans: dict[str, list[float]] = defaultdict(list)
        while not self._samples.empty():
            arrived, payload = self._samples.get()
            command = decode(payload, VelocityCommand)
            trace = {entry.stage: entry for entry in command.trace}
            if tuple(trace) != STAGES:
                continue
            costmap, waypoint, inference = (trace[name] for name in STAGES)
            for name, entry in trace.items():
                spans[name].append(entry.t_out - entry.t_in)
            spans["hop_costmap_waypoint"].append(waypoint.t_in - costmap.t_out)
            spans["hop_waypoint_inference"].append(inference.t_in - waypoint.t_out)
            spans["edge_total"].append(inference.t_out - costmap.t_in)
            spans["robot_to_edge"].append(costmap.t_in - (command.stamp + self._clock_offset))
            spans["edge_to_robot"].append(arrived - inference.t_out)
        figures: dict[str, Any] = {"traces": len(spans["edge_total"])}
        for name, seconds in spans.items():
            figures |= _percentiles_ms(name, np.asarray(seconds))
        return figures


# -- the edge ------------------------------------------------------------------------------------


def _wait_for_inference(session, edge: PinnedEdge) -> None:
    """Block until the edge plans: its inference service or its workers announced themselves
    (a worker's instance is EDGE_INSTANCE-w<k>)."""
    from common import keys

    # The edge and the agents read SACP_KEY_PREFIX from the environment: so does this.
    selector = keys.service_alive_wildcard(prefix=keys.prefix_from_env())
    deadline = time.monotonic() + EDGE_START_TIMEOUT_S
    while time.monotonic() < deadline:
        edge.check_running()
        replies = session.liveliness().get(selector, timeout=1.0)
        tokens = [str(r.ok.key_expr).split("/")[-2:] for r in replies if r.ok is not None]
        if any(name in COMMANDING for name, instance in tokens if _of_edge(instance)):
            return
        time.sleep(0.2)
    raise TimeoutError(f"the edge's planner did not come up in {EDGE_START_TIMEOUT_S} s")


def _of_edge(instance: str) -> bool:
    return instance == EDGE_INSTANCE or instance.startswith(f"{EDGE_INSTANCE}-w")


def _edge_counters(session) -> dict[str, Any]:
    """What the edge itself dropped during the whole run, from its health."""
    from common import keys
    from sacplanner.commands.health import query_health

    answers = query_health(session, [], timeout_s=5.0, prefix=keys.prefix_from_env())
    ours = [h for key, h in answers.items() if _of_edge(key.split("/")[-1])]
    return {
        "edge_dropped_stale": sum(h.get("dropped_stale", 0) for h in ours),
        "edge_unpaired": sum(h.get("unpaired", 0) for h in ours),
        "edge_dropped_late": sum(h.get("dropped_late", 0) for h in ours if "dropped_late" in h),
    }


def _process_cpu_s(pid: int) -> float | None:
    """User + system CPU seconds of another process (Linux /proc; None elsewhere)."""
    try:
        with open(f"/proc/{pid}/stat") as stat:
            fields = stat.read().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


# -- the floor: bare Zenoh ------------------------------------------------------------------------


def _config_file(path: str | None) -> dict[str, str]:
    """The settings field of a link's config file, where it has one."""
    return {"config_file": path} if path else {}


def echo_floor(samples: int, link: Link) -> dict[str, Any]:
    """Round trip of a scan-sized payload between two Zenoh sessions over loopback on the
    link's protocol, with the commands' QoS: what no edge on this machine can beat."""
    import zenoh

    from common.codec import encode
    from common.config import ZenohSettings
    from common.transport import open_session, open_session_retrying

    endpoint = link.endpoint()
    payload = encode(_scan_like())
    qos = {"priority": zenoh.Priority.REAL_TIME, "express": True}
    echoes: queue.SimpleQueue[float] = queue.SimpleQueue()
    listening = ZenohSettings(listen=[endpoint], **_config_file(link.listen_config))
    dialling = ZenohSettings(listen=[], connect=[endpoint], **_config_file(link.connect_config))
    with (
        open_session(listening) as server,
        open_session_retrying(dialling, timeout_s=10) as client,
    ):
        server.declare_subscriber(
            f"{FLOOR_KEY}/ping", lambda s: server.put(f"{FLOOR_KEY}/pong", s.payload, **qos)
        )
        client.declare_subscriber(f"{FLOOR_KEY}/pong", lambda _: echoes.put(time.perf_counter()))
        ping = client.declare_publisher(f"{FLOOR_KEY}/ping", **qos)
        _first_echo(ping, payload, echoes)
        round_trips = []
        for _ in range(samples):
            sent = time.perf_counter()
            ping.put(payload)
            round_trips.append(echoes.get(timeout=5.0) - sent)
            time.sleep(0.002)  # not back to back: a tick's messages do not queue either
    return _percentiles_ms("floor", np.asarray(round_trips))


def _first_echo(ping, payload: bytes, echoes: queue.SimpleQueue, timeout_s: float = 10.0) -> None:
    """Ping until an echo comes back (both subscriptions are known), then drain stray echoes."""
    deadline = time.monotonic() + timeout_s
    while True:
        ping.put(payload)
        try:
            echoes.get(timeout=0.1)
            break
        except queue.Empty:
            if time.monotonic() > deadline:
                raise TimeoutError("no Zenoh echo between two local sessions") from None
    time.sleep(0.2)
    while not echoes.empty():
        echoes.get()


def _scan_like():
    from common.messages import LaserScan

    beams = 360
    increment = 2 * math.pi / beams
    return LaserScan(
        robot_id="r1",
        seq=0,
        stamp=0.0,
        angle_min=-math.pi,
        angle_max=math.pi - increment,
        angle_increment=increment,
        range_min=0.1,
        range_max=10.0,
        ranges=np.full(beams, 5.0, np.float32),
    )


# -- helpers -------------------------------------------------------------------------------------


def _percentiles_ms(name: str, seconds: np.ndarray, with_max: bool = False) -> dict[str, Any]:
    if seconds.size == 0:
        return {f"{name}_p50_ms": None, f"{name}_p99_ms": None}
    figures = percentiles_ms(seconds, (50, 99), with_max=with_max, digits=2)
    return {f"{name}_{key}_ms": value for key, value in figures.items()}


def _progress(message: str) -> None:
    print(f"[latency] {message}", file=sys.stderr, flush=True)
