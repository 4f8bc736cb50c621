"""Settings shared by every process: pydantic-settings models read from `SACP_*` variables.

Each service defines its own model inheriting `SacpSettings` and nests a
`ZenohSettings` as its `zenoh` field (`Field(default_factory=ZenohSettings)`),
so `SACP_ZENOH__CONNECT` means the same thing everywhere, whether read by
`ZenohSettings()` alone or through a service's settings.
"""

from __future__ import annotations

import json
import re
from typing import Annotated, Any, Literal

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

EDGE_ENDPOINT = "tcp/127.0.0.1:7447"
EDGE_TX_QUEUE_BATCHES = 16  # Zenoh's largest: a busy edge's sending threads fall behind in bursts

_ENDPOINT = re.compile(r"^[a-z][a-z0-9+-]*/\S+$")  # <proto>/<address>[?...][#...]

# NoDecode: a list arrives from the environment as "a,b" or '["a","b"]', parsed below.
Endpoints = Annotated[list[str], NoDecode]


class SacpSettings(BaseSettings):
    """Base of every settings model: `SACP_` variables, `__` between nested fields."""

    model_config = SettingsConfigDict(env_prefix="SACP_", env_nested_delimiter="__")


class ZenohSettings(SacpSettings):
    """How a process joins the Zenoh network. Defaults are the edge's zero-configuration ones."""

    model_config = SettingsConfigDict(env_prefix="SACP_ZENOH__")

    mode: Literal["peer", "client", "router"] = Field(
        default="peer",
        description="Zenoh node kind: peer (embedded, default), client (through a router) "
        "or router.",
    )
    listen: Endpoints = Field(
        default_factory=lambda: [EDGE_ENDPOINT],
        description="Endpoints to listen on, as <proto>/<address>; comma-separated in env vars.",
    )
    connect: Endpoints = Field(
        default_factory=list,
        description="Endpoints to connect to (a router or an edge peer); required in client mode.",
    )
    multicast_scouting: bool = Field(
        default=False,
        description="Discover peers by UDP multicast; off so nothing leaves the configured links.",
    )
    config_file: str | None = Field(
        default=None,
        description="Full Zenoh JSON5 config file; settings given explicitly are applied on top.",
    )
    tx_queue_batches: int | None = Field(
        default=EDGE_TX_QUEUE_BATCHES,
        ge=1,
        le=16,
        description="Batches each priority's transmit queue holds (None: Zenoh's default, 2). "
        "A sample that finds its queue full waits 1 ms, then is dropped: on an edge box whose "
        "cores are all busy, Zenoh's sending thread can wait longer than that for a core, and "
        "with 2 batches 1-2% of the ticks and commands were lost (docs/results.md).",
    )

    @field_validator("listen", "connect", mode="before")
    @classmethod
    def _split_endpoint_list(cls, value: Any) -> Any:
        if isinstance(value, str):
            text = value.strip()
            if text.startswith("["):
                return json.loads(text)
            return [part.strip() for part in text.split(",") if part.strip()]
        return value

    @field_validator("listen", "connect")
    @classmethod
    def _check_endpoints(cls, endpoints: list[str]) -> list[str]:
        for endpoint in endpoints:
            if not _ENDPOINT.fullmatch(endpoint):
                raise ValueError(
                    f"endpoint {endpoint!r} is not <proto>/<address>, e.g. {EDGE_ENDPOINT}"
                )
        return endpoints


class AgentZenohSettings(ZenohSettings):
    """Robot-agent defaults: connect to the edge on this machine, listen nowhere.

    Peer mode, so the session opens while the edge is still down and Zenoh
    keeps connecting; `SACP_ZENOH__*` variables still override every field.
    Zenoh's own transmit queues: on a congested radio link a deeper queue would only
    hold old scans back.
    """

    tx_queue_batches: int | None = Field(
        default=None,
        ge=1,
        le=16,
        description="Batches each priority's transmit queue holds (None: Zenoh's default, 2).",
    )

    listen: Endpoints = Field(
        default_factory=list,
        description="Endpoints to listen on: none by default, a robot only dials out.",
    )
    connect: Endpoints = Field(
        default_factory=lambda: [EDGE_ENDPOINT],
        description="Edge (or router) endpoints to connect to; comma-separated in env vars.",
    )
