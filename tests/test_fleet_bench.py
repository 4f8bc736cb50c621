"""`sacplanner bench fleet`: recorded ticks, the virtual fleet against a real edge, the bench's
output, and the fleet's round trips against real robot agents' on the same edge.

The edge is `sacplanner serve --planner sp` in a subprocess on a free loopback port (sp:
no torch to import); fleets are a few robots for a few seconds."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import ExitStack

import numpy as np
import pytest
from netutil import loopback_endpoint

from common.codec import decode
from common.config import AgentZenohSettings, ZenohSettings
from common.messages import LaserScan, Odometry
from common.transport import open_session_retrying, wait_until
from robot_agent.agent import AgentSettings, RobotAgent
from sacplanner.benchmarks.fleet_bench import (
    EXTRA_SIZE_KEYS,
    NOT_PLANNED,
    REQUIRED_SIZE_KEYS,
    TOP_KEYS,
    PinnedEdge,
    capacity_of,
    next_probe,
    passes,
    tree_cpu_s,
    wait_for_edge,
)
from sacplanner.benchmarks.fleet_load import EncodedTicks, VirtualFleet, plan_fleet
from sacplanner.benchmarks.latency_bench import _process_cpu_s
from services.sharding import owners
from sim.recording import ReplayDriver, load, load_or_record, record, save

pytestmark = pytest.mark.timeout(60)

RATE = 5.0
SOURCE = "c3"  # an 8 m straight run with a pedestrian
RECORD = {"planner": "sp", "max_time": 4.0}  # sp: recorded without torch
WAIT_S = 10.0


@pytest.fixture(scope="module")
def recording():
    return record(SOURCE, **RECORD)


@pytest.fixture(scope="module")
def edge() -> Iterator[str]:
    """A `sacplanner serve` edge on a free port, up and serving; its endpoint."""
    endpoint = loopback_endpoint()
    process = PinnedEdge(endpoint, ["--planner", "sp"])
    try:
        with open_session_retrying(_client(endpoint), timeout_s=WAIT_S) as session:
            wait_for_edge(session, process)
        yield endpoint
    finally:
        process.close()


def _client(endpoint: str) -> ZenohSettings:
    return ZenohSettings(listen=[], connect=[endpoint])


def test_recorded_ticks_are_valid_messages_and_replay_deterministically(recording, tmp_path):
    again = record(SOURCE, **RECORD)
    assert np.array_equal(recording.ranges, again.ranges)
    assert np.array_equal(recording.odom, again.odom)
    moved = np.hypot(*(recording.odom[-1, :2] - recording.odom[0, :2]))
    assert moved > 0.5, "the recorded robot drove"

    save(tmp_path / "ticks.npz", [recording])
    (loaded,) = load(tmp_path / "ticks.npz")
    assert loaded.geometry == recording.geometry and loaded.goal == recording.goal
    assert np.array_equal(loaded.ranges, recording.ranges, equal_nan=True)
    cached = load_or_record(tmp_path, (SOURCE,), **RECORD)  # recorded, then cached
    assert len(list(tmp_path.glob("ticks-*.npz"))) == 1
    assert np.array_equal(load_or_record(tmp_path, (SOURCE,), **RECORD)[0].odom, cached[0].odom)

    ticks = EncodedTicks.of(recording)
    first, second = plan_fleet([ticks], 4, RATE, seed=3), plan_fleet([ticks], 4, RATE, seed=3)
    other = plan_fleet([ticks], 4, RATE, seed=4)
    assert [(r.offset, r.phase_s) for r in first] == [(r.offset, r.phase_s) for r in second]
    assert [(r.offset, r.phase_s) for r in first] != [(r.offset, r.phase_s) for r in other]
    assert len({r.phase_s for r in first}) == 4, "each robot has its own phase"
    for robot, twin in zip(first, second, strict=True):
        for seq in (0, 1, len(recording) + 2):  # the last one after the recording wrapped
            stamp = 100.0 + seq * 0.2
            odom, scan = robot.payloads(seq, stamp)
            assert (odom, scan) == twin.payloads(seq, stamp)
            tick = robot.tick_of(seq)
            assert decode(scan, LaserScan) == recording.scan(tick, robot.robot_id, seq, stamp)
            assert decode(odom, Odometry) == recording.odometry(tick, robot.robot_id, seq, stamp)


def test_the_capacity_search_doubles_then_bisects_the_first_failure():
    def size(ok: bool) -> dict:
        return {"p99_ms": 10.0 if ok else 80.0, "answered_fraction": 1.0, "stale_fraction": 0.0}

    def capacity_found(true_capacity: int, first: list[int]) -> tuple[int, int]:
        measured = {n: size(n <= true_capacity) for n in first}
        while (n := next_probe(measured, max_robots=1000)) is not None:
            measured[n] = size(n <= true_capacity)
        return capacity_of(measured), len(measured)

    for true_capacity, first in ((137, [1, 10, 50, 100]), (3, [1, 10]), (0, [1])):
        found, probes = capacity_found(true_capacity, first)
        tolerance = max(1, math.floor(true_capacity * 0.05))
        assert true_capacity - tolerance <= found <= true_capacity
        assert probes <= len(first) + 2 * math.log2(max(2, true_capacity)) + 2
    assert capacity_found(5000, [1])[0] == 1000, "no further than max_robots"
    noisy = {10: size(True), 50: size(False), 100: size(True)}
    assert capacity_of(noisy) == 10, "a pass above a failure does not count"
    assert not passes({"p99_ms": 10.0, "answered_fraction": 0.98, "stale_fraction": 0.0})
    assert not passes({"p99_ms": 10.0, "answered_fraction": 1.0, "stale_fraction": 0.001})
    assert not passes({"p99_ms": None, "answered_fraction": 0.0, "stale_fraction": None})


def test_every_virtual_robot_gets_answers_whose_round_trips_it_measures(edge, recording):
    robots = plan_fleet([EncodedTicks.of(recording)], 3, RATE, seed=1)
    measured_s = 3.0
    with open_session_retrying(_client(edge), timeout_s=WAIT_S) as session:
        fleet = VirtualFleet(session, robots, RATE, max_ticks=200, planner="sp")
        with fleet:
            began = time.monotonic()
            assert wait_until(
                lambda: min(fleet.answered_per_robot(began - 1.0, math.inf)) > 0,
                time.monotonic() + WAIT_S,
            ), "every robot is answered once the edge knows it"
            start = time.monotonic()
            time.sleep(measured_s)
            end = time.monotonic()
            time.sleep(1.0)  # the last scans' answers
    window = fleet.window(start, end)
    assert min(fleet.answered_per_robot(start, end)) > 0
    expected = len(robots) * measured_s * RATE
    assert abs(window.scans - expected) <= len(robots) + 1, "each robot ticks at the rate"
    assert window.answered >= 0.9 * window.scans
    assert window.round_trips_s.size == window.answered
    assert np.all(window.round_trips_s > 0) and np.all(window.round_trips_s < 1.0)
    assert fleet.rejected == 0 and fleet.unmatched == 0 and window.refused_robots == 0
    assert {"costmap", "waypoint", "inference", "edge"} <= set(window.stages_s)
    assert np.median(window.stages_s["edge"]) < np.median(window.round_trips_s)


def test_refused_robots_are_counted_against_workers_that_admit_one_each(recording, monkeypatch):
    """`serve --workers 2` capped at one robot a worker, four virtual robots: one served by
    each worker that owns any, the rest refused; the edge's CPU is its process tree's, the
    workers' included."""
    monkeypatch.setenv("SACP_ADMISSION__MAX_ROBOTS", "1")
    endpoint = loopback_endpoint()
    process = PinnedEdge(endpoint, ["--planner", "sp", "--workers", "2", "--instance", "fleet"])
    robots = plan_fleet([EncodedTicks.of(recording)], 4, RATE, seed=5)
    served = len({owners(r.robot_id, ["fleet-w0", "fleet-w1"])[0] for r in robots})
    try:
        with open_session_retrying(_client(endpoint), timeout_s=WAIT_S) as session:
            wait_for_edge(session, process)
            with VirtualFleet(session, robots, RATE, max_ticks=200, planner="sp") as fleet:
                assert wait_until(
                    lambda: fleet.window(0.0, math.inf).refused_robots == 4 - served,
                    time.monotonic() + WAIT_S,
                )
                start = time.monotonic()
                time.sleep(2.0)
                end = time.monotonic()
                time.sleep(1.0)
        tree, alone = tree_cpu_s(process.pid), _process_cpu_s(process.pid)
    finally:
        process.close()
    window = fleet.window(start, end)
    assert window.refused_robots == 4 - served
    # Each refused scan is answered, with its refusal, well within the second the issue allows.
    assert len(window.refusals_s) >= 4 - served and np.all(window.refusals_s < 1.0)
    assert sum(n > 0 for n in fleet.answered_per_robot(start, end)) == served
    # The served answered (a loaded machine may drop a late few), the refused not.
    share = window.scans * served / 4
    assert 0.6 * share <= window.answered <= share + 2
    assert tree > alone, "the worker process's CPU is counted"


