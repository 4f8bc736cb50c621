"""An impaired TCP link: a proxy that delivers each direction's bytes when the impairment says.

Put between a robot agent's Zenoh session and the edge (the agent connects to the link's
listen address, the link connects to the edge's endpoint), it makes the network between them
worse without touching either: every connection accepted gets its own pair of
`ImpairedPath`s (uplink: what the connecting side sends; downlink: the answers), each with its
own random draws, while the partition schedule is shared by all, counted from the link's
start. Bytes are never dropped or reordered (see `sacplanner.link.impairment`).

One asyncio loop on one thread serves every connection. A direction holds at most
`queue_chunks` chunks in flight; past that it stops reading, so the sender's TCP window
fills and the sender sees the congestion (Zenoh's DROP publishers then drop at the source)
instead of the link buffering without bound.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from dataclasses import dataclass

import numpy as np

from sacplanner.link.impairment import ImpairedPath, Impairment

log = logging.getLogger(__name__)

CHUNK_BYTES = 16 * 1024
QUEUE_CHUNKS = 256  # 4 MiB in flight per direction at most
START_TIMEOUT_S = 10.0

Address = tuple[str, int]


def parse_address(text: str) -> Address:
    """'HOST:PORT' or a Zenoh endpoint 'tcp/HOST:PORT' -> (host, port); ValueError if not."""
    body = text.removeprefix("tcp/")
    host, sep, port = body.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"{text!r} is not HOST:PORT (or tcp/HOST:PORT)")
    return host.strip("[]"), int(port)


@dataclass
class DirectionStats:
    chunks: int = 0
    bytes: int = 0
    retransmissions: int = 0
    held_by_partition: int = 0

    def add(self, path: ImpairedPath) -> None:
        self.chunks += path.chunks
        self.bytes += path.bytes
        self.retransmissions += path.retransmissions
        self.held_by_partition += path.held_by_partition


class ImpairedLink:
    """The proxy from `listen` to `target`; `start()` serves it from a thread of its own."""

    def __init__(
        self,
        target: Address,
        uplink: Impairment,
        downlink: Impairment,
        listen: Address = ("127.0.0.1", 0),
        seed: int = 0,
        queue_chunks: int = QUEUE_CHUNKS,
    ):
        self.target, self.uplink, self.downlink = target, uplink, downlink
        self._listen = listen
        self._seed = seed
        self._queue_chunks = queue_chunks
        self._paths: list[tuple[ImpairedPath, ImpairedPath]] = []
        self.connections = 0
        self.failed_connections = 0  # accepted, but the target refused
        self._lock = threading.Lock()  # _paths and the counters, read from other threads
        self._loop: asyncio.AbstractEventLoop | None = None
        self._server: asyncio.Server | None = None
        self._tasks: set[asyncio.Task] = set()
        self._thread: threading.Thread | None = None
        self._started = threading.Event()
        self._start_error: BaseException | None = None
        self._t0 = 0.0
        self.address: Address = listen
        self.started_at = 0.0  # time.monotonic() at the start: partitions count from here

    # -- life cycle --------------------------------------------------------------------------
    @property
    def endpoint(self) -> str:
        """The Zenoh endpoint a session connects to, to go through the link."""
        host, port = self.address
        return f"tcp/{host}:{port}"

    def start(self) -> ImpairedLink:
        """Listen (raises OSError if the address is taken) and serve from a daemon thread."""
        self._thread = threading.Thread(target=self._run, name="impaired-link", daemon=True)
        self._thread.start()
        if not self._started.wait(START_TIMEOUT_S):
            raise TimeoutError("the link's event loop did not start")
        if self._start_error is not None:
            self._thread.join()
            raise self._start_error
        return self

    def stop(self) -> None:
        """Close the listener and every connection; wait for the thread."""
        loop, thread = self._loop, self._thread
        if loop is not None and thread is not None and thread.is_alive():
            loop.call_soon_threadsafe(self._shutdown)
            thread.join(START_TIMEOUT_S)
        self._thread = None

    def __enter__(self) -> ImpairedLink:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def now(self) -> float:
        """Seconds since the link started (the clock its partitions follow)."""
        assert self._loop is not None, "not started"
        return self._loop.time() - self._t0

    def stats(self) -> dict[str, object]:
        """Counts over every connection so far, per direction."""
        up, down = DirectionStats(), DirectionStats()
        with self._lock:
            for up_path, down_path in self._paths:
                up.add(up_path)
                down.add(down_path)
            connections, failed = self.connections, self.failed_connections
        return {
            "connections": connections,
            "failed_connections": failed,
            "uplink": vars(up),
            "downlink": vars(down),
        }

    def _run(self) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        try:
            self._server = loop.run_until_complete(
                asyncio.start_server(self._accept, *self._listen)
            )
        except BaseException as err:  # e.g. the address is taken
            self._start_error = err
            self._started.set()
            loop.close()
            return
        self.address = self._server.sockets[0].getsockname()[:2]
        self._t0 = loop.time()
        self.started_at = time.monotonic() - (loop.time() - self._t0)
        self._started.set()
        try:
            loop.run_forever()
        finally:
            loop.close()

    def _shutdown(self) -> None:
        async def close() -> None:
            if self._server is not None:
                self._server.close()
            for task in list(self._tasks):
                task.cancel()
            await asyncio.gather(*self._tasks, return_exceptions=True)
            asyncio.get_running_loop().stop()

        asyncio.ensure_future(close())

    # -- connections -------------------------------------------------------------------------
    def _accept(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.ensure_future(self._connection(reader, writer))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _connection(self, client_r, client_w) -> None:
        with self._lock:
            index = self.connections
            self.connections += 1
        try:
            server_r, server_w = await asyncio.open_connection(*self.target)
        except OSError as err:
            with self._lock:
                self.failed_connections += 1
            log.warning("link: %s:%d refused the connection: %s", *self.target, err)
            client_w.close()
            return
        up = ImpairedPath(self.uplink, np.random.default_rng([self._seed, index, 0]))
        down = ImpairedPath(self.downlink, np.random.default_rng([self._seed, index, 1]))
        with self._lock:
            self._paths.append((up, down))
        pumps = [
            asyncio.ensure_future(self._pump(client_r, server_w, up)),
            asyncio.ensure_future(self._pump(server_r, client_w, down)),
        ]
        try:
            # Either side closing (or failing) ends the connection: Zenoh reconnects anew.
            await asyncio.wait(pumps, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for pump in pumps:
                pump.cancel()
            await asyncio.gather(*pumps, return_exceptions=True)
            for writer in (client_w, server_w):
                writer.close()

    async def _pump(self, reader, writer, path: ImpairedPath) -> None:
        """Read chunks as they come, stamp their due times, deliver each when due."""
        queue: asyncio.Queue[tuple[float, bytes] | None] = asyncio.Queue(self._queue_chunks)
        deliver = asyncio.ensure_future(self._deliver(queue, writer))
        try:
            while data := await reader.read(CHUNK_BYTES):
                await queue.put((path.due(self.now(), len(data)), data))
                if deliver.done():  # the far end went away
                    break
            if not deliver.done():
                await queue.put(None)  # what was read before the end still goes out
                await deliver
        except (ConnectionError, OSError):
            pass
        finally:
            deliver.cancel()
            await asyncio.gather(deliver, return_exceptions=True)

    async def _deliver(self, queue: asyncio.Queue, writer) -> None:
        while (item := await queue.get()) is not None:
            due, data = item
            wait = due - self.now()
            if wait > 0:
                await asyncio.sleep(wait)
            writer.write(data)
            await writer.drain()
