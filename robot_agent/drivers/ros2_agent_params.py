"""The agent's own settings (footprint, limits, watchdog, shield, ...) as ROS parameters.

Each setting of `AGENT_PARAMETERS` is declared on the node under its dotted name
(`robot.footprint.length`, `shield.enabled`, `command_timeout`; in a params YAML, nested
maps give the same names), with the value the agent's settings already have (defaults,
then `SACP_*` variables) as its default, so a parameter given to the node wins. The values
read back are validated as one `AgentSettings`: a bad one fails with pydantic's message,
naming the parameter, before anything drives. Read once, at start.
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ValidationError
from rcl_interfaces.msg import ParameterDescriptor

from robot_agent.agent import AgentSettings

# The settings a ROS user tunes per robot. The LiDAR model (robot.lidar) is the simulator's:
# a ROS robot's scans carry their own geometry. Connection settings stay SACP_* variables.
AGENT_PARAMETERS = (
    "robot.footprint.length",
    "robot.footprint.width",
    "robot.limits.v_max",
    "robot.limits.v_min",
    "robot.limits.w_max",
    "robot.limits.acc_v",
    "robot.limits.acc_w",
    "robot.limits.dec_v",
    "command_timeout",
    "max_command_age",
    "control_hz",
    "rate_hz",
    "status_hz",
    "goal_period_s",
    "goal_tolerance",
    "connect_timeout_s",
    "planner",
    "shield.enabled",
    "shield.horizon_s",
    "shield.slow_margin",
    "shield.stop_margin",
    "shield.creep_ratio",
)
NO_PLANNER = ""  # the `planner` parameter's "the edge's default" (the setting's None)


class ParameterError(ValueError):
    """A ROS parameter the agent's settings refuse (the message names it)."""


def _lookup(model: BaseModel, dotted: str) -> tuple[BaseModel, str]:
    *path, name = dotted.split(".")
    for part in path:
        model = getattr(model, part)
    return model, name


def declare_agent_params(node: Any, settings: AgentSettings) -> AgentSettings:
    """Declare the agent's settings on `node` and return them with the node's values."""
    values: dict[str, Any] = {}
    for dotted in AGENT_PARAMETERS:
        model, name = _lookup(settings, dotted)
        value = getattr(model, name)
        if dotted == "planner" and value is None:
            value = NO_PLANNER
        doc = type(model).model_fields[name].description or ""
        declared = node.declare_parameter(dotted, value, ParameterDescriptor(description=doc))
        values[dotted] = declared.value
    return apply_values(settings, values)


def apply_values(settings: AgentSettings, values: dict[str, Any]) -> AgentSettings:
    """`settings` with the dotted `values` put in, validated; ParameterError names the bad one."""
    data = settings.model_dump()
    for dotted, value in values.items():
        if dotted == "planner" and value == NO_PLANNER:
            value = None
        *path, name = dotted.split(".")
        target = data
        for part in path:
            target = target[part]
        target[name] = value
    try:
        return AgentSettings.model_validate(data)
    except ValidationError as err:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in err.errors()
        )
        raise ParameterError(f"bad agent parameter: {problems}") from None
