"""Loopback networking helpers for tests."""

from __future__ import annotations

import socket


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def loopback_endpoint(port: int | None = None) -> str:
    """A Zenoh TCP endpoint on 127.0.0.1 (a free port unless given)."""
    return f"tcp/127.0.0.1:{free_tcp_port() if port is None else port}"
