"""An edge (services.edge.run_edge, or one pipeline worker: run_worker), or a Zenoh router,
served from a thread for the length of a with-block; a worker serving simulated robots."""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator, Sequence
from contextlib import ExitStack, contextmanager

from waiting import wait_for

from common.config import AgentZenohSettings, ZenohSettings
from common.transport import run_router
from robot_agent.agent import AgentSettings, RobotAgent
from services.edge import EdgeSettings, run_edge, run_worker
from sim.driver import SimWorld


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


@contextmanager
def served_sim_fleet(
    endpoint: str, instance: str, robots: Sequence[str], wait_s: float = 15.0
) -> Iterator[tuple[SimWorld, list[RobotAgent]]]:
    """One pipeline worker (SP planner) listening on `endpoint`, serving simulated `robots`
    in the open room, each through its agent; yields once every robot is being served."""
    settings = EdgeSettings(
        zenoh=ZenohSettings(listen=[endpoint]), instance=instance, planner="sp", extra_planners=[]
    )
    agent_settings = AgentSettings(
        zenoh=AgentZenohSettings(mode="client", connect=[endpoint]), connect_timeout_s=wait_s
    )
    with ExitStack() as stack:
        stack.enter_context(worker_in_thread(settings, wait_s=wait_s))
        sim = stack.enter_context(SimWorld.from_scenario("open", robot_ids=list(robots)))
        agents = [stack.enter_context(RobotAgent(r, sim.robot(r), agent_settings)) for r in robots]
        assert wait_for(lambda: all(a.metrics.accepted >= 3 for a in agents), wait_s), "not served"
        yield sim, agents
