"""Loopback networking helpers for tests."""

from __future__ import annotations

import os
import random
import re
import socket
import struct
import threading
import time

# Ports are drawn below the kernel's ephemeral range: a port the OS handed out with bind(0)
# can be handed out again, or taken as the local end of an outgoing connection, before the
# test listens on it; one below that range is only ever taken by someone who names it.
# Each xdist worker draws from its own share of the range, so two workers never pick alike.
PORT_RANGE = (20000, 32768)


def _ephemeral_low() -> int:
    try:
        with open("/proc/sys/net/ipv4/ip_local_port_range") as f:
            return int(f.read().split()[0])
    except (OSError, ValueError, IndexError):
        return 32768  # Linux's default


def _worker_share() -> range:
    low, high = PORT_RANGE[0], min(PORT_RANGE[1], _ephemeral_low())
    match = re.fullmatch(r"gw(\d+)", os.environ.get("PYTEST_XDIST_WORKER", ""))
    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    index = int(match.group(1)) if match else 0
    size = (high - low) // max(1, workers)
    return range(low + index * size, low + (index + 1) * size)


_rng = random.Random()


def _bindable(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        try:
            sock.bind(("127.0.0.1", port))
        except OSError:
            return False
        return True


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago, from this worker's share."""
    share = _worker_share()
    if len(share) >= 100:
        for _ in range(100):
            port = _rng.choice(share)
            if _bindable(port):
                return port
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:  # let the OS pick
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def loopback_endpoint(port: int | None = None) -> str:
    """A Zenoh TCP endpoint on 127.0.0.1 (a free port unless given)."""
    return f"tcp/127.0.0.1:{free_tcp_port() if port is None else port}"


class EchoServer:
    """A TCP server on 127.0.0.1 that sends back every byte it receives, from one thread per
    connection; the far end of a link under test."""

    def __init__(self) -> None:
        self._sock = socket.create_server(("127.0.0.1", 0))
        self.address: tuple[str, int] = self._sock.getsockname()[:2]
        self._threads: list[threading.Thread] = []
        self._accepting = threading.Thread(target=self._accept, daemon=True)
        self._accepting.start()

    def _accept(self) -> None:
        while True:
            try:
                conn, _ = self._sock.accept()
            except OSError:  # closed
                return
            thread = threading.Thread(target=self._echo, args=(conn,), daemon=True)
            thread.start()
            self._threads.append(thread)

    @staticmethod
    def _echo(conn: socket.socket) -> None:
        with conn:
            while data := conn.recv(65536):
                conn.sendall(data)

    def close(self) -> None:
        self._sock.close()

    def __enter__(self) -> EchoServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def ping(sock: socket.socket, payload_bytes: int = 8) -> tuple[float, float]:
    """Send one payload stamped with time.monotonic() and wait for its echo: (sent, received)."""
    sent = time.monotonic()
    message = struct.pack("<d", sent).ljust(payload_bytes, b"\0")
    sock.sendall(message)
    echoed = b""
    while len(echoed) < len(message):
        chunk = sock.recv(len(message) - len(echoed))
        if not chunk:
            raise ConnectionError("the echo closed the connection")
        echoed += chunk
    received = time.monotonic()
    assert struct.unpack("<d", echoed[:8])[0] == sent, "the echo is not this ping's"
    return sent, received
