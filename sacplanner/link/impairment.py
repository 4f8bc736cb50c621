"""What an impaired link does to the bytes of one direction of a TCP stream, as due times.

The link carries Zenoh's TCP stream, so it must deliver every byte, once and in order; what
a bad network does to such a stream is to deliver it *later*. Each chunk read from the
sender gets a due time at the far end, from the impairments of its direction:

- **bandwidth cap**: chunks are serialised one after another at ``bandwidth_bps``; a chunk
  waits for the ones queued before it (queueing delay grows when the sender outruns it).
- **delay and jitter**: then it travels ``delay_s`` plus a jitter drawn uniformly from
  [-jitter_s, +jitter_s] (netem's default distribution), never less than zero.
- **loss**: with probability ``loss`` the chunk's segment is lost and TCP sends it again one
  retransmission timeout later (``rto_s``, Linux's minimum of 200 ms by default), which may
  be lost again (each try independently). Lost bytes are never dropped from the stream: they
  arrive ``rto_s`` per lost try later, as a retransmission would bring them.
- **partitions**: the link is down for ``partition_s`` every ``partition_every_s`` (the first
  outage starting ``partition_every_s - partition_s`` after the link starts); what would be
  sent or would arrive while it is down is held and goes on when it comes back.
- **order**: TCP hands bytes to the receiver in order, so a chunk is never due before the
  one sent ahead of it: jitter and retransmissions hold back what follows (head-of-line
  blocking), as on a real link.

Pure logic: the caller passes the arrival time (any monotonic clock, seconds from the
link's start) and gets the due time back; the random draws come from the generator given.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

DEFAULT_RTO_S = 0.2  # Linux TCP_RTO_MIN: the earliest a lost segment is sent again
MAX_RETRANSMISSIONS = 15  # Linux tcp_retries2: a segment lost this often ends the connection


@dataclass(frozen=True)
class Impairment:
    """The impairments of one direction; the defaults leave the link clean."""

    delay_s: float = 0.0
    jitter_s: float = 0.0
    loss: float = 0.0
    rto_s: float = DEFAULT_RTO_S
    bandwidth_bps: float | None = None
    partition_s: float = 0.0
    partition_every_s: float = 0.0

    def __post_init__(self) -> None:
        problems = []
        if not (math.isfinite(self.delay_s) and self.delay_s >= 0):
            problems.append(f"delay {self.delay_s} s must be >= 0")
        if not (math.isfinite(self.jitter_s) and self.jitter_s >= 0):
            problems.append(f"jitter {self.jitter_s} s must be >= 0")
        if not 0.0 <= self.loss < 1.0:
            problems.append(f"loss {self.loss} must be in [0, 1)")
        if not (math.isfinite(self.rto_s) and self.rto_s > 0):
            problems.append(f"retransmission timeout {self.rto_s} s must be > 0")
        if self.bandwidth_bps is not None and not self.bandwidth_bps > 0:
            problems.append(f"bandwidth {self.bandwidth_bps} bit/s must be > 0")
        if self.partition_s < 0 or self.partition_every_s < 0:
            problems.append("partition times must be >= 0")
        elif self.partition_s > 0 and not self.partition_s < self.partition_every_s:
            problems.append(
                f"a partition of {self.partition_s} s needs a period longer than it, "
                f"got every {self.partition_every_s} s"
            )
        if problems:
            raise ValueError("; ".join(problems))

    @property
    def partitioned(self) -> bool:
        return self.partition_s > 0

    def is_down(self, t: float) -> bool:
        """Whether the link is down at `t` s after its start."""
        return self.partitioned and t % self.partition_every_s >= self.up_s

    @property
    def up_s(self) -> float:
        return self.partition_every_s - self.partition_s

    def next_up(self, t: float) -> float:
        """`t`, or the end of the outage it falls in."""
        if not self.is_down(t):
            return t
        return (math.floor(t / self.partition_every_s) + 1) * self.partition_every_s

    def describe(self) -> str:
        parts = [f"delay {1000 * self.delay_s:g} ms +- {1000 * self.jitter_s:g} ms"]
        if self.loss:
            parts.append(f"loss {self.loss:g} (retransmitted after {1000 * self.rto_s:g} ms)")
        if self.bandwidth_bps is not None:
            parts.append(f"{self.bandwidth_bps / 1e6:g} Mbit/s")
        if self.partitioned:
            parts.append(f"down {self.partition_s:g} s every {self.partition_every_s:g} s")
        return ", ".join(parts)


class ImpairedPath:
    """Due times of the chunks of one direction of one connection, in the order sent."""

    def __init__(self, impairment: Impairment, rng: np.random.Generator):
        self.impairment = impairment
        self._rng = rng
        self._free_at = 0.0  # when the capped link has sent what is queued
        self._last_due = 0.0  # the previous chunk's due time: nothing overtakes it
        self.chunks = 0
        self.bytes = 0
        self.retransmissions = 0
        self.held_by_partition = 0

    def due(self, arrival: float, size: int) -> float:
        """When a chunk of `size` bytes read at `arrival` reaches the far end."""
        imp = self.impairment
        start = max(arrival, self._free_at)
        if imp.is_down(arrival) or imp.is_down(start):
            self.held_by_partition += 1
            start = imp.next_up(start)
        sent = start + (8.0 * size / imp.bandwidth_bps if imp.bandwidth_bps else 0.0)
        self._free_at = sent
        travel = imp.delay_s
        if imp.jitter_s:
            travel = max(0.0, travel + self._rng.uniform(-imp.jitter_s, imp.jitter_s))
        tries = self._lost_tries()
        due = sent + travel + tries * imp.rto_s
        if imp.is_down(due):  # arriving into an outage: delivered once the link is back
            self.held_by_partition += 1
            due = imp.next_up(due)
        due = max(due, self._last_due)
        self._last_due = due
        self.chunks += 1
        self.bytes += size
        self.retransmissions += tries
        return due

    def _lost_tries(self) -> int:
        loss = self.impairment.loss
        if not loss:
            return 0
        tries = 0
        while tries < MAX_RETRANSMISSIONS and self._rng.random() < loss:
            tries += 1
        return tries
