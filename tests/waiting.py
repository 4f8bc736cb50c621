"""Waiting on a condition in tests, instead of sleeping a fixed time."""

from __future__ import annotations

import time
from collections.abc import Callable


def wait_for(cond: Callable[[], object], timeout: float, period: float = 0.02) -> bool:
    """Poll `cond` until it is true or `timeout` s have passed; its last value, as a bool."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(period)
    return bool(cond())
