"""The impaired link (sacplanner.link): its due-time model, and what a ping of timestamps
through the real proxy measures (delay, jitter, loss as retransmission, partitions,
bandwidth), within the stated tolerances.

Tolerances: nothing may arrive earlier than the link says (1 ms for clock rounding); lateness
is bounded loosely (scheduling on a shared 2-core machine), with medians and counts rather
than single worst cases."""

from __future__ import annotations

import signal
import socket
import struct
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from netutil import EchoServer, free_tcp_port, ping

from sacplanner.cli import main
from sacplanner.link.impairment import ImpairedPath, Impairment
from sacplanner.link.proxy import ImpairedLink, parse_address

pytestmark = pytest.mark.timeout(30)

EARLY_S = 0.001  # a chunk may come this much before its due time (clock rounding)
LATE_S = 0.015  # and, at the median, this much after it (scheduling)


def _connect(link: ImpairedLink) -> socket.socket:
    sock = socket.create_connection(link.address, timeout=10)
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return sock


def _round_trip(sock: socket.socket, payload_bytes: int = 8) -> float:
    sent, received = ping(sock, payload_bytes)
    return received - sent


# -- the model ------------------------------------------------------------------------------------


def test_jitter_is_uniform_around_the_delay():
    path = ImpairedPath(Impairment(delay_s=0.08, jitter_s=0.03), np.random.default_rng(1))
    arrivals = np.arange(5000) * 1.0  # far apart: order never holds one back
    delays = np.array([path.due(t, 100) for t in arrivals]) - arrivals
    assert delays.min() >= 0.05 and delays.max() <= 0.11
    assert abs(delays.mean() - 0.08) < 0.002
    assert abs(delays.std() - 0.03 / np.sqrt(3)) < 0.002  # a uniform's spread, not a normal's
    assert np.histogram(delays, bins=6)[0].min() > 0.8 * 5000 / 6  # flat


def test_a_lost_chunk_comes_one_retransmission_timeout_later_per_lost_try():
    imp = Impairment(delay_s=0.01, loss=0.2, rto_s=0.2)
    path = ImpairedPath(imp, np.random.default_rng(2))
    arrivals = np.arange(5000) * 10.0  # far apart: no chunk holds back another
    extra = (np.array([path.due(t, 100) for t in arrivals]) - arrivals - imp.delay_s) / imp.rto_s
    tries = np.round(extra)
    assert np.allclose(extra, tries)  # whole timeouts, nothing else
    assert 0.18 <= np.mean(tries >= 1) <= 0.22  # lost once
    assert 0.03 <= np.mean(tries >= 2) <= 0.05  # and again: 0.2 * 0.2
    assert path.retransmissions == int(tries.sum())


def test_a_lost_chunk_holds_back_the_ones_behind_it():
    path = ImpairedPath(Impairment(loss=0.3, rto_s=0.2), np.random.default_rng(3))
    arrivals = np.arange(2000) * 0.05  # closer than the timeout
    due = np.array([path.due(t, 100) for t in arrivals])
    assert np.all(np.diff(due) >= 0)  # in order, as TCP delivers
    held = due - arrivals
    lost = np.flatnonzero(held >= 0.2 - 1e-9)
    after = lost[lost + 1 < len(due)] + 1
    assert np.all(due[after] >= due[after - 1])
    assert np.any(held[after] > 0.0) and np.any(held[after] % 0.2 > 1e-6)  # waited, not lost


def test_partitions_hold_everything_sent_or_arriving_while_down():
    imp = Impairment(delay_s=0.05, partition_s=2.0, partition_every_s=10.0)
    path = ImpairedPath(imp, np.random.default_rng(3))
    assert [imp.is_down(t) for t in (0.0, 7.99, 8.0, 9.99, 10.0, 18.5)] == [
        False,
        False,
        True,
        True,
        False,
        True,
    ]
    assert path.due(7.0, 10) == pytest.approx(7.05)
    assert path.due(8.5, 10) == pytest.approx(10.05)  # sent while down: when it is back
    assert path.due(17.97, 10) == pytest.approx(20.0)  # arrives into the outage: at its end
    assert path.held_by_partition == 2


