"""Every Zenoh key expression of the system, built in one place.

Layout (prefix `sacp` by default, so several deployments can share a mesh):

    {prefix}/robot/{robot_id}/{topic}            per-robot data (see `Topic`)
    {prefix}/alive/robot/{robot_id}              liveliness token of a robot agent
    {prefix}/alive/service/{name}/{instance}     liveliness token of a service instance
    {prefix}/service/{name}/{instance}/health    health queryable of a service instance
"""

from __future__ import annotations

import os
import re
from enum import StrEnum

ROBOT_ID_PATTERN = r"^[A-Za-z0-9_-]{1,64}$"
DEFAULT_PREFIX = "sacp"
PREFIX_VARIABLE = "SACP_KEY_PREFIX"  # the deployment's prefix, as every process reads it

# Ids become key chunks: no '/', no wildcard or reserved characters ('*', '$', '?', '#').
_CHUNK = re.compile(ROBOT_ID_PATTERN)


class Topic(StrEnum):
    """The per-robot topics."""

    SCAN = "scan"
    ODOM = "odom"
    GOAL = "goal"
    STATUS = "status"
    CMD_VEL = "cmd_vel"
    COSTMAP = "costmap"
    WAYPOINT = "waypoint"
    PLANNER = "planner"  # the robot's planner choice
    REFUSAL = "refusal"  # the edge's answer to a scan it will not plan for (past capacity)
    CANCEL = "cancel"  # cancel a goal (robot or operator -> edge)
    GOAL_RESULT = "goal_result"  # the edge's verdict on a goal (edge -> robot)


_TOPICS = frozenset(topic.value for topic in Topic)


def validate_robot_id(robot_id: str) -> str:
    """Return `robot_id` if it is usable as a key chunk, else raise ValueError."""
    return _checked_chunk(robot_id, "robot id")


def robot_key(robot_id: str, topic: Topic | str, *, prefix: str = DEFAULT_PREFIX) -> str:
    """Key of one robot's topic, e.g. `sacp/robot/r1/scan`."""
    return f"{_checked_prefix(prefix)}/robot/{validate_robot_id(robot_id)}/{Topic(topic)}"


def robot_wildcard(topic: Topic | str, *, prefix: str = DEFAULT_PREFIX) -> str:
    """Key expression matching one topic of every robot, e.g. `sacp/robot/*/scan`."""
    return f"{_checked_prefix(prefix)}/robot/*/{Topic(topic)}"


def robot_alive_key(robot_id: str, *, prefix: str = DEFAULT_PREFIX) -> str:
    """Liveliness token of a robot agent."""
    return f"{_checked_prefix(prefix)}/alive/robot/{validate_robot_id(robot_id)}"


def robot_alive_wildcard(*, prefix: str = DEFAULT_PREFIX) -> str:
    """Key expression matching every robot agent's liveliness token."""
    return f"{_checked_prefix(prefix)}/alive/robot/*"


def service_alive_key(name: str, instance: str, *, prefix: str = DEFAULT_PREFIX) -> str:
    """Liveliness token of one service instance."""
    return f"{_checked_prefix(prefix)}/alive/service/{_service_path(name, instance)}"


def service_alive_wildcard(name: str | None = None, *, prefix: str = DEFAULT_PREFIX) -> str:
    """Liveliness tokens of every instance of `name`, or of every service when None."""
    return f"{_checked_prefix(prefix)}/alive/service/{_service_name_or_any(name)}/*"


def service_health_key(name: str, instance: str, *, prefix: str = DEFAULT_PREFIX) -> str:
    """Health queryable of one service instance."""
    return f"{_checked_prefix(prefix)}/service/{_service_path(name, instance)}/health"


def service_health_wildcard(name: str | None = None, *, prefix: str = DEFAULT_PREFIX) -> str:
    """Selector reaching the health queryables of every instance of `name` (or every service)."""
    return f"{_checked_prefix(prefix)}/service/{_service_name_or_any(name)}/*/health"


def parse_robot_id(key: str, *, prefix: str = DEFAULT_PREFIX) -> str:
    """Robot id from a per-robot key (`{prefix}/robot/{id}/{topic}`) or a robot
    liveliness key (`{prefix}/alive/robot/{id}`); ValueError if `key` is neither."""
    head = _checked_prefix(prefix) + "/"
    key = str(key)  # accept zenoh.KeyExpr too
    if not key.startswith(head):
        raise ValueError(f"key {key!r} is not under prefix {prefix!r}")
    parts = key[len(head) :].split("/")
    if len(parts) == 3 and parts[0] == "robot":
        if parts[2] not in _TOPICS:
            raise ValueError(f"key {key!r} has unknown robot topic {parts[2]!r}")
        robot_id = parts[1]
    elif len(parts) == 3 and parts[:2] == ["alive", "robot"]:
        robot_id = parts[2]
    else:
        raise ValueError(
            f"key {key!r} is neither {prefix}/robot/<id>/<topic> nor {prefix}/alive/robot/<id>"
        )
    return validate_robot_id(robot_id)


def prefix_from_env() -> str:
    """The deployment's key prefix: SACP_KEY_PREFIX (what the services' and the agent's
    settings read), else the default; ValueError naming the variable if it is no prefix."""
    prefix = os.environ.get(PREFIX_VARIABLE, DEFAULT_PREFIX)
    try:
        return _checked_prefix(prefix)
    except ValueError as err:
        raise ValueError(f"{PREFIX_VARIABLE}: {err}") from err


def _checked_chunk(value: str, what: str) -> str:
    if not isinstance(value, str) or not _CHUNK.fullmatch(value):
        raise ValueError(f"invalid {what} {value!r}: must match {ROBOT_ID_PATTERN}")
    return value


def _checked_prefix(prefix: str) -> str:
    for chunk in prefix.split("/"):
        _checked_chunk(chunk, f"key prefix chunk in {prefix!r}")
    return prefix


def _service_path(name: str, instance: str) -> str:
    return f"{_checked_chunk(name, 'service name')}/{_checked_chunk(instance, 'service instance')}"


def _service_name_or_any(name: str | None) -> str:
    return "*" if name is None else _checked_chunk(name, "service name")
