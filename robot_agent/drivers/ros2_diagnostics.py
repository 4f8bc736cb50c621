"""`/diagnostics` (diagnostic_msgs/DiagnosticArray) for the agent, once a second.

One DiagnosticStatus, `sacp_agent: <robot id>`, with the watchdog's state, the command age,
the edge link (Zenoh connected, edge services alive), the shield's state and its count of
interventions, the round trip and the agent's Status state. Its level: ERROR while the
watchdog holds the robot stopped for a timeout or a lost edge, WARN for stale commands,
a full edge or the shield slowing or stopping the robot, OK otherwise; STALE before the
agent runs. What rqt_robot_monitor and diagnostic_aggregator read.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

from robot_agent.drivers.ros2_params import qos

if TYPE_CHECKING:
    from robot_agent.drivers.ros2 import Ros2Driver

ERROR_STATES = ("stopped_timeout", "stopped_session")
WARN_STATES = ("stopped_stale", "edge_full", "shield_slow", "shield_stop")


def agent_status(robot_id: str, health: dict[str, Any] | None) -> DiagnosticStatus:
    """The agent's DiagnosticStatus from RobotAgent.health() (None: no agent yet)."""
    status = DiagnosticStatus(name=f"sacp_agent: {robot_id}", hardware_id=robot_id)
    if health is None:
        status.level, status.message = DiagnosticStatus.STALE, "agent not running"
        return status
    watchdog, state = health["watchdog"], health["state"]
    if watchdog in ERROR_STATES:
        status.level = DiagnosticStatus.ERROR
        status.message = f"stopped: {watchdog}"
    elif watchdog in WARN_STATES or state in WARN_STATES or health["shield"] != "clear":
        status.level = DiagnosticStatus.WARN
        status.message = state if state in WARN_STATES else watchdog
    else:
        status.level, status.message = DiagnosticStatus.OK, state
    age, trip = health["command_age"], health["round_trip"]
    values = {
        "watchdog": watchdog,
        "state": state,
        "command_age_s": "none" if age is None else f"{age:.3f}",
        "edge_link": "connected" if health["edge_link"] else "lost",
        "edge_services_alive": str(health["edge_services"]),
        "shield": health["shield"],
        "shield_interventions": str(health["shield_interventions"]),
        "watchdog_stops": str(health["watchdog_stops"]),
        "round_trip_s": "none" if trip is None else f"{trip:.3f}",
    }
    status.values = [KeyValue(key=k, value=v) for k, v in values.items()]
    return status


class DiagnosticsPublisher:
    """Publishes agent_status on `topic` every `period_s` while the node is active."""

    def __init__(self, driver: Ros2Driver, topic: str, period_s: float) -> None:
        self._driver = driver
        node = driver.node
        self._pub = node.create_lifecycle_publisher(DiagnosticArray, topic, qos("reliable", 10))
        self._timer = node.create_timer(period_s, self._publish)

    def _publish(self) -> None:
        d = self._driver
        if not d.active or d.closed:
            return
        health = d.agent.health() if d.agent is not None else None
        array = DiagnosticArray(status=[agent_status(d.robot_id, health)])
        array.header.stamp = d.node.get_clock().now().to_msg()
        self._pub.publish(array)

    def close(self) -> None:
        node = self._driver.node
        node.destroy_timer(self._timer)
        node.destroy_lifecycle_publisher(self._pub)
