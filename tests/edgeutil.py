"""An edge (services.edge.run_edge, or one pipeline worker: run_worker), or a Zenoh router,
served from a thread for the length of a with-block."""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager

from common.config import ZenohSettings
from common.transport import run_router
from services.edge import EdgeSettings, run_edge, run_worker


@contextmanager
def edge_in_thread(
    settings: EdgeSettings, only: Sequence[str] | None = None, wait_s: float = 8.0
) -> Iterator[None]:
    """Serve until the block ends; fails if the edge does not come up or does not stop."""
    with _serving(run_edge, (settings, only), "edge", wait_s):
        yield


@contextmanager
def worker_in_thread(settings: EdgeSettings, wait_s: float = 8.0) -> Iterator[None]:
    """One pipeline worker until the block ends, as edge_in_thread."""
    with _serving(run_worker, (settings, 1), "worker", wait_s):
        yield


@contextmanager
def router_in_thread(endpoint: str, wait_s: float = 8.0) -> Iterator[None]:
    """A Zenoh router listening on `endpoint` until the block ends, as edge_in_thread."""
    with _serving(run_router, (ZenohSettings(listen=[endpoint]),), "router", wait_s):
        yield


@contextmanager
def _serving(target: Callable[..., None], args: tuple, what: str, wait_s: float) -> Iterator[None]:
    """`target(*args, stop, ready)` in a thread for the length of the block."""
    stop, ready = threading.Event(), threading.Event()
    thread = threading.Thread(target=target, args=(*args, stop, ready))
    thread.start()
    try:
        assert ready.wait(wait_s), f"{what} did not come up"
        yield
    finally:
        stop.set()
        thread.join(wait_s)
    assert not thread.is_alive(), f"{what} did not shut down"
