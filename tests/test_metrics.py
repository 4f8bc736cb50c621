"""Prometheus metrics of a serving edge and its robot, scraped over HTTP on loopback: one
pipeline worker (real Zenoh), one simulated robot with its agent, a malformed payload."""

from __future__ import annotations

import urllib.request
from contextlib import ExitStack

import pytest
from edgeutil import worker_in_thread
from netutil import free_tcp_port, loopback_endpoint
from prometheus_client.parser import text_string_to_metric_families
from waiting import wait_for

from common import keys
from common.config import AgentZenohSettings, ZenohSettings
from common.metrics import MetricsSettings, metrics_endpoint
from common.transport import open_session_retrying
from robot_agent.agent import AgentSettings, RobotAgent
from services.edge import EdgeSettings
from sim.driver import SimWorld

WAIT_S = 15.0
INSTANCE = "metrics-test"


def scrape(port: int) -> dict[tuple[str, frozenset], float]:
    """Every sample of http://127.0.0.1:port/metrics, by (name, labels)."""
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as reply:
        text = reply.read().decode()
    return {
        (s.name, frozenset(s.labels.items())): s.value
        for family in text_string_to_metric_families(text)
        for s in family.samples
    }


def value(samples: dict, name: str, **labels: str) -> float:
    """The sample `name` whose labels include `labels` (0 when there is none)."""
    wanted = set(labels.items())
    found = [v for (n, ls), v in samples.items() if n == name and wanted <= ls]
    assert len(found) <= 1, f"{name} {labels} matches {len(found)} samples"
    return found[0] if found else 0.0


@pytest.mark.timeout(90)
def test_a_serving_worker_and_its_robot_expose_histograms_and_counters():
    endpoint = loopback_endpoint()
    port = free_tcp_port()
    worker_instance = f"{INSTANCE}-w0"
    settings = EdgeSettings(
        zenoh=ZenohSettings(listen=[endpoint]),
        instance=worker_instance,
        planner="sp",
        extra_planners=[],
        metrics=MetricsSettings(port=port),
    )
    agent_settings = AgentSettings(
        zenoh=AgentZenohSettings(mode="client", connect=[endpoint]), connect_timeout_s=WAIT_S
    )
    with ExitStack() as stack:
        stack.enter_context(worker_in_thread(settings, wait_s=WAIT_S))
        sim = stack.enter_context(SimWorld.from_scenario("open", robots=1))
        agent = stack.enter_context(RobotAgent("r1", sim.robot("r1"), agent_settings))
        assert wait_for(lambda: agent.metrics.accepted >= 5, WAIT_S), "r1 is not served"
        first = scrape(port)
        trips = value(first, "sacp_agent_round_trip_seconds_count", robot="r1")
        assert trips >= 5
        assert value(first, "sacp_stage_seconds_count", stage="inference") >= 5
        assert value(first, "sacp_hop_seconds_count", hop="costmap->waypoint") >= 5
        batches = value(first, "sacp_worker_batch_size_count", service_instance=worker_instance)
        assert batches >= 5
        assert value(first, "sacp_service_serving", service_instance=worker_instance) == 1.0
        assert value(first, "sacp_service_robots", service_instance=worker_instance) == 1.0
        assert value(first, "sacp_agent_watchdog_state", robot="r1", state="driving") == 1.0
        assert value(first, "sacp_agent_commands_accepted_total", robot="r1") >= 5
        assert value(first, "sacp_agent_watchdog_seconds_total", robot="r1", state="driving") > 0

        # A malformed goal of an alive robot: counted by topic and field, nothing else lost.
        bad = stack.enter_context(
            open_session_retrying(
                ZenohSettings(mode="client", listen=[], connect=[endpoint]), timeout_s=WAIT_S
            )
        )
        token = bad.liveliness().declare_token(keys.robot_alive_key("r9"))

        def rejected() -> float:
            bad.put(keys.robot_key("r9", keys.Topic.GOAL), b"\xc1 not msgpack")
            samples = scrape(port)
            return value(
                samples,
                "sacp_service_rejected_total",
                service_instance=worker_instance,
                topic="goal",
            )

        assert wait_for(lambda: rejected() >= 1, 10, 0.3)
        accepted = agent.metrics.accepted
        assert wait_for(lambda: agent.metrics.accepted >= accepted + 5, WAIT_S)
        later = scrape(port)
        assert value(later, "sacp_agent_round_trip_seconds_count", robot="r1") > trips
        assert (
            value(later, "sacp_worker_batch_size_count", service_instance=worker_instance) > batches
        )
        del token
    # The worker closed: its figures leave the endpoint with it (no stale services).
    with metrics_endpoint(MetricsSettings(port=0)) as own_port:
        assert own_port is not None
        assert (
            value(scrape(own_port), "sacp_service_serving", service_instance=worker_instance) == 0.0
        )


def test_a_taken_metrics_port_fails_at_start():
    with (
        metrics_endpoint(MetricsSettings(port=0)) as port,
        pytest.raises(OSError),
        metrics_endpoint(MetricsSettings(port=port)),
    ):
        pass


def test_the_endpoint_is_off_without_a_port():
    with metrics_endpoint(MetricsSettings()) as port:
        assert port is None


def test_each_worker_of_serve_gets_its_own_metrics_port():
    from services.supervisor import worker_settings

    settings = EdgeSettings(metrics=MetricsSettings(port=9464, addr="0.0.0.0"))
    ports = [worker_settings(settings, k).metrics for k in range(3)]
    assert [m.port for m in ports] == [9464, 9465, 9466]
    assert {m.addr for m in ports} == {"0.0.0.0"}
    assert worker_settings(EdgeSettings(), 1).metrics.port is None  # off stays off
