"""``sacplanner bench fleet``: how many robots one edge serves, measured on the edge alone.

The edge is ``sacplanner serve`` (plus ``--serve-args``, e.g. ``"--workers 2"``) in a
subprocess on a free loopback port, pinned with ``taskset -c`` to ``--edge-cores``. The
robots are a virtual fleet (``fleet_load``) replaying ticks recorded from closed-loop runs
(``sim.recording``: C1-C4 and episodes of the training generator, cached under
``bench/cache/``), from one session and one timer thread of this process, pinned to the
other cores, so that what is measured is the edge's capacity and not the simulator's.

For each fleet size (a fresh edge each): after ``--warmup`` s, every scan sent within
``--duration`` s and its first answer: round trip p50 / p99 (arrival minus the echoed stamp,
on the robot clock, as the agent's watchdog judges it), the fraction of scans answered, the
fraction of answers older than the agent's ``max_command_age`` (stale), the robots the edge
refused, the edge's CPU (its whole process tree, from /proc) and the generator's own (this
process's CPU time over wall time), and each edge stage's time from the commands' traces.

A fleet passes when p99 <= 50 ms, answered >= 0.99 and nothing is stale. The capacity is the
largest passing size below the smallest failing one, per edge core; ``--find-capacity``
bisects for it (within ``--capacity-time``), otherwise it comes from the sizes measured. The
floor is the bare Zenoh echo of ``bench latency``, measured here before any pinning.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from contextlib import ExitStack
from pathlib import Path
from typing import Any

from common.host import cpu_model
from sacplanner.benchmarks.common import loopback_endpoint

DESCRIPTION = "virtual fleet vs one pinned `sacplanner serve`: round trip, answered, capacity"

P99_LIMIT_MS = 50.0
ANSWERED_MIN = 0.99
EDGE_START_TIMEOUT_S = 120.0  # importing torch and loading the policy on a busy machine
EDGE_SETTLE_S = 1.0  # the edge's service tokens unchanged this long: every worker is up
GRACE_S = 1.0  # answers to the window's last scans may still come this long after it
CAPACITY_RESOLUTION = 0.05  # bisection stops when the bracket is this narrow (relative)
DEFAULT_CACHE = Path("bench/cache")
REQUIRED_SIZE_KEYS = (
    "robots",
    "rate_hz",
    "p50_ms",
    "p99_ms",
    "answered_fraction",
    "stale_fraction",
    "refused_robots",
    "edge_cpu_cores",
)
EXTRA_SIZE_KEYS = (
    "refusal_p99_ms",
    "generator_cpu_cores",
    "generator_lag_p99_ms",
    "stage_ms",
    "workers",
)
TOP_KEYS = ("sizes", "capacity_robots_per_core", "floor_p50_ms", "machine")


def add_arguments(parser) -> None:
    from sim.recording import DEFAULT_PLANNER, DEFAULT_SOURCES

    parser.add_argument(
        "--sizes", type=_sizes, default=[1, 10, 50, 100], metavar="N,N,...", help="fleet sizes"
    )
    parser.add_argument("--rate", type=float, default=5.0, help="ticks per robot per second")
    parser.add_argument("--duration", type=float, default=20.0, help="measured seconds per size")
    parser.add_argument("--warmup", type=float, default=3.0, help="unmeasured seconds first")
    parser.add_argument(
        "--edge-cores", type=_cores, default=[0], metavar="C,C-C", help="cores of the edge"
    )
    parser.add_argument(
        "--serve-args",
        type=shlex.split,
        default=[],
        metavar='"ARGS"',
        help='extra `sacplanner serve` arguments, e.g. "--workers 2" or "--planner sp"',
    )
    parser.add_argument(
        "--planner", choices=("sac", "dwa", "sp"), default="sac", help="the robots' choice"
    )
    parser.add_argument("--png", type=Path, default=None, help="plot p50/p99/answered vs N")
    parser.add_argument(
        "--find-capacity", action="store_true", help="bisect for the largest passing fleet"
    )
    parser.add_argument(
        "--capacity-time", type=float, default=900.0, help="seconds the bisection may take"
    )
    parser.add_argument("--max-robots", type=int, default=2000, help="largest fleet probed")
    parser.add_argument(
        "--sources",
        type=lambda text: tuple(s for s in text.split(",") if s),
        default=DEFAULT_SOURCES,
        metavar="S,S,...",
        help="recorded runs: c1..c4, train:<family>[:<index>]",
    )
    parser.add_argument(
        "--record-planner", default=DEFAULT_PLANNER, help="planner driving the recorded runs"
    )
    parser.add_argument(
        "--record-max-time", type=float, default=60.0, help="longest recorded run, s"
    )
    parser.add_argument(
        "--cache", default=str(DEFAULT_CACHE), help='recordings cache folder ("" records anew)'
    )
    parser.add_argument("--seed", type=int, default=0, help="robots' recordings and phases")
    parser.add_argument("--floor-samples", type=int, default=300, help="Zenoh echo round trips")


def _sizes(text: str) -> list[int]:
    try:
        sizes = sorted({int(part) for part in text.split(",") if part.strip()})
    except ValueError:
        sizes = []
    if not sizes or sizes[0] < 1:
        raise argparse.ArgumentTypeError(f"fleet sizes must be positive integers, got {text!r}")
    return sizes


def _cores(text: str) -> list[int]:
    cores: set[int] = set()
    try:
        for part in text.split(","):
            first, _, last = part.partition("-")
            cores.update(range(int(first), int(last or first) + 1))
    except ValueError:
        cores = set()
    if not cores or min(cores) < 0:
        raise argparse.ArgumentTypeError(f"cores must be like 0 or 0,1 or 0-3, got {text!r}")
    return sorted(cores)


# -- the run -------------------------------------------------------------------------------------


def run(args) -> dict[str, Any]:
    from sacplanner.benchmarks.fleet_load import EncodedTicks
    from sacplanner.benchmarks.latency_bench import echo_floor
    from sacplanner.benchmarks.links import Link
    from sim.recording import load_or_record

    available = sorted(os.sched_getaffinity(0))
    if not set(args.edge_cores) <= set(available):
        raise SystemExit(f"--edge-cores {args.edge_cores} not all among this process's {available}")
    generator_cores = [c for c in available if c not in args.edge_cores]
    _progress(f"recordings {','.join(args.sources)} (cache {args.cache or 'off'})")
    recordings = load_or_record(
        Path(args.cache) if args.cache else None,
        tuple(args.sources),
        args.record_planner,
        args.record_max_time,
        args.seed,
    )
    ticks = [EncodedTicks.of(recording) for recording in recordings]
    _progress(f"{sum(len(t) for t in ticks)} ticks of {len(ticks)} runs; Zenoh echo floor")
    floor = echo_floor(args.floor_samples, Link("tcp"))["floor_p50_ms"]
    if generator_cores:
        pin_process(generator_cores)
    else:
        _progress("no core left for the generator: it shares the edge's")

    started = time.monotonic()
    measured = {size: measure(size, args, ticks) for size in args.sizes}
    if args.find_capacity:
        find_capacity(measured, args, ticks, deadline=started + args.capacity_time)
    capacity = capacity_of(measured)
    figures = {
        "sizes": [measured[size] for size in sorted(measured)],
        "capacity_robots_per_core": round(capacity / len(args.edge_cores), 2),
        "floor_p50_ms": floor,
        "machine": {
            "cpu": cpu_model(),
            "cores": os.cpu_count(),
            "edge_cores": list(args.edge_cores),
            "generator_cores": generator_cores or list(args.edge_cores),
        },
    }
    if args.png is not None:
        write_png(args.png, figures)
    return figures


def measure(size: int, args, ticks: list) -> dict[str, Any]:
    """One fleet size against a fresh edge: its figures (REQUIRED_SIZE_KEYS, EXTRA_SIZE_KEYS)."""
    from common.config import ZenohSettings
    from common.transport import open_session_retrying
    from robot_agent.watchdog import DEFAULT_MAX_COMMAND_AGE
    from sacplanner.benchmarks.fleet_load import START_DELAY_S, VirtualFleet, plan_fleet

    endpoint = loopback_endpoint()
    robots = plan_fleet(ticks, size, args.rate, args.seed)
    max_ticks = math.ceil((START_DELAY_S + args.warmup + args.duration + GRACE_S) * args.rate) + 2
    with ExitStack() as stack:
        edge = PinnedEdge(endpoint, args.serve_args, args.edge_cores)
        stack.callback(edge.close)
        session = stack.enter_context(
            open_session_retrying(ZenohSettings(listen=[], connect=[endpoint]), timeout_s=30)
        )
        wait_for_edge(session, edge)
        fleet = VirtualFleet(session, robots, args.rate, max_ticks, planner=args.planner)
        stack.callback(fleet.stop)
        fleet.start()
        _progress(f"{size} robot(s): warming up {args.warmup} s, then {args.duration} s")
        time.sleep(START_DELAY_S + args.warmup)
        start, own_start, edge_start = time.monotonic(), time.process_time(), tree_cpu_s(edge.pid)
        workers_before = worker_healths(session)
        time.sleep(args.duration)
        end, own_end, edge_end = time.monotonic(), time.process_time(), tree_cpu_s(edge.pid)
        workers = worker_figures(workers_before, worker_healths(session))
        edge.check_running()
        time.sleep(GRACE_S)
        fleet.stop()
        window = fleet.window(start, end)
    wall = end - start
    figures = window.figures(DEFAULT_MAX_COMMAND_AGE)
    result = {
        "robots": size,
        "rate_hz": args.rate,
        "p50_ms": figures["p50_ms"],
        "p99_ms": figures["p99_ms"],
        "answered_fraction": figures["answered_fraction"],
        "stale_fraction": figures["stale_fraction"],
        "refused_robots": figures["refused_robots"],
        "edge_cpu_cores": round((edge_end - edge_start) / wall, 3),
        "refusal_p99_ms": figures["refusal_p99_ms"],
        "generator_cpu_cores": round((own_end - own_start) / wall, 3),
        "generator_lag_p99_ms": figures["generator_lag_p99_ms"],
        "stage_ms": figures["stage_ms"],
        "workers": workers,
    }
    _progress(
        f"{size} robot(s): p50 {result['p50_ms']} ms, p99 {result['p99_ms']} ms, answered "
        f"{result['answered_fraction']}, stale {result['stale_fraction']}, edge "
        f"{result['edge_cpu_cores']} cores, generator {result['generator_cpu_cores']} cores"
    )
    return result


def worker_healths(session) -> dict[str, dict[str, Any]]:
    """The health answer of every pipeline worker of the edge, by instance."""
    from sacplanner.commands.health import query_health
    from services.sharding import WORKER_SERVICE

    answers = query_health(session, [WORKER_SERVICE], timeout_s=3.0)
    return {key: h for key, h in answers.items() if h.get("service") == WORKER_SERVICE}


# A worker's counts of the ticks it did not plan (services.worker), shown per window: where
# the unanswered ticks of a fleet went.
NOT_PLANNED = (
    "dropped_stale",
    "dropped_late",
    "unpaired",
    "refused",
    "refused_unheard",
    "released",
)


def worker_figures(before: dict[str, dict], after: dict[str, dict]) -> list[dict[str, Any]]:
    """What each worker did in the window: ticks planned, their mean batch, the ticks it did
    not plan by reason (`NOT_PLANNED`), and what its admission measured at the end (wall
    time per tick, capacity, robots admitted)."""
    figures = []
    for key in sorted(after):
        now, then = after[key], before.get(key, {})
        batches = now.get("batches", 0) - then.get("batches", 0)
        planned = now.get("planned", 0) - then.get("planned", 0)
        admission = now.get("admission", {})
        figures.append(
            {
                "instance": now.get("instance"),
                "planned": planned,
                "mean_batch": round(planned / batches, 2) if batches else None,
                "not_planned": {
                    reason: now.get(reason, 0) - then.get(reason, 0) for reason in NOT_PLANNED
                },
                "cost_ms": admission.get("cost_ms"),
                "capacity": admission.get("capacity"),
                "admitted": admission.get("admitted"),
            }
        )
    return figures


# -- capacity ------------------------------------------------------------------------------------


def passes(size: dict[str, Any]) -> bool:
    """The fleet is served: p99 <= 50 ms, answered >= 0.99, no stale command."""
    p99, answered, stale = size["p99_ms"], size["answered_fraction"], size["stale_fraction"]
    return (
        p99 is not None
        and p99 <= P99_LIMIT_MS
        and answered is not None
        and answered >= ANSWERED_MIN
        and stale == 0
    )


def bracket(measured: dict[int, dict[str, Any]]) -> tuple[int, int | None]:
    """(largest passing size below the smallest failing one or 0, smallest failing or None)."""
    failing = [n for n, size in measured.items() if not passes(size)]
    high = min(failing) if failing else None
    below = [n for n, size in measured.items() if passes(size) and (high is None or n < high)]
    return (max(below) if below else 0), high


def capacity_of(measured: dict[int, dict[str, Any]]) -> int:
    return bracket(measured)[0]


def next_probe(measured: dict[int, dict[str, Any]], max_robots: int) -> int | None:
    """The next size to measure for the capacity, or None once it is known: double while
    every size passes (up to `max_robots`), then halve the bracket until it is narrower than
    CAPACITY_RESOLUTION of its low end (or one robot)."""
    low, high = bracket(measured)
    if high is None:
        size = min(max_robots, max(1, 2 * low))
    elif high - low <= max(1, math.floor(low * CAPACITY_RESOLUTION)):
        return None
    else:
        size = (low + high) // 2
    return None if size in measured else size


def find_capacity(measured: dict, args, ticks: list, deadline: float) -> None:
    """Measure `next_probe` sizes into `measured` while a probe as long as the longest so
    far still ends before `deadline`."""
    longest = 0.0
    while (size := next_probe(measured, args.max_robots)) is not None:
        if time.monotonic() + longest > deadline:
            _progress(f"capacity search out of time before {size} robot(s)")
            return
        began = time.monotonic()
        measured[size] = measure(size, args, ticks)
        longest = max(longest, time.monotonic() - began)


# -- the edge ------------------------------------------------------------------------------------


class PinnedEdge:
    """`sacplanner serve` on `endpoint` with `extra` arguments, pinned to `cores` (None: not
    pinned), `env` added to its environment; in its own process group, so its workers go
    with it; stderr kept for errors."""

    def __init__(
        self,
        endpoint: str,
        extra: list[str],
        cores: list[int] | None = None,
        env: dict[str, str] | None = None,
    ):
        command = [sys.executable, "-m", "sacplanner.cli", "serve", "--listen", endpoint, *extra]
        if cores is not None:
            taskset = shutil.which("taskset")
            if taskset is None:
                raise SystemExit("taskset (util-linux) is needed to pin the edge")
            command = [taskset, "-c", ",".join(map(str, cores)), *command]
        self._log = tempfile.TemporaryFile("w+")  # noqa: SIM115 - closed by close()
        self._process = subprocess.Popen(
            command,
            stdout=subprocess.DEVNULL,
            stderr=self._log,
            start_new_session=True,
            env=None if env is None else {**os.environ, **env},
        )
        self.pid = self._process.pid  # taskset execs the edge: the same process

    def check_running(self) -> None:
        if self._process.poll() is not None:
            self._log.seek(0)
            tail = self._log.read()[-2000:]
            raise RuntimeError(f"the edge exited with {self._process.returncode}:\n{tail}")

    def close(self) -> None:
        if self._process.poll() is None:
            self._process.send_signal(signal.SIGINT)  # a clean shutdown undeclares its tokens
            try:
                self._process.wait(15)
            except subprocess.TimeoutExpired:
                os.killpg(self._process.pid, signal.SIGKILL)
                self._process.wait()
        self._log.close()


def wait_for_edge(session, edge: PinnedEdge) -> None:
    """Block until the edge's services have announced themselves and no more are coming
    (their tokens unchanged for EDGE_SETTLE_S: all the workers of `--workers N` are up)."""
    from common import keys

    selector = keys.service_alive_wildcard()
    deadline = time.monotonic() + EDGE_START_TIMEOUT_S
    seen: frozenset[str] = frozenset()
    since = time.monotonic()
    while time.monotonic() < deadline:
        edge.check_running()
        replies = session.liveliness().get(selector, timeout=1.0)
        now = frozenset(str(r.ok.key_expr) for r in replies if r.ok is not None)
        if now != seen:
            seen, since = now, time.monotonic()
        elif seen and time.monotonic() - since >= EDGE_SETTLE_S:
            return
        time.sleep(0.2)
    raise TimeoutError(f"the edge's services did not come up in {EDGE_START_TIMEOUT_S} s")


def tree_cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process and all its descendants, the reaped ones
    included (Linux /proc)."""
    clock = os.sysconf("SC_CLK_TCK")
    stats: dict[int, list[str]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as stat:
                    stats[int(entry)] = stat.read().rsplit(")", 1)[1].split()
            except OSError:  # gone meanwhile
                continue
    children: dict[int, list[int]] = {}
    for child, fields in stats.items():
        children.setdefault(int(fields[1]), []).append(child)
    total, todo = 0, [pid]
    while todo:
        current = todo.pop()
        fields = stats.get(current)
        if fields is None:
            continue
        # utime, stime, and cutime, cstime: children that exited and were waited for
        total += sum(int(fields[i]) for i in (11, 12, 13, 14))
        todo.extend(children.get(current, ()))
    return total / clock


def pin_process(cores: list[int]) -> None:
    """Every thread of this process, and those it starts later, on `cores`."""
    for tid in os.listdir("/proc/self/task"):
        try:
            os.sched_setaffinity(int(tid), cores)
        except OSError:  # a thread that ended meanwhile
            continue


# -- output --------------------------------------------------------------------------------------


def flat_figures(figures: dict[str, Any]) -> dict[str, Any]:
    """The figures one per line, for the terminal."""
    flat: dict[str, Any] = {
        "capacity_robots_per_core": figures["capacity_robots_per_core"],
        "floor_p50_ms": figures["floor_p50_ms"],
    }
    flat |= {f"machine_{key}": value for key, value in figures["machine"].items()}
    for size in figures["sizes"]:
        n = size["robots"]
        flat |= {f"n{n}_{key}": size[key] for key in (*REQUIRED_SIZE_KEYS[1:], *EXTRA_SIZE_KEYS)}
    return flat


def write_json(path: Path, figures: dict[str, Any]) -> None:
    """The figures exactly as they are (TOP_KEYS), no envelope."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(figures, indent=2) + "\n")


def write_png(path: Path, figures: dict[str, Any]) -> None:
    """Round trip p50 / p99 (log scale) and the answered fraction against the fleet size."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sizes = figures["sizes"]
    robots = [s["robots"] for s in sizes]

    def series(key: str) -> list[float]:
        return [math.nan if s[key] is None else s[key] for s in sizes]

    fig, ax = plt.subplots(figsize=(7.5, 4.5))
    ax.plot(robots, series("p50_ms"), "o-", label="round trip p50")
    ax.plot(robots, series("p99_ms"), "s-", label="round trip p99")
    ax.axhline(P99_LIMIT_MS, color="grey", ls="--", lw=1, label=f"p99 limit {P99_LIMIT_MS:g} ms")
    ax.axhline(figures["floor_p50_ms"], color="grey", ls=":", lw=1, label="Zenoh echo p50")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xticks(robots, [str(n) for n in robots])
    ax.minorticks_off()
    ax.set_xlabel("robots")
    ax.set_ylabel("round trip, ms")
    right = ax.twinx()
    right.plot(robots, series("answered_fraction"), "^-", color="tab:green", label="answered")
    right.set_ylim(0.0, 1.2)  # 1.0 stays clear of the 50-ms line
    right.set_ylabel("answered fraction")
    lines = ax.get_legend_handles_labels()
    more = right.get_legend_handles_labels()
    ax.legend(
        lines[0] + more[0],
        lines[1] + more[1],
        loc="upper center",
        bbox_to_anchor=(0.5, -0.14),  # below the axes: clear of every point
        ncol=3,
        fontsize=8,
    )
    rate = sizes[0]["rate_hz"] if sizes else None
    cores = figures["machine"]["edge_cores"]
    ax.set_title(
        f"bench fleet: {rate} Hz, edge on core(s) {cores}; "
        f"capacity {figures['capacity_robots_per_core']} robots/core",
        fontsize=9,
    )
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _progress(message: str) -> None:
    print(f"[fleet] {message}", file=sys.stderr, flush=True)
