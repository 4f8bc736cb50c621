"""Zenoh session factory: embedded peer (edge default), client, or a Python router.

Edge services listen (`ZenohSettings()`); robot agents dial out
(`agent_default()`) and wait for the edge with `open_session_retrying`.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import zenoh

from common.config import AgentZenohSettings, ZenohSettings

log = logging.getLogger(__name__)

_POLL_S = 0.02


def agent_default() -> ZenohSettings:
    """Robot-agent settings: peer, connect to the edge on tcp/127.0.0.1:7447, no listen.

    `SACP_ZENOH__*` variables still override each field.
    """
    return AgentZenohSettings()


def make_config(settings: ZenohSettings) -> zenoh.Config:
    """Build the Zenoh config of `settings`.

    Without a config file: Zenoh's defaults plus every setting (multicast
    scouting off, gossip on). With one: the file, plus only the settings that
    were given explicitly (arguments or SACP_ZENOH__* variables), so defaults
    do not clobber the file. Client mode without any connect endpoint raises
    ValueError rather than failing later with a bare Zenoh error.
    """
    if settings.config_file:
        config = zenoh.Config.from_file(settings.config_file)
        applied = settings.model_fields_set
    else:
        config = zenoh.Config()
        _insert(config, "scouting/gossip/enabled", True)  # peers learn of each other over links
        applied = set(type(settings).model_fields)
    if "mode" in applied:
        _insert(config, "mode", settings.mode)
    if "listen" in applied:
        _insert(config, "listen/endpoints", settings.listen)
    if "connect" in applied:
        _insert(config, "connect/endpoints", settings.connect)
    if "multicast_scouting" in applied:
        _insert(config, "scouting/multicast/enabled", settings.multicast_scouting)
    if "tx_queue_batches" in applied and settings.tx_queue_batches is not None:
        for priority in ZENOH_PRIORITIES:
            _insert(config, f"transport/link/tx/queue/size/{priority}", settings.tx_queue_batches)

    mode = config_mode(config)
    if mode == "client" and not connect_endpoints(config):
        raise ValueError(
            "Zenoh client mode needs at least one connect endpoint (a router or an edge peer): "
            "set connect=[...] or SACP_ZENOH__CONNECT=tcp/<host>:7447"
        )
    return config


# The transmit queues of a Zenoh link, one per priority (its config's names).
ZENOH_PRIORITIES = (
    "control",
    "real_time",
    "interactive_high",
    "interactive_low",
    "data_high",
    "data",
    "data_low",
    "background",
)


def config_mode(config: zenoh.Config) -> str:
    """The mode a config opens in (Zenoh's default is peer)."""
    return json.loads(config.get_json("mode")) or "peer"


def connect_endpoints(config: zenoh.Config) -> list[str]:
    """The connect endpoints a config uses in its own mode."""
    endpoints = json.loads(config.get_json("connect/endpoints")) or []
    if isinstance(endpoints, dict):  # Zenoh allows per-mode lists
        endpoints = endpoints.get(config_mode(config)) or []
    return list(endpoints)


@contextmanager
def open_session(settings: ZenohSettings) -> Iterator[zenoh.Session]:
    """Open a session now (client mode raises zenoh.ZError if nobody listens); closed on exit."""
    session = zenoh.open(make_config(settings))
    try:
        yield session
    finally:
        session.close()


@contextmanager
def open_session_retrying(
    settings: ZenohSettings, timeout_s: float = 30.0, interval_s: float = 0.5
) -> Iterator[zenoh.Session]:
    """Open a session and wait until it reaches someone it connects to; closed on exit.

    Client mode: `zenoh.open` fails while nobody listens, so it is retried every
    `interval_s`. Peer mode: `zenoh.open` returns even when the endpoints are
    down and Zenoh keeps dialling; we wait until a peer or router is linked.
    Zenoh's own reconnect period is set to `interval_s`, so a robot also finds
    a restarted edge that quickly. With no connect endpoint, nothing to wait for.
    Raises TimeoutError after `timeout_s`.
    """
    config = make_config(settings)
    period_ms = max(1, round(interval_s * 1000))
    _insert(
        config,
        "connect/retry",
        {"period_init_ms": period_ms, "period_max_ms": period_ms, "period_increase_factor": 1},
    )
    deadline = time.monotonic() + timeout_s
    session = _open_before(config, deadline, interval_s)
    try:
        if connect_endpoints(config) and not wait_until(lambda: is_connected(session), deadline):
            raise TimeoutError(
                f"no Zenoh peer or router reached at {connect_endpoints(config)} in {timeout_s} s"
            )
        yield session
    finally:
        session.close()


def is_connected(session: zenoh.Session) -> bool:
    """Whether the session has a live link to at least one peer or router."""
    info = session.info
    return bool(info.routers_zid()) or bool(info.peers_zid())


def wait_until(condition: Callable[[], bool], deadline: float) -> bool:
    """Poll `condition` until it holds or `deadline` (time.monotonic()) passes."""
    while not condition():
        if time.monotonic() >= deadline:
            return False
        time.sleep(_POLL_S)
    return True


def run_router(
    settings: ZenohSettings,
    stop: threading.Event | None = None,
    ready: threading.Event | None = None,
) -> None:
    """Run a Zenoh router in this process until `stop` is set (forever if None).

    The settings' listen/connect endpoints are used with the mode forced to
    router, so no `zenohd` binary is needed. `ready` is set once it listens.
    """
    router_settings = settings.model_copy(update={"mode": "router"})
    with open_session(router_settings) as session:
        log.info("zenoh router %s listening on %s", session.zid(), router_settings.listen)
        if ready is not None:
            ready.set()
        (stop or threading.Event()).wait()


def _open_before(config: zenoh.Config, deadline: float, interval_s: float) -> zenoh.Session:
    while True:
        try:
            return zenoh.open(config)
        except zenoh.ZError as err:  # client mode with nobody listening yet
            if time.monotonic() + interval_s >= deadline:
                raise TimeoutError(f"Zenoh session could not be opened: {err}") from err
            log.debug("zenoh open failed, retrying in %.2f s: %s", interval_s, err)
            time.sleep(interval_s)


def _insert(config: zenoh.Config, key: str, value: Any) -> None:
    config.insert_json5(key, json.dumps(value))
