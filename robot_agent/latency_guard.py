"""What the robot does about a slow link: it measures its round trip for the edge, and, when
enabled, follows older commands than the watchdog's limit, only slower.

The watchdog's rule (robot_agent.watchdog) bounds how old the world a command was planned on
can be while it acts: `max_command_age` when it arrives, + `command_timeout` when it stops,
0.39 s, i.e. 0.195 m at the full 0.5 m/s. On a link whose round trip is above the age
limit that rule stops the robot for good. The guard keeps the *distance* bound instead of the
age bound: a command that arrives `age` s after its scan may act for `age + command_timeout`
s on a world that old, so its speed is capped at

    v_limit(age) = v_max * (full_speed_age + command_timeout) / (age + command_timeout)

which is v_max up to `full_speed_age` (the watchdog's limit: a clean link is unchanged) and
falls as the age grows, so that no command carries the robot further on an outdated world
than a fresh one at full speed could; past `max_command_age` commands are still dropped.
Both velocities are scaled by one factor, keeping the arc the planner chose; the angular
limit falls in proportion (w_max * v_limit / v_max).

The round trip the robot reports to the edge (`Odometry.round_trip_s`) is the median of the
ages on arrival of its latest commands, the stale ones included, so that the edge can plan
from the pose the robot will be at when the command arrives
(services.latency_compensation).
"""

from __future__ import annotations

import statistics
from collections import deque

from pydantic import BaseModel, Field, model_validator

from common.messages import VelocityCommand
from common.robot import DriveLimits

ROUND_TRIP_WINDOW = 10  # commands: 2 s at 5 Hz


class LatencyGuardSettings(BaseModel):
    """The guard's switch and limits (SACP_LATENCY_GUARD__ENABLED=true, ...)."""

    enabled: bool = Field(
        False,
        description="Follow commands up to max_command_age, slowed as their age grows (off: "
        "the watchdog's own age limit, full speed).",
    )
    max_command_age: float = Field(
        0.5, gt=0, description="Oldest command followed while the guard is on, s."
    )

    @model_validator(mode="after")
    def _sane(self) -> LatencyGuardSettings:
        if self.max_command_age > 2.0:
            raise ValueError(
                f"latency_guard.max_command_age {self.max_command_age} s: beyond 2 s a command "
                "answers a world too old to steer by, however slowly"
            )
        return self


class LatencyGuard:
    """Caps a command's speed by its age (when enabled) and keeps the recent round trips."""

    def __init__(
        self,
        settings: LatencyGuardSettings,
        command_timeout: float,
        full_speed_age: float,
        limits: DriveLimits,
    ) -> None:
        self.enabled = settings.enabled
        self.full_speed_age = full_speed_age
        # The age limit the watchdog applies: the guard's when on, its own otherwise.
        self.max_command_age = (
            max(settings.max_command_age, full_speed_age) if settings.enabled else full_speed_age
        )
        self.command_timeout = command_timeout
        self.limits = limits
        self.slowed = 0  # commands whose speed the guard lowered
        self._ages: deque[float] = deque(maxlen=ROUND_TRIP_WINDOW)

    def speed_limit(self, age: float) -> float:
        """The highest forward speed for a command `age` s old on arrival, m/s."""
        if not self.enabled or age <= self.full_speed_age:
            return self.limits.v_max
        budget = self.full_speed_age + self.command_timeout
        return self.limits.v_max * budget / (age + self.command_timeout)

    def limit(self, cmd: VelocityCommand, now: float) -> VelocityCommand:
        """`cmd`, its velocities scaled down together if its age calls for it."""
        v_limit = self.speed_limit(now - cmd.stamp)
        if v_limit >= self.limits.v_max:
            return cmd
        w_limit = self.limits.w_max * v_limit / self.limits.v_max
        scale = min(1.0, v_limit / max(abs(cmd.v), 1e-9), w_limit / max(abs(cmd.w), 1e-9))
        if scale >= 1.0:
            return cmd
        self.slowed += 1
        return cmd.model_copy(update={"v": cmd.v * scale, "w": cmd.w * scale})

    def observe(self, age: float) -> None:
        """A command's age on arrival, whatever the watchdog does with it."""
        self._ages.append(age)

    def round_trip(self) -> float | None:
        """The median age on arrival of the latest commands (None before the first), s."""
        return statistics.median(self._ages) if self._ages else None
