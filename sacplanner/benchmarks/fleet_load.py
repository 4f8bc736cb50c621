"""The virtual fleet of ``bench fleet``: N robots replaying recorded ticks on one Zenoh session.

Each virtual robot speaks the robot agent's protocol (docs/protocol.md): it holds its own
liveliness token, sends its goal and planner choice and re-sends them every
``goal_period_s``, and every tick publishes odometry then scan under one new seq, both
stamped with the robot clock (``time.monotonic()``) at sending. Commands are matched to the
scan they answer by seq and echoed stamp, as the agent matches them, and timed the way the
agent's watchdog times them: arrival minus echoed stamp. A Refusal (an edge past its
capacity) answering a scan marks its robot refused, and its ticks are held back as the
agent holds them (robot_agent.refusal); the ticks it holds count as sent and unanswered.

So that the generator costs far less than the edge it loads, everything that can be is done
before the run: each recording's ticks are encoded once, all but the robot id, seq and
stamp; each robot's id is encoded once; a send only joins bytes. All robots share one
session and one timer thread plays every robot's ticks at its own phase. An answer is only
stamped with its arrival and kept as it came; answers are decoded, validated as strictly
as the agent does and matched to their scans when the figures are asked for (after the
run), so that work does not compete with the edge while it is measured.
"""

from __future__ import annotations

import math
import struct
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any, TypeVar

import msgpack
import numpy as np
import zenoh

from common import keys
from common.codec import MessageError, decode, encode
from common.messages import Refusal, VelocityCommand
from common.stats import percentiles_ms
from robot_agent.refusal import RefusalBackoff
from robot_agent.watchdog import DEFAULT_MAX_COMMAND_AGE
from sim.recording import Recording

M = TypeVar("M", VelocityCommand, Refusal)

HEADER_FIELDS = ("robot_id", "seq", "stamp")
_SEQ_KEY = msgpack.packb("seq")
_STAMP_KEY = msgpack.packb("stamp")
# seq as a msgpack uint64 and stamp as a float64, fixed width, so each send packs them in one
# call; any msgpack reader takes a small int in the wide form.
_SEQ_STAMP = struct.Struct(f">BQ{len(_STAMP_KEY)}sBd")
_UINT64, _FLOAT64 = 0xCF, 0xCB
START_DELAY_S = 0.2  # tokens and goals travel before the first tick
SLEEP_MIN_S = 2e-4  # a robot due sooner than this is sent now rather than slept for
STOP_POLL_S = 0.1  # the timer thread notices a stop this often while it waits
GOAL_PERIOD_S = 1.0  # as robot_agent's goal_period_s default


def _map_header(count: int) -> bytes:
    """The msgpack header of a map of `count` entries (fixmap, else map16)."""
    return bytes([0x80 | count]) if count < 16 else b"\xde" + count.to_bytes(2, "big")


@dataclass(frozen=True)
class EncodedTicks:
    """A recording's ticks as wire payloads, less the robot-specific header fields."""

    recording: Recording
    odom_fields: int  # number of map entries, the header's included
    scan_fields: int
    odom: tuple[bytes, ...]  # per tick: the packed entries after the header's
    scan: tuple[bytes, ...]

    @classmethod
    def of(cls, recording: Recording) -> EncodedTicks:
        odom = [_body(recording.odometry(i, "r", 0, 0.0)) for i in range(len(recording))]
        scan = [_body(recording.scan(i, "r", 0, 0.0)) for i in range(len(recording))]
        return cls(
            recording, odom[0][0], scan[0][0], tuple(b for _, b in odom), tuple(b for _, b in scan)
        )

    def __len__(self) -> int:
        return len(self.odom)


def _body(message) -> tuple[int, bytes]:
    """(entries, packed entries but the header's) of a message, as `common.codec` encodes it."""
    fields = msgpack.unpackb(encode(message), raw=False)
    body = b"".join(
        msgpack.packb(name) + msgpack.packb(value, use_bin_type=True)
        for name, value in fields.items()
        if name not in HEADER_FIELDS
    )
    return len(fields), body


