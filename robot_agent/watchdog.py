"""Latency watchdog: the robot moves only on fresh velocity commands.

Pure logic with the clock passed in (`now`, seconds on the robot's own clock,
the clock its scans are stamped with); the agent calls it from its threads.

Timing at the default 5 Hz sensor rate: a scan leaves every T = 0.2 s and each
command answers one scan, echoing its stamp, so in steady state commands
arrive every 0.2 s, give or take the jitter of the edge's latency.

- ``command_timeout = 0.24 s`` = one period + 40 ms of jitter margin, counted
  from the arrival of the last accepted command. One lost command therefore
  starts a stop 0.24 s after the previous one arrived: before the Jackal base
  controller's own 0.25 s cmd_vel timeout (and ros2_control diff_drive's 0.5 s),
  so the agent, not the base, is always the one that stops, braking within the
  deceleration limits and knowing why. The agent wakes at `deadline()` so the
  stop starts on time rather than at its next control tick.
- ``max_command_age = 0.15 s``, 3/4 of a period, checked on arrival
  (now - echoed stamp). Below one period, so an accepted command always answers
  the newest scan the robot has sent, never one already superseded. It also
  bounds how old the world a command was planned on can be: 0.15 s when it
  starts acting, 0.15 + 0.24 = 0.39 s when it stops, i.e. under 0.2 m of travel
  at 0.5 m/s, less than half the footprint's length. The edge's round-trip
  budget (network + costmap + waypoint + inference) is thus 150 ms.
"""

from __future__ import annotations

from enum import StrEnum
from typing import Literal

from common.messages import VelocityCommand
from common.robot import DriveLimits

DEFAULT_COMMAND_TIMEOUT = 0.24
DEFAULT_MAX_COMMAND_AGE = 0.15
# A stamp is on the robot's own clock, so an echo can never be from the future;
# the tolerance only absorbs float rounding.
FUTURE_STAMP_TOLERANCE = 1e-6

WatchdogState = Literal["idle", "driving", "stopped_timeout", "stopped_stale", "stopped_session"]


class DropReason(StrEnum):
    """Why a well-formed command was not accepted."""

    STALE = "stale"  # older than max_command_age on arrival
    OUT_OF_ORDER = "out_of_order"  # a command for a later scan was accepted
    DUPLICATE = "duplicate"  # another answer to the scan whose command was accepted (replicas)
    FUTURE_STAMP = "future_stamp"  # echoes a stamp the robot's clock has not reached
    SESSION_LOST = "session_lost"  # arrived while the edge was considered gone


class LatencyWatchdog:
    """Decides, at every control tick, whether the robot may follow the last command.

    `on_command` accepts a command that is fresh (age <= max_command_age) and
    newer (higher seq) than the last accepted one. `output` then returns that
    command until `command_timeout` has passed since it arrived; afterwards, or
    while the session is lost, it brakes to zero within the drive limits. Only a
    new fresh command resumes motion: nothing held from before a stop is reused.
    """

    def __init__(
        self,
        command_timeout: float = DEFAULT_COMMAND_TIMEOUT,
        max_command_age: float = DEFAULT_MAX_COMMAND_AGE,
        limits: DriveLimits | None = None,
    ) -> None:
        if command_timeout <= 0 or max_command_age <= 0:
            raise ValueError(
                f"command_timeout ({command_timeout}) and max_command_age ({max_command_age}) "
                "must be positive"
            )
        self.command_timeout = command_timeout
        self.max_command_age = max_command_age
        self.limits = limits or DriveLimits()
        self.last_drop: DropReason | None = None
        self.oldest_accepted = 0.0  # the highest age on arrival of a command accepted, s
        self._command: VelocityCommand | None = None
        self._accepted_at = 0.0
        self._last_seq: int | None = None
        self._session_alive = True
        self._dropped_stale_since_accept = False
        self._braking_from: tuple[float, float, float] | None = None  # (t, v, w) at stop start

    @property
    def command(self) -> VelocityCommand | None:
        """The command being followed, if it has not expired or been cleared."""
        return self._command

    def on_command(self, cmd: VelocityCommand, now: float) -> bool:
        """Accept `cmd` (True) or drop it (False, reason in `last_drop`)."""
        reason = self._drop_reason(cmd, now)
        self.last_drop = reason
        if reason is None:
            self._command = cmd
            self._accepted_at = now
            self._last_seq = cmd.seq
            self._dropped_stale_since_accept = False
            self.oldest_accepted = max(self.oldest_accepted, now - cmd.stamp)
            return True
        if reason is DropReason.STALE:
            self._dropped_stale_since_accept = True
        return False

    def set_session(self, alive: bool) -> None:
        """Report whether the edge is reachable; losing it forgets the held command."""
        if not alive:
            self._command = None
        self._session_alive = alive

    def deadline(self) -> float | None:
        """Robot time at which the held command expires (None when none is held)."""
        return None if self._command is None else self._accepted_at + self.command_timeout

    def output(
        self, now: float, current_v: float, current_w: float, dt: float
    ) -> tuple[float, float, WatchdogState]:
        """Velocity to command now, from the measured (current_v, current_w), and why.

        The held command expires once `command_timeout` has passed since it
        arrived. A stop follows a braking profile from the velocity measured when
        it began, at dec_v and acc_w, one `dt` (the control period) ahead so the
        base has the next target in time; computing it from the start, not from
        the last call, keeps late ticks from stretching the stop.
        """
        deadline = self.deadline()
        if deadline is not None and now >= deadline:
            self._command = None
        if self._command is not None:
            self._braking_from = None
            v, w = self.limits.clip_command(self._command.v, self._command.w)
            return v, w, "driving"
        if self._braking_from is None:
            self._braking_from = (now, current_v, current_w)
        started, v0, w0 = self._braking_from
        v, w = self.limits.ramp(v0, w0, 0.0, 0.0, max(now - started + dt, 0.0))
        return v, w, self._stopped_state()

    def _drop_reason(self, cmd: VelocityCommand, now: float) -> DropReason | None:
        if not self._session_alive:
            return DropReason.SESSION_LOST
        if cmd.seq == self._last_seq:
            return DropReason.DUPLICATE  # not a stale answer, whatever its age: one was used
        age = now - cmd.stamp
        if age < -FUTURE_STAMP_TOLERANCE:
            return DropReason.FUTURE_STAMP
        if age > self.max_command_age:
            return DropReason.STALE
        if self._last_seq is not None and cmd.seq <= self._last_seq:
            return DropReason.OUT_OF_ORDER
        return None

    def _stopped_state(self) -> WatchdogState:
        if not self._session_alive:
            return "stopped_session"
        if self._dropped_stale_since_accept:
            return "stopped_stale"  # the edge answers, but too late
        if self._last_seq is None:
            return "idle"  # no command yet: the robot has not been asked to move
        return "stopped_timeout"
