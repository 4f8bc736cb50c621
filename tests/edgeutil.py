"""An edge (services.edge.run_edge) served from a thread for the length of a with-block."""

from __future__ import annotations

import threading
from collections.abc import Iterator, Sequence
from contextlib import contextmanager

from services.edge import EdgeSettings, run_edge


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