def test_the_bandwidth_cap_queues_chunks_one_after_another():
    path = ImpairedPath(Impairment(bandwidth_bps=1e6), np.random.default_rng(4))
    due = [path.due(0.0, 12_500) for _ in range(4)]  # 0.1 s each at 1 Mbit/s
    assert due == pytest.approx([0.1, 0.2, 0.3, 0.4])
    assert path.due(1.0, 125) == pytest.approx(1.001)  # the queue drained meanwhile


@pytest.mark.parametrize(
    "fields",
    [
        {"loss": 1.0},
        {"loss": -0.1},
        {"delay_s": -0.01},
        {"jitter_s": float("nan")},
        {"rto_s": 0.0},
        {"bandwidth_bps": 0.0},
        {"partition_s": 2.0, "partition_every_s": 2.0},
    ],
)
def test_impossible_impairments_are_refused(fields):
    with pytest.raises(ValueError):
        Impairment(**fields)


def test_addresses_are_host_port_or_a_zenoh_endpoint():
    assert parse_address("127.0.0.1:7447") == ("127.0.0.1", 7447)
    assert parse_address("tcp/10.0.0.2:7448") == ("10.0.0.2", 7448)
    for bad in ("7447", "host:", "udp/host:7447x", "host:99999"):
        with pytest.raises(ValueError):
            parse_address(bad)


# -- measured through the proxy -------------------------------------------------------------------


def test_a_ping_through_the_link_takes_both_directions_delays_and_their_jitter():
    up = Impairment(delay_s=0.03, jitter_s=0.01)
    down = Impairment(delay_s=0.01)
    with EchoServer() as echo, ImpairedLink(echo.address, up, down) as link, _connect(link) as s:
        rtts = []
        for _ in range(40):
            sent, received = ping(s)
            rtts.append(received - sent)
            time.sleep(0.005)
    rtts = np.array(rtts)
    assert rtts.min() >= 0.03 - EARLY_S  # 20..40 ms up, 10 ms down
    assert 0.03 <= np.median(rtts) <= 0.05 + LATE_S
    assert rtts.max() - rtts.min() >= 0.008  # the uplink's 20 ms spread shows
    assert link.stats()["uplink"]["chunks"] == 40 and link.stats()["connections"] == 1


def test_lost_pings_arrive_one_retransmission_timeout_late_and_intact():
    up = Impairment(delay_s=0.005, loss=0.3, rto_s=0.06)
    with (
        EchoServer() as echo,
        ImpairedLink(echo.address, up, Impairment()) as link,
        _connect(link) as s,
    ):
        rtts = np.array([_round_trip(s, 64) for _ in range(60)])
    late = rtts >= 0.005 + 0.06 - EARLY_S
    assert rtts.min() >= 0.005 - EARLY_S
    assert 0.12 <= late.mean() <= 0.5  # 0.3 expected
    assert np.median(rtts[~late]) <= 0.005 + LATE_S  # the others were not held
    assert link.stats()["uplink"]["retransmissions"] >= late.sum()


def test_nothing_crosses_a_partition_and_what_waited_comes_right_after():
    imp = Impairment(partition_s=0.4, partition_every_s=1.2)  # down 0.8-1.2 s, 2.0-2.4 s
    with EchoServer() as echo, ImpairedLink(echo.address, imp, imp) as link, _connect(link) as s:
        pings = _stream_pings(s, link, until_s=2.6, every_s=0.01)
    for start, end in [(0.8, 1.2), (2.0, 2.4)]:
        held = np.array([r for t, r in pings if start <= t < end])  # sent while it was down
        assert len(held) >= 10, f"{len(held)} pings sent during the outage {start}-{end} s"
        assert held.min() >= end - EARLY_S  # none crossed it
        assert np.median(held) <= end + 2 * LATE_S  # all came as soon as it was back
    up = np.array([r - t for t, r in pings if 0.05 <= t < 0.75 or 1.25 <= t < 1.95])
    assert np.median(up) <= LATE_S  # between outages nothing waits
    assert link.stats()["uplink"]["held_by_partition"] >= 20


