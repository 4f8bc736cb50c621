"""SACPlanner Edge: the CLI and the gymnasium registration."""

from sacplanner.registration import ENV_ID, register_envs

register_envs()

__all__ = ["ENV_ID", "register_envs"]
