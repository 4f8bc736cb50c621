"""What a robot agent tells its operators: Status figures and Prometheus readings.

The agent keeps its counts in `AgentMetrics`; this module turns them into the readings its
metrics endpoint serves (common.metrics) and keeps the two tallies that Status and the
readings need beyond them: the latest round trips, and the goals finished by outcome.
"""

from __future__ import annotations

from collections import Counter, deque
from collections.abc import Iterator, Mapping
from typing import TYPE_CHECKING

import numpy as np

from common.messages import STATUS_STATES, Status
from common.metrics import Reading

if TYPE_CHECKING:
    from robot_agent.agent import AgentMetrics

RECENT_COMMANDS = 100  # Status.round_trip_p99 is over this many latest round trips
FINISHED = ("reached", "aborted", "cancelled")
WATCHDOG_STATES = ("idle", "driving", "stopped_timeout", "stopped_stale", "stopped_session")


class RecentRoundTrips:
    """The latest round trips, for Status (the full record is AgentMetrics.latencies)."""

    def __init__(self, size: int = RECENT_COMMANDS) -> None:
        self._seconds: deque[float] = deque(maxlen=size)

    def add(self, seconds: float) -> None:
        self._seconds.append(seconds)

    def latest(self) -> float | None:
        return self._seconds[-1] if self._seconds else None

    def p99(self) -> float | None:
        return float(np.percentile(self._seconds, 99)) if self._seconds else None


class GoalTally:
    """Goals finished by outcome and recoveries run, counted from the Status the agent
    publishes (each goal's outcome once; a goal's recoveries as its count grows)."""

    def __init__(self) -> None:
        self.outcomes: Counter[str] = Counter()
        self.recoveries = 0
        self._counted: tuple[int | None, str] | None = None
        self._recoveries_of: tuple[int | None, int] = (None, 0)

    def note(self, status: Status) -> None:
        outcome = status.goal_outcome
        if outcome in FINISHED and (status.goal_id, outcome) != self._counted:
            self.outcomes[outcome] += 1
            self._counted = (status.goal_id, outcome)
        goal_id, seen = self._recoveries_of
        if status.goal_id != goal_id:
            seen = 0
        self.recoveries += max(0, status.recoveries - seen)
        self._recoveries_of = (status.goal_id, max(seen, status.recoveries))


def agent_readings(
    robot_id: str,
    metrics: AgentMetrics,
    state: str,
    watchdog_state: str,
    goals: GoalTally,
) -> Iterator[Reading]:
    """The agent's counts and states as Prometheus readings, labelled with its robot."""
    robot = {"robot": robot_id}

    def counter(name: str, help_: str, value: float, **labels: str) -> Reading:
        return Reading(f"sacp_agent_{name}", "counter", help_, {**robot, **labels}, value)

    def gauge(name: str, help_: str, value: float, **labels: str) -> Reading:
        return Reading(f"sacp_agent_{name}", "gauge", help_, {**robot, **labels}, value)

    yield counter("scans_sent", "Scans sent to the edge.", metrics.scans_sent)
    yield counter("commands_accepted", "Commands the watchdog accepted.", metrics.accepted)
    yield counter(
        "inputs_rejected",
        "Malformed commands or refusals, or ones for another robot.",
        metrics.rejected,
    )
    yield counter(
        "refusals", "Scans the edge refused to plan for (past capacity).", metrics.refusals
    )
    for reason, n in _with_zero(metrics.dropped, ("stale",)).items():
        yield counter("commands_dropped", "Commands dropped, by reason.", n, reason=reason)
    for shield_state, n in _with_zero(
        metrics.shield_interventions, ("shield_slow", "shield_stop")
    ).items():
        yield counter(
            "shield_interventions",
            "Times the shield began to slow or stop the robot.",
            n,
            action=shield_state.removeprefix("shield_"),
        )
    for stop, n in _with_zero(metrics.watchdog_stops, WATCHDOG_STATES[2:]).items():
        yield counter(
            "watchdog_stops", "Times the watchdog stopped the robot, by cause.", n, state=stop
        )
    yield from _states(robot, "watchdog", "watchdog's", WATCHDOG_STATES, watchdog_state,
                       metrics.watchdog_durations)  # fmt: skip
    yield from _states(robot, "", "Status", STATUS_STATES, state, metrics.state_durations)
    for outcome in FINISHED:
        yield counter(
            "goals", "Goals finished, by outcome.", goals.outcomes[outcome], outcome=outcome
        )
    yield counter("recoveries", "Recoveries run, all goals together.", goals.recoveries)


def _states(
    robot: dict[str, str],
    kind: str,
    whose: str,
    states: tuple[str, ...],
    now: str,
    durations: Mapping[str, float],
) -> Iterator[Reading]:
    """sacp_agent_{kind}_state: 1 for the state now, and sacp_agent_{kind}_seconds: the
    time in each state (without a kind: sacp_agent_state, sacp_agent_state_seconds)."""
    gauge, seconds = (f"{kind}_state", f"{kind}_seconds") if kind else ("state", "state_seconds")
    for name in states:
        labels = {**robot, "state": name}
        yield Reading(f"sacp_agent_{gauge}", "gauge", f"1 for the {whose} state now.", labels,
                      float(name == now))  # fmt: skip
        yield Reading(f"sacp_agent_{seconds}", "counter", f"Time in each {whose} state.",
                      labels, durations.get(name, 0.0))  # fmt: skip


def _with_zero(counts: Mapping[str, float], names: tuple[str, ...]) -> dict[str, float]:
    """`counts` with each of `names` present (from 0), so a rate over it starts at once."""
    return {**dict.fromkeys(names, 0), **counts}
