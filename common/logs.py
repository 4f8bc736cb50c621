"""Log set-up of every process: today's text lines, or one JSON object a line.

JSON lines carry ``time`` (UTC, ISO 8601), ``level``, ``process``, ``robot_id`` (from the
record's ``extra``, else null), ``event`` (the record's ``extra`` event name, else its
message) and ``fields`` (the logger, the message when an event name was given, the
record's ``extra`` fields, an exception's traceback, the count of repeats left out).

Repeated warnings are throttled: the same warning (logger, message template, robot_id and
event when given, and the first argument: most often whom it is about) is written at most
once per `THROTTLE_S`; the next one written says how many were left out.
The format is also read from SACP_LOG_FORMAT, so the processes a command starts (pipeline
workers) log as it does.
"""

from __future__ import annotations

import json
import logging
import os
import sys
import threading
import time
from datetime import UTC, datetime
from typing import Any, TextIO

LOG_FORMATS = ("text", "json")
FORMAT_VARIABLE = "SACP_LOG_FORMAT"
THROTTLE_S = 1.0
HANDLER_NAME = "sacplanner"
TEXT_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"
PROCESS_TEXT_FORMAT = "%(asctime)s %(levelname)s %(processName)s %(name)s: %(message)s"


class RepeatThrottle(logging.Filter):
    """Lets the same warning (or worse) through once per `period_s`; counts the rest and
    sets `record.repeated` on the next one let through."""

    def __init__(self, period_s: float = THROTTLE_S, clock=time.monotonic) -> None:
        super().__init__()
        self.period_s = period_s
        self.clock = clock
        self._lock = threading.Lock()
        self._last: dict[tuple, tuple[float, int]] = {}  # key -> (written at, left out since)

    def filter(self, record: logging.LogRecord) -> bool:
        if record.levelno < logging.WARNING:
            return True
        subject = record.args[0] if isinstance(record.args, tuple) and record.args else None
        key = (
            record.name,
            str(record.msg),
            getattr(record, "robot_id", None),
            getattr(record, "event", None),
            str(subject),
        )
        now = self.clock()
        with self._lock:
            written_at, left_out = self._last.get(key, (-float("inf"), 0))
            if now - written_at < self.period_s:
                self._last[key] = (written_at, left_out + 1)
                return False
            self._last[key] = (now, 0)
        if left_out:
            record.repeated = left_out
        return True


class TextFormatter(logging.Formatter):
    """Today's text line, with the repeats left out appended."""

    def __init__(self, fmt: str = TEXT_FORMAT) -> None:
        super().__init__(fmt)

    def format(self, record: logging.LogRecord) -> str:
        line = super().format(record)
        repeated = getattr(record, "repeated", 0)
        return f"{line} [{repeated} more like it left out]" if repeated else line


class JsonFormatter(logging.Formatter):
    """One JSON object a line (see the module's docstring for its keys)."""

    def __init__(self, process: str | None = None) -> None:
        super().__init__()
        self.process = process

    def format(self, record: logging.LogRecord) -> str:
        message = record.getMessage()
        event = getattr(record, "event", None)
        fields: dict[str, Any] = {"logger": record.name}
        if event is not None:
            fields["message"] = message
        fields.update(getattr(record, "fields", None) or {})
        if getattr(record, "repeated", 0):
            fields["repeated"] = record.repeated
        if record.exc_info:
            fields["exception"] = self.formatException(record.exc_info)
        entry = {
            "time": datetime.fromtimestamp(record.created, UTC).isoformat(timespec="milliseconds"),
            "level": record.levelname.lower(),
            "process": self.process or record.processName,
            "robot_id": getattr(record, "robot_id", None),
            "event": event or message,
            "fields": fields,
        }
        return json.dumps(entry, default=str)


class _StderrHandler(logging.StreamHandler):
    """Writes to whatever `sys.stderr` is when a record comes, not the one at set-up (a
    thread that logs after a test swapped or closed its stderr writes to the current one)."""

    def __init__(self) -> None:
        super().__init__(sys.stderr)

    @property
    def stream(self) -> TextIO:
        return sys.stderr

    @stream.setter
    def stream(self, _value: TextIO) -> None:
        pass  # always the current sys.stderr


def setup_logging(
    level: int = logging.INFO,
    log_format: str | None = None,
    process: str | None = None,
    stream: TextIO | None = None,
    text_format: str = TEXT_FORMAT,
) -> logging.Handler:
    """Give the root logger one handler (replacing the one set up before) writing
    `log_format` ("text" or "json"; default SACP_LOG_FORMAT, else text) to `stream`
    (stderr), repeats throttled. `process` names the process in JSON lines (default: its
    multiprocessing name)."""
    log_format = log_format or os.environ.get(FORMAT_VARIABLE) or "text"
    if log_format not in LOG_FORMATS:
        raise ValueError(f"log format {log_format!r}: choose from {', '.join(LOG_FORMATS)}")
    handler = logging.StreamHandler(stream) if stream is not None else _StderrHandler()
    handler.setFormatter(
        JsonFormatter(process) if log_format == "json" else TextFormatter(text_format)
    )
    handler.addFilter(RepeatThrottle())
    handler.set_name(HANDLER_NAME)
    root = logging.getLogger()
    for old in [h for h in root.handlers if h.get_name() == HANDLER_NAME]:
        root.removeHandler(old)  # set up again: ours replaced, others' (pytest's) kept
    root.addHandler(handler)
    root.setLevel(level)
    return handler