@dataclass
class VirtualRobot:
    """One robot of the fleet: which recording it replays from which tick, at which phase."""

    index: int
    robot_id: str
    ticks: EncodedTicks
    offset: int  # tick of the recording its seq 0 plays
    phase_s: float  # its ticks are due at start + phase_s + k / rate
    goal_slot: int  # which of the ticks of a goal period re-sends its goal
    odom_head: bytes = b""
    scan_head: bytes = b""
    goal_id: int = 1

    def __post_init__(self) -> None:
        rid = msgpack.packb("robot_id") + msgpack.packb(self.robot_id)
        self.odom_head = _map_header(self.ticks.odom_fields) + rid + _SEQ_KEY
        self.scan_head = _map_header(self.ticks.scan_fields) + rid + _SEQ_KEY

    def tick_of(self, seq: int) -> int:
        return (self.offset + seq) % len(self.ticks)

    def payloads(self, seq: int, stamp: float) -> tuple[bytes, bytes]:
        """(odometry, scan) of this robot's tick `seq`, stamped `stamp`."""
        tick = self.tick_of(seq)
        header = _SEQ_STAMP.pack(_UINT64, seq, _STAMP_KEY, _FLOAT64, stamp)
        return (
            b"".join((self.odom_head, header, self.ticks.odom[tick])),
            b"".join((self.scan_head, header, self.ticks.scan[tick])),
        )


def plan_fleet(
    ticks: list[EncodedTicks], size: int, rate_hz: float, seed: int = 0
) -> list[VirtualRobot]:
    """`size` robots over the recordings in turn, each from a random tick at a random phase
    (seeded: the same arguments give the same fleet)."""
    rng = np.random.default_rng(seed)
    goal_every = max(1, round(rate_hz * GOAL_PERIOD_S))
    robots = []
    for i in range(size):
        recording = ticks[i % len(ticks)]
        robots.append(
            VirtualRobot(
                index=i,
                robot_id=f"v{i + 1}",
                ticks=recording,
                offset=int(rng.integers(len(recording))),
                phase_s=float(rng.uniform(0.0, 1.0 / rate_hz)),
                goal_slot=i % goal_every,
            )
        )
    return robots


@dataclass
class WindowFigures:
    """What the fleet saw of the scans it sent within a window."""

    robots: int
    scans: int
    answered: int
    round_trips_s: np.ndarray  # first answer of each answered scan
    refused_robots: int
    refusals_s: np.ndarray  # from each refused scan to its refusal
    lag_s: np.ndarray  # how late each scan left after it was due
    stages_s: dict[str, np.ndarray]  # time in each edge stage, and "edge" (first in, last out)

    def figures(self, max_command_age: float = DEFAULT_MAX_COMMAND_AGE) -> dict[str, Any]:
        rtt = percentiles_ms(self.round_trips_s, (50, 99), digits=2)
        lag = percentiles_ms(self.lag_s, (99,), digits=2)
        return {
            "robots": self.robots,
            "p50_ms": rtt.get("p50"),
            "p99_ms": rtt.get("p99"),
            "answered_fraction": round(self.answered / self.scans, 4) if self.scans else None,
            "stale_fraction": round(float(np.mean(self.round_trips_s > max_command_age)), 4)
            if self.round_trips_s.size
            else None,
            "refused_robots": self.refused_robots,
            "refusal_p99_ms": percentiles_ms(self.refusals_s, (99,), digits=2).get("p99"),
            "generator_lag_p99_ms": lag.get("p99"),
            "stage_ms": {
                name: percentiles_ms(seconds, (50, 99), digits=2)
                for name, seconds in self.stages_s.items()
            },
        }


