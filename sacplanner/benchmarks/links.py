"""The Zenoh link protocols a benchmark compares: plain tcp/, and tls/ and quic/ with mutual
TLS as the secure deployment runs them (deploy/zenoh/make-certs.sh's certificates, made for
the run in a temporary folder).

A `Link` gives each side of a benchmark its endpoint and Zenoh config file: the listening
side (the edge, the floor's echo server) with the router's certificate, the dialling side
(robots, observers) with a client certificate. Only the link section is in those files:
mode, endpoints and everything else stay the benchmark's own.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from sacplanner.benchmarks.common import loopback_endpoint

PROTOCOLS = ("tcp", "tls", "quic")
MAKE_CERTS = Path(__file__).resolve().parents[2] / "deploy" / "zenoh" / "make-certs.sh"
CLIENT_NAME = "sim"  # every dialling side holds the simulated fleet's certificate


@dataclass(frozen=True)
class Link:
    protocol: str
    listen_config: str | None = None  # Zenoh config file of the listening side
    connect_config: str | None = None  # ... of the dialling side

    def endpoint(self) -> str:
        """A free loopback endpoint of this protocol (quic: the same number, over UDP)."""
        return loopback_endpoint().replace("tcp/", f"{self.protocol}/", 1)


def parse_protocols(text: str) -> list[str]:
    """`tcp,tls,quic` -> the list; ValueError naming what is unknown or repeated."""
    names = [part.strip() for part in text.split(",") if part.strip()]
    unknown = [name for name in names if name not in PROTOCOLS]
    if not names or unknown or len(set(names)) != len(names):
        raise ValueError(f"transports are some of {', '.join(PROTOCOLS)}, once each: {text!r}")
    return names


@contextmanager
def links(protocols: list[str]) -> Iterator[dict[str, Link]]:
    """A `Link` per protocol; the certificates (when a secure one is asked) live as long as
    the block."""
    if protocols == ["tcp"]:
        yield {"tcp": Link("tcp")}
        return
    with tempfile.TemporaryDirectory(prefix="sacp-links-") as folder:
        tls = _make_certificates(Path(folder))
        listen, connect = _tls_config(tls, "router"), _tls_config(tls, CLIENT_NAME)
        (Path(folder) / "listen.json5").write_text(json.dumps(listen))
        (Path(folder) / "connect.json5").write_text(json.dumps(connect))
        yield {
            name: Link(name)
            if name == "tcp"
            else Link(name, f"{folder}/listen.json5", f"{folder}/connect.json5")
            for name in protocols
        }


def _make_certificates(folder: Path) -> Path:
    if not MAKE_CERTS.is_file() or shutil.which("openssl") is None:
        raise SystemExit(
            f"tls and quic need {MAKE_CERTS} (a source checkout) and openssl for certificates"
        )
    result = subprocess.run(
        ["bash", str(MAKE_CERTS), "-o", str(folder), "-m", str(folder / "tls"), "r1"],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    if result.returncode != 0:
        raise SystemExit(f"make-certs.sh failed: {result.stderr}")
    return folder / "tls"


def _tls_config(tls: Path, name: str) -> dict:
    """Mutual TLS with certificate `name`, for either side of a link."""
    own = {"certificate": str(tls / f"{name}.crt"), "private_key": str(tls / f"{name}.key")}
    section = {
        "root_ca_certificate": str(tls / "ca.crt"),
        "enable_mtls": True,
        "verify_name_on_connect": True,
        **{f"{side}_{key}": value for side in ("listen", "connect") for key, value in own.items()},
    }
    return {"transport": {"link": {"tls": section}}}