def test_the_fleets_round_trips_match_robot_agents_on_the_same_edge(edge, recording):
    """Two robot agents replaying the recording and two virtual robots replaying it too, at
    once, each robot at its own phase: same edge, same inputs, same load, so the medians
    differ only by what each client adds between its stamp and its send and between the
    answer and its timing."""
    robots = plan_fleet([EncodedTicks.of(recording)], 2, RATE, seed=2)
    settings = AgentSettings(
        zenoh=AgentZenohSettings(connect=[edge]),
        rate_hz=RATE,
        planner="sp",
        connect_timeout_s=WAIT_S,
    )
    with ExitStack() as stack:
        agents = [
            stack.enter_context(
                RobotAgent(f"r{i}", ReplayDriver(recording, RATE, 5 * i, phase), settings)
            )
            for i, phase in ((1, 0.05), (2, 0.15))  # out of phase, as the virtual robots
        ]
        session = stack.enter_context(open_session_retrying(_client(edge), timeout_s=WAIT_S))
        fleet = stack.enter_context(VirtualFleet(session, robots, RATE, 200, planner="sp"))
        assert wait_until(
            lambda: (
                all(a.metrics.accepted for a in agents)
                and min(fleet.answered_per_robot(0.0, math.inf)) > 0
            ),
            time.monotonic() + WAIT_S,
        )
        first = [len(a.metrics.latencies) for a in agents]
        start = time.monotonic()
        time.sleep(4.0)
        end = time.monotonic()
        agent_rtt = np.concatenate(
            [list(a.metrics.latencies)[n:] for a, n in zip(agents, first, strict=True)]
        )
        time.sleep(1.0)
    fleet_rtt = fleet.window(start, end).round_trips_s
    assert agent_rtt.size > 10 and fleet_rtt.size > 10
    ratio = np.median(fleet_rtt) / np.median(agent_rtt)
    assert 1 / 2 < ratio < 2, (np.median(fleet_rtt), np.median(agent_rtt))