class VirtualFleet:
    """Plays `robots` against the edge on `session` until stopped; use as a context manager."""

    def __init__(
        self,
        session: zenoh.Session,
        robots: list[VirtualRobot],
        rate_hz: float,
        max_ticks: int,
        planner: str | None = None,
        prefix: str = keys.DEFAULT_PREFIX,
    ):
        self.session = session
        self.robots = robots
        self.rate_hz = rate_hz
        self.max_ticks = max_ticks
        self.prefix = prefix
        self._by_id = {robot.robot_id: robot.index for robot in robots}
        self._planner = None if planner is None else msgpack.packb({"planner": planner})
        shape = (len(robots), max_ticks)
        self._sent = np.full(shape, np.nan)  # stamp of each scan sent
        self._lag = np.full(shape, np.nan)
        self._rtt = np.full(shape, np.nan)
        self._refused = np.full(shape, np.nan)  # from scan to refusal, s
        # Set by the answer callbacks, asked by the sending thread: `holds` reads one float,
        # so a tick sent as a refusal comes in is held from the next tick on, as the agent's.
        self._refusals = [RefusalBackoff() for _ in robots]
        # Each robot's answer keys, so an answer finds its robot without parsing its key.
        self._backoff_of = {
            keys.robot_key(robot.robot_id, topic, prefix=prefix): self._refusals[robot.index]
            for robot in robots
            for topic in (keys.Topic.CMD_VEL, keys.Topic.REFUSAL)
        }
        self._traces: list[tuple[int, int, list]] = []
        # (arrival, message type, key, payload) of answers not yet looked at
        self._inbox: deque[tuple[float, type, str, bytes]] = deque()
        self._drain_lock = threading.Lock()
        self.rejected = 0  # answers that are no valid command, or on another robot's key
        self.unmatched = 0  # valid commands answering no scan this fleet sent
        self.duplicates = 0  # second answers to a scan (replicated edges)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._declared: list[Any] = []
        self._pubs: list[tuple[Any, Any, Any, Any]] = []

    # -- life cycle ---------------------------------------------------------------------------
    def start(self) -> VirtualFleet:
        session, prefix = self.session, self.prefix
        for topic, handler in (
            (keys.Topic.CMD_VEL, self._on_command),
            (keys.Topic.REFUSAL, self._on_refusal),
        ):
            self._declared.append(
                session.declare_subscriber(keys.robot_wildcard(topic, prefix=prefix), handler)
            )
        for robot in self.robots:
            self._declared.append(
                session.liveliness().declare_token(
                    keys.robot_alive_key(robot.robot_id, prefix=prefix)
                )
            )
            self._pubs.append(tuple(self._publisher(robot.robot_id, topic) for topic in _TOPICS))
        for robot in self.robots:
            self._send_goal(robot)
        self._thread = threading.Thread(target=self._play, name="fleet-timer", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop sending, then leave: publishers, tokens and subscriber undeclared."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        for pubs in self._pubs:
            for publisher in pubs:
                publisher.undeclare()
        self._pubs.clear()
        for entity in reversed(self._declared):
            entity.undeclare()
        self._declared.clear()

    def __enter__(self) -> VirtualFleet:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _publisher(self, robot_id: str, topic: keys.Topic):
        # The agent's QoS: scans and odometry at one priority, express; goals and planner
        # choices as data; all DROP, re-sent or replaced by the next tick.
        fast = topic in (keys.Topic.ODOM, keys.Topic.SCAN)
        return self.session.declare_publisher(
            keys.robot_key(robot_id, topic, prefix=self.prefix),
            priority=zenoh.Priority.REAL_TIME if fast else zenoh.Priority.DATA,
            express=fast,
            congestion_control=zenoh.CongestionControl.DROP,
        )

    # -- sending ------------------------------------------------------------------------------
    def _play(self) -> None:
        period = 1.0 / self.rate_hz
        order = sorted(self.robots, key=lambda robot: robot.phase_s)
        goal_every = max(1, round(self.rate_hz * GOAL_PERIOD_S))
        start = time.monotonic() + START_DELAY_S
        clock, sleep = time.monotonic, time.sleep
        for seq in range(self.max_ticks):
            base = start + seq * period
            goal_tick = seq % goal_every
            for robot in order:
                due = base + robot.phase_s
                while (delay := due - clock()) > SLEEP_MIN_S:
                    if self._stop.is_set():
                        return
                    sleep(min(delay, STOP_POLL_S))
                if self._stop.is_set():
                    return
                if seq > 0 and robot.tick_of(seq) == 0:  # the recording starts over: a new goal
                    robot.goal_id += 1
                    self._send_goal(robot)
                elif goal_tick == robot.goal_slot and seq > 0:
                    self._send_goal(robot)
                self._send_tick(robot, seq, due)

    def _send_tick(self, robot: VirtualRobot, seq: int, due: float) -> None:
        odom_pub, scan_pub, _, _ = self._pubs[robot.index]
        stamp = time.monotonic()
        odom, scan = robot.payloads(seq, stamp)
        self._sent[robot.index, seq] = stamp  # before sending: the answer may beat put()
        self._lag[robot.index, seq] = stamp - due
        if self._refusals[robot.index].holds(stamp):
            return  # held, as the agent holds it: counted sent, never answered
        odom_pub.put(odom)
        scan_pub.put(scan)

    def _send_goal(self, robot: VirtualRobot) -> None:
        _, _, goal_pub, planner_pub = self._pubs[robot.index]
        goal = robot.ticks.recording.goal_message(robot.robot_id, time.monotonic(), robot.goal_id)
        goal_pub.put(encode(goal))
        if self._planner is not None:
            planner_pub.put(self._planner)

    # -- answers ------------------------------------------------------------------------------
    def _on_command(self, sample: zenoh.Sample) -> None:
        now = time.monotonic()
        key = str(sample.key_expr)
        self._inbox.append((now, VelocityCommand, key, sample.payload.to_bytes()))
        backoff = self._backoff_of.get(key)
        if backoff is not None:
            backoff.command()

    def _on_refusal(self, sample: zenoh.Sample) -> None:
        """Kept for the figures, and decoded at once: the robot holds its ticks."""
        now = time.monotonic()
        key, payload = str(sample.key_expr), sample.payload.to_bytes()
        self._inbox.append((now, Refusal, key, payload))
        backoff = self._backoff_of.get(key)
        if backoff is None:
            return
        try:
            refusal = decode(payload, Refusal)
        except MessageError:
            return  # counted as rejected when the figures are drained
        backoff.refusal(now, refusal.retry_after_s)

    def _drain(self) -> None:
        """Decode and match the answers that came since the last call, in arrival order."""
        with self._drain_lock:
            while self._inbox:
                arrival, model, key, payload = self._inbox.popleft()
                answer = self._answer(key, payload, model)
                if answer is None:
                    continue
                index, message = answer
                seq = message.seq
                if model is Refusal:
                    self._refused[index, seq] = arrival - message.stamp
                elif math.isnan(self._rtt[index, seq]):
                    self._rtt[index, seq] = arrival - message.stamp
                    self._traces.append((index, seq, message.trace))
                else:
                    self.duplicates += 1

    def _answer(self, key: str, payload: bytes, model: type[M]) -> tuple[int, M] | None:
        """(robot index, message) of an answer to a scan this fleet sent, else None (counted)."""
        try:
            message = decode(payload, model)
            key_id = keys.parse_robot_id(key, prefix=self.prefix)
        except (MessageError, ValueError):
            self.rejected += 1
            return None
        index = self._by_id.get(message.robot_id)
        if index is None or key_id != message.robot_id:
            self.rejected += 1
            return None
        if message.seq >= self.max_ticks or self._sent[index, message.seq] != message.stamp:
            self.unmatched += 1
            return None
        return index, message

    # -- figures ------------------------------------------------------------------------------
    def window(self, start: float, end: float) -> WindowFigures:
        """The scans sent within [start, end) (time.monotonic()) and what answered them."""
        self._drain()
        inside = (self._sent >= start) & (self._sent < end)
        answered = inside & ~np.isnan(self._rtt)
        refused = ~np.isnan(self._refused)
        stages: dict[str, list[float]] = {}
        for index, seq, trace in list(self._traces):
            if not inside[index, seq] or not trace:
                continue
            for entry in trace:
                stages.setdefault(entry.stage, []).append(entry.t_out - entry.t_in)
            stages.setdefault("edge", []).append(trace[-1].t_out - trace[0].t_in)
        return WindowFigures(
            robots=len(self.robots),
            scans=int(inside.sum()),
            answered=int(answered.sum()),
            round_trips_s=self._rtt[answered],
            refused_robots=int((refused & inside).any(axis=1).sum()),
            refusals_s=self._refused[refused & inside],
            lag_s=self._lag[inside],
            stages_s={name: np.asarray(values) for name, values in stages.items()},
        )

    def first_answered_after(self, when: float) -> list[float | None]:
        """For each robot, when it sent the first scan at or after `when` that was answered
        (time.monotonic()), or None if none was."""
        self._drain()
        after = (self._sent >= when) & ~np.isnan(self._rtt)
        sent = np.where(after, self._sent, np.inf).min(axis=1)
        return [None if math.isinf(t) else float(t) for t in sent]

    def answered_per_robot(self, start: float, end: float) -> list[int]:
        """How many of each robot's scans sent within [start, end) were answered."""
        self._drain()
        inside = (self._sent >= start) & (self._sent < end)
        return [int(n) for n in (inside & ~np.isnan(self._rtt)).sum(axis=1)]


_TOPICS = (keys.Topic.ODOM, keys.Topic.SCAN, keys.Topic.GOAL, keys.Topic.PLANNER)
