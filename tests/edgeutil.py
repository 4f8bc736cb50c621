"""An edge (services.edge.run_edge, or one pipeline worker: run_worker) served from a thread
for the length of a with-block."""

from __future__ import annotations

import threading
from collections.abc import Iterator, Sequence
from contextlib import contextmanager

from services.edge import EdgeSettings, run_edge, run_worker


@contextmanager
def edge_in_thread(
    settings: EdgeSettings, only: Sequence[str] | None = None, wait_s: float = 8.0
) -> Iterator[None]:
    """Serve until the block ends; fails if the edge does not come up or does not stop."""
    stop, ready = threading.Event(), threading.Event()
    thread = threading.Thread(target=run_edge, args=(settings, only, stop, ready))
    thread.start()
    try:
        assert ready.wait(wait_s), "edge did not come up"
        yield
    finally:
        stop.set()
        thread.join(wait_s)
    assert not thread.is_alive(), "edge did not shut down"


@contextmanager
def worker_in_thread(settings: EdgeSettings, wait_s: float = 8.0) -> Iterator[None]:
    """One pipeline worker until the block ends, as edge_in_thread."""
    stop, ready = threading.Event(), threading.Event()
    thread = threading.Thread(target=run_worker, args=(settings, 1, stop, ready))
    thread.start()
    try:
        assert ready.wait(wait_s), "worker did not come up"
        yield
    finally:
        stop.set()
        thread.join(wait_s)
    assert not thread.is_alive(), "worker did not shut down"