def test_the_bench_writes_exactly_its_keys_and_measures_its_own_cpu(tmp_path):
    out, png = tmp_path / "fleet.json", tmp_path / "fleet.png"
    command = [sys.executable, "-m", "sacplanner.cli", "bench", "fleet", "--sizes", "1,2"]
    command += ["--duration", "2", "--warmup", "1.5", "--serve-args=--planner sp"]
    command += ["--planner", "sp", "--sources", SOURCE, "--record-planner", "sp"]
    command += ["--record-max-time", "4", "--cache", str(tmp_path / "cache")]
    command += ["--floor-samples", "50", "--json", str(out), "--png", str(png)]
    done = subprocess.run(command, capture_output=True, text=True, timeout=50)
    assert done.returncode == 0, done.stderr[-2000:]

    figures = json.loads(out.read_text())
    assert tuple(figures) == TOP_KEYS
    assert [size["robots"] for size in figures["sizes"]] == [1, 2]
    for size in figures["sizes"]:
        assert tuple(size) == (*REQUIRED_SIZE_KEYS, *EXTRA_SIZE_KEYS)
        assert size["rate_hz"] == 5.0 and size["refused_robots"] == 0
        assert 0 < size["p50_ms"] <= size["p99_ms"] and size["answered_fraction"] > 0.5
        assert 0 < size["generator_cpu_cores"] < size["edge_cpu_cores"]
        # The one worker's own account of the window: the ticks it planned (about one per
        # robot tick, never more than the robots sent) in batches of at least one.
        (worker,) = size["workers"]
        sent = size["robots"] * size["rate_hz"] * 2.0
        assert 0.5 * sent <= worker["planned"] <= sent + 2 * size["robots"]
        assert worker["mean_batch"] >= 1.0 and worker["cost_ms"] > 0
        # Of the ticks it did not plan, by reason: none refused within capacity.
        assert set(worker["not_planned"]) == set(NOT_PLANNED)
        assert worker["not_planned"]["refused"] == 0 and worker["not_planned"]["released"] == 0
    assert figures["floor_p50_ms"] > 0
    passing = [size["robots"] for size in figures["sizes"] if passes(size)]
    by_size = {size["robots"]: size for size in figures["sizes"]}
    assert figures["capacity_robots_per_core"] == capacity_of(by_size)  # one edge core
    assert set(passing) >= {n for n in by_size if n <= capacity_of(by_size)}
    machine = figures["machine"]
    assert machine["edge_cores"] == [0] and machine["cores"] >= 1
    if machine["cores"] > 1:
        assert not set(machine["generator_cores"]) & set(machine["edge_cores"])
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (tmp_path / "cache" / ".gitignore").read_text() == "*\n"