def _stream_pings(
    sock: socket.socket, link: ImpairedLink, until_s: float, every_s: float
) -> list[tuple[float, float]]:
    """Timestamped pings sent every `every_s` without waiting for their echoes, until
    `until_s` s of link time; (sent, received) of each, in link time."""
    received: list[tuple[float, float]] = []

    def read() -> None:
        buffer = b""
        while len(received) < sent_count[0] or not done.is_set():
            try:
                chunk = sock.recv(4096)
            except TimeoutError:  # nothing for a while: look at the counts again
                continue
            if not chunk:
                return
            buffer += chunk
            now = time.monotonic()
            while len(buffer) >= 8:
                (stamp,), buffer = struct.unpack("<d", buffer[:8]), buffer[8:]
                received.append((stamp - link.started_at, now - link.started_at))

    sent_count, done = [0], threading.Event()
    sock.settimeout(0.1)
    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    while link.now() < until_s:
        sock.sendall(struct.pack("<d", time.monotonic()))
        sent_count[0] += 1
        time.sleep(every_s)
    done.set()
    reader.join(5)
    assert not reader.is_alive() and len(received) == sent_count[0], "pings were lost"
    return received


def test_the_bandwidth_cap_paces_a_burst():
    up = Impairment(bandwidth_bps=2e6)
    size = 100_000  # 0.4 s at 2 Mbit/s
    with (
        EchoServer() as echo,
        ImpairedLink(echo.address, up, Impairment()) as link,
        _connect(link) as s,
    ):
        received = bytearray()

        def read() -> None:
            while len(received) < size and (chunk := s.recv(65536)):
                received.extend(chunk)

        reader = threading.Thread(target=read)
        started = time.monotonic()
        reader.start()
        s.sendall(bytes(range(256)) * (size // 256) + bytes(size % 256))
        reader.join(10)
        elapsed = time.monotonic() - started
    assert len(received) == size
    assert 0.4 - EARLY_S <= elapsed <= 0.4 + 0.3


def test_a_target_that_refuses_closes_the_robot_side_and_is_counted():
    target = ("127.0.0.1", free_tcp_port())  # nobody listens there
    with ImpairedLink(target, Impairment(), Impairment()) as link, _connect(link) as s:
        assert s.recv(1) == b""  # closed
        deadline = time.monotonic() + 5
        while link.stats()["failed_connections"] == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
    assert link.stats()["failed_connections"] == 1


# -- the command ----------------------------------------------------------------------------------


def test_bad_link_flags_get_a_clear_error(capsys):
    args = ["link", "--listen", "127.0.0.1:0", "--to", "127.0.0.1:7447"]
    assert main([*args, "--loss", "1.5"]) == 2
    assert "loss 1.5 must be in [0, 1)" in capsys.readouterr().err
    assert main([*args[:4], "nowhere"]) == 2
    assert "is not HOST:PORT" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main([*args, "--delay-ms", "1,2,3"])


def test_sacplanner_link_runs_on_its_own_and_reports_its_counts():
    port = free_tcp_port()
    with EchoServer() as echo:
        host, echo_port = echo.address
        command = [sys.executable, "-m", "sacplanner.cli", "link", "--listen", f"127.0.0.1:{port}"]
        command += ["--to", f"{host}:{echo_port}", "--delay-ms", "20,10", "--report-s", "60"]
        proc = subprocess.Popen(command, stdout=subprocess.PIPE, text=True)
        try:
            assert proc.stdout is not None
            assert proc.stdout.readline().startswith(f"link 127.0.0.1:{port} -> ")
            with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
                rtts = [_round_trip(s) for _ in range(5)]
            proc.send_signal(signal.SIGINT)
            out, _ = proc.communicate(timeout=10)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    assert proc.returncode == 0
    assert min(rtts) >= 0.03 - EARLY_S
    assert '"connections": 1' in out.strip().splitlines()[-1]
