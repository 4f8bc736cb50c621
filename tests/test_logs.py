"""Log lines: JSON objects one a line, text as before, repeated warnings throttled with a
count; and a real command (`sacplanner --log-format json router`) writing JSON lines."""

from __future__ import annotations

import io
import json
import logging
import select
import signal
import subprocess
import sys

import pytest
from netutil import loopback_endpoint

from common.logs import RepeatThrottle, setup_logging

KEYS = {"time", "level", "process", "robot_id", "event", "fields"}


@pytest.fixture
def restore_logging():
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    yield
    for handler in list(root.handlers):
        root.removeHandler(handler)
    for handler in handlers:
        root.addHandler(handler)
    root.setLevel(level)


def _lines(stream: io.StringIO) -> list[dict]:
    return [json.loads(line) for line in stream.getvalue().splitlines()]


def test_json_lines_parse_one_a_line_with_their_fields(restore_logging):
    out = io.StringIO()
    setup_logging(logging.INFO, "json", process="agent", stream=out)
    log = logging.getLogger("robot_agent.agent")
    log.info("plain %s", "message")
    log.info(
        "robot r1: idle -> driving",
        extra={"robot_id": "r1", "event": "state", "fields": {"from": "idle", "to": "driving"}},
    )
    try:
        raise RuntimeError("boom")
    except RuntimeError:
        log.exception("failed")
    log.debug("not written at INFO")
    lines = _lines(out)
    assert len(lines) == 3
    assert all(set(line) == KEYS for line in lines)
    plain, state, failed = lines
    assert plain["event"] == "plain message" and plain["robot_id"] is None
    assert plain["process"] == "agent" and plain["level"] == "info"
    assert plain["time"].endswith("+00:00")
    assert state["event"] == "state" and state["robot_id"] == "r1"
    assert state["fields"] == {
        "logger": "robot_agent.agent",
        "message": "robot r1: idle -> driving",
        "from": "idle",
        "to": "driving",
    }
    assert failed["level"] == "error" and "RuntimeError: boom" in failed["fields"]["exception"]


def test_repeated_warnings_are_written_once_a_period_with_the_count_left_out():
    now = [0.0]
    throttle = RepeatThrottle(period_s=1.0, clock=lambda: now[0])

    def record(msg: str, level: int = logging.WARNING, robot: str | None = "r1", args=("a",)):
        rec = logging.LogRecord("x", level, __file__, 1, msg, args, None)
        if robot:
            rec.robot_id = robot
        return rec

    assert throttle.filter(record("dropped %s"))
    assert not any(throttle.filter(record("dropped %s")) for _ in range(5))
    assert throttle.filter(record("dropped %s", robot="r2"))  # another robot: its own
    assert throttle.filter(record("other %s"))  # another message: its own
    assert throttle.filter(record("dropped %s", robot=None, args=("b",)))  # another subject
    assert all(throttle.filter(record("dropped %s", logging.INFO)) for _ in range(3))
    now[0] = 1.5
    again = record("dropped %s")
    assert throttle.filter(again)
    assert again.repeated == 5
    now[0] = 3.0
    quiet = record("dropped %s")
    assert throttle.filter(quiet) and not hasattr(quiet, "repeated")


def test_text_lines_say_how_many_repeats_were_left_out(restore_logging):
    out = io.StringIO()
    setup_logging(logging.INFO, "text", stream=out)
    log = logging.getLogger("flood")
    for _ in range(4):
        log.warning("late command")
    lines = out.getvalue().splitlines()
    assert len(lines) == 1 and lines[0].endswith("WARNING flood: late command")


def test_an_unknown_log_format_is_refused(restore_logging):
    with pytest.raises(ValueError, match="log format 'xml'"):
        setup_logging(log_format="xml", stream=io.StringIO())


@pytest.mark.timeout(60)
def test_a_command_logs_json_lines_that_parse_line_by_line():
    proc = subprocess.Popen(
        [sys.executable, "-m", "sacplanner.cli", "--log-format", "json", "router",
         "--listen", loopback_endpoint()],
        stderr=subprocess.PIPE,
        stdout=subprocess.DEVNULL,
        text=True,
    )  # fmt: skip
    try:
        ready, _, _ = select.select([proc.stderr], [], [], 30.0)  # its first line: listening
        first = proc.stderr.readline() if ready else ""
    finally:
        proc.send_signal(signal.SIGINT)
        _, rest = proc.communicate(timeout=20)
    lines = [line for line in (first + rest).splitlines() if line.strip()]
    assert lines, "the router logged nothing"
    parsed = [json.loads(line) for line in lines]  # every line is one JSON object
    assert all(set(entry) == KEYS and entry["process"] == "router" for entry in parsed)
    assert any("listening" in entry["event"] for entry in parsed)
