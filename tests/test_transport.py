"""Zenoh sessions on loopback: pub/sub, query, liveliness, client mode, the Python router."""

from __future__ import annotations

import json
import queue
import threading
import time
from pathlib import Path

import pytest
import zenoh
from netutil import loopback_endpoint

from common import keys
from common.config import (
    EDGE_ENDPOINT,
    EDGE_TX_QUEUE_BATCHES,
    AgentZenohSettings,
    ZenohSettings,
)
from common.transport import (
    ZENOH_PRIORITIES,
    agent_default,
    config_mode,
    connect_endpoints,
    is_connected,
    make_config,
    open_session,
    open_session_retrying,
    run_router,
    wait_until,
)

WAIT_S = 5.0


def _edge(endpoint: str) -> ZenohSettings:
    return ZenohSettings(listen=[endpoint])


def _agent(endpoint: str, mode: str = "peer") -> ZenohSettings:
    return ZenohSettings(mode=mode, listen=[], connect=[endpoint])


def _deadline() -> float:
    return time.monotonic() + WAIT_S


def _received(samples: queue.Queue):
    return samples.get(timeout=WAIT_S)


def test_put_reaches_a_subscriber_on_the_other_session():
    endpoint = loopback_endpoint()
    samples: queue.Queue[zenoh.Sample] = queue.Queue()
    with (
        open_session(_edge(endpoint)) as edge,
        open_session_retrying(_agent(endpoint), timeout_s=WAIT_S, interval_s=0.1) as robot,
    ):
        edge.declare_subscriber("sacp/robot/*/scan", samples.put)
        publisher = robot.declare_publisher(
            "sacp/robot/r1/scan",
            priority=zenoh.Priority.REAL_TIME,
            express=True,
            congestion_control=zenoh.CongestionControl.DROP,
        )
        assert wait_until(lambda: publisher.matching_status.matching, _deadline())
        publisher.put(b"scan-bytes")
        sample = _received(samples)
        assert str(sample.key_expr) == "sacp/robot/r1/scan"
        assert sample.payload.to_bytes() == b"scan-bytes"
        assert sample.priority == zenoh.Priority.REAL_TIME


def test_get_is_answered_by_a_queryable_on_the_other_session():
    endpoint = loopback_endpoint()
    health_key = keys.service_health_key("costmap", "0")

    def answer(query: zenoh.Query) -> None:
        # Reply on the queryable's own key: the query's may be a wildcard.
        query.reply(health_key, b"ok:" + query.payload.to_bytes())

    with (
        open_session(_edge(endpoint)) as edge,
        open_session_retrying(_agent(endpoint), timeout_s=WAIT_S, interval_s=0.1) as robot,
    ):
        edge.declare_queryable(health_key, answer)
        # A querier only reports matching queryables that cover its whole key, so wait on
        # the exact key, then query with a wildcard like a health monitor would.
        querier = robot.declare_querier(health_key)
        assert wait_until(lambda: querier.matching_status.matching, _deadline())
        replies = list(robot.get(keys.service_health_wildcard(), payload=b"ping", timeout=WAIT_S))
        assert len(replies) == 1
        assert replies[0].ok.payload.to_bytes() == b"ok:ping"
        assert str(replies[0].ok.key_expr) == health_key


def test_liveliness_token_appears_and_disappears_when_its_session_closes():
    endpoint = loopback_endpoint()
    changes: queue.Queue[zenoh.Sample] = queue.Queue()
    with open_session(_edge(endpoint)) as edge:
        edge.liveliness().declare_subscriber("sacp/alive/robot/*", changes.put, history=True)
        with open_session_retrying(_agent(endpoint), timeout_s=WAIT_S, interval_s=0.1) as robot:
            robot.liveliness().declare_token("sacp/alive/robot/r9")
            appeared = _received(changes)
            assert (appeared.kind, str(appeared.key_expr)) == (
                zenoh.SampleKind.PUT,
                "sacp/alive/robot/r9",
            )
        gone = _received(changes)
        assert (gone.kind, str(gone.key_expr)) == (zenoh.SampleKind.DELETE, "sacp/alive/robot/r9")


def test_client_mode_without_endpoints_is_a_clear_error():
    with pytest.raises(ValueError, match="client mode needs at least one connect endpoint"):
        make_config(ZenohSettings(mode="client"))
    with pytest.raises(ValueError, match="client mode"), open_session(ZenohSettings(mode="client")):
        pass


@pytest.mark.parametrize("mode", ["peer", "client"])
def test_agent_waits_for_an_edge_that_comes_up_later(mode):
    endpoint = loopback_endpoint()
    edge_up = threading.Event()
    stop_edge = threading.Event()

    def start_edge_late() -> None:
        time.sleep(0.5)
        with open_session(_edge(endpoint)):
            edge_up.set()
            stop_edge.wait(WAIT_S)

    edge = threading.Thread(target=start_edge_late)
    edge.start()
    try:
        with open_session_retrying(
            _agent(endpoint, mode), timeout_s=WAIT_S, interval_s=0.1
        ) as robot:
            assert edge_up.is_set()
            assert is_connected(robot)
    finally:
        stop_edge.set()
        edge.join(WAIT_S)


@pytest.mark.parametrize("mode", ["peer", "client"])
def test_retrying_gives_up_with_timeout_error_when_no_edge_appears(mode):
    started = time.monotonic()
    with (
        pytest.raises(TimeoutError),
        open_session_retrying(_agent(loopback_endpoint(), mode), timeout_s=0.6, interval_s=0.1),
    ):
        pass
    assert time.monotonic() - started < 3.0


def test_python_router_relays_between_two_clients():
    endpoint = loopback_endpoint()
    stop, ready = threading.Event(), threading.Event()
    router = threading.Thread(target=run_router, args=(_edge(endpoint), stop, ready))
    router.start()
    try:
        assert ready.wait(WAIT_S)
        samples: queue.Queue[zenoh.Sample] = queue.Queue()
        client = _agent(endpoint, "client")
        with (
            open_session_retrying(client, timeout_s=WAIT_S) as robot,
            open_session_retrying(client, timeout_s=WAIT_S) as service,
        ):
            assert robot.info.routers_zid() and service.info.routers_zid()
            service.declare_subscriber("sacp/robot/r1/odom", samples.put)
            publisher = robot.declare_publisher("sacp/robot/r1/odom")
            assert wait_until(lambda: publisher.matching_status.matching, _deadline())
            publisher.put(b"odom-bytes")
            assert _received(samples).payload.to_bytes() == b"odom-bytes"
    finally:
        stop.set()
        router.join(WAIT_S)
    assert not router.is_alive()


def test_default_settings_are_the_zero_configuration_edge_and_agent():
    edge = make_config(ZenohSettings())
    assert config_mode(edge) == "peer"
    assert connect_endpoints(edge) == []
    assert '"enabled":false' in edge.get_json("scouting/multicast").replace(" ", "")
    agent_settings = agent_default()
    assert isinstance(agent_settings, AgentZenohSettings)
    agent = make_config(agent_settings)
    assert connect_endpoints(agent) == [EDGE_ENDPOINT]
    assert agent.get_json("listen/endpoints").replace(" ", "") == "[]"


def _tx_queue_sizes(config) -> dict[str, int]:
    return json.loads(config.get_json("transport/link/tx/queue/size"))


def test_an_edge_session_queues_more_batches_than_zenohs_default_and_a_robot_does_not(tmp_path):
    zenohs_default = _tx_queue_sizes(zenoh.Config())
    assert set(zenohs_default) == set(ZENOH_PRIORITIES)
    edge = _tx_queue_sizes(make_config(ZenohSettings()))
    assert edge == dict.fromkeys(ZENOH_PRIORITIES, EDGE_TX_QUEUE_BATCHES)
    assert all(n < EDGE_TX_QUEUE_BATCHES for n in zenohs_default.values())
    assert _tx_queue_sizes(make_config(agent_default())) == zenohs_default
    # Over a config file, only when given (the file is the base).
    config_file = tmp_path / "zenoh.json5"
    config_file.write_text('{ mode: "peer" }')
    assert _tx_queue_sizes(make_config(ZenohSettings(config_file=str(config_file)))) == (
        zenohs_default
    )
    given = ZenohSettings(config_file=str(config_file), tx_queue_batches=4)
    assert _tx_queue_sizes(make_config(given)) == dict.fromkeys(ZENOH_PRIORITIES, 4)
    with pytest.raises(ValueError, match="less than or equal to 16"):
        ZenohSettings(tx_queue_batches=17)


def test_environment_overrides_endpoints(monkeypatch):
    monkeypatch.setenv("SACP_ZENOH__MODE", "client")
    monkeypatch.setenv("SACP_ZENOH__CONNECT", "tcp/10.0.0.2:7447, tcp/10.0.0.3:7447")
    settings = agent_default()
    assert settings.mode == "client"
    assert connect_endpoints(make_config(settings)) == ["tcp/10.0.0.2:7447", "tcp/10.0.0.3:7447"]
    monkeypatch.setenv("SACP_ZENOH__LISTEN", "not-an-endpoint")
    with pytest.raises(ValueError, match="not <proto>/<address>"):
        ZenohSettings()


def test_config_file_is_the_base_and_explicit_settings_go_on_top(tmp_path: Path):
    config_file = tmp_path / "zenoh.json5"
    config_file.write_text(
        '{ mode: "client", // a router elsewhere\n'
        '  connect: { endpoints: ["tcp/192.0.2.1:7447"] } }'
    )
    from_file = make_config(ZenohSettings(config_file=str(config_file)))
    assert config_mode(from_file) == "client"
    assert connect_endpoints(from_file) == ["tcp/192.0.2.1:7447"]
    overridden = make_config(
        ZenohSettings(config_file=str(config_file), connect=["tcp/192.0.2.9:7447"])
    )
    assert connect_endpoints(overridden) == ["tcp/192.0.2.9:7447"]
    empty_client = tmp_path / "client.json5"
    empty_client.write_text('{ mode: "client" }')
    with pytest.raises(ValueError, match="client mode"):
        make_config(ZenohSettings(config_file=str(empty_client)))
