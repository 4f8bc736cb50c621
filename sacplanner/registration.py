"""Gymnasium registration of the training environment."""

from __future__ import annotations

ENV_ID = "sacplanner/PolarNav-v0"


def register_envs() -> None:
    """Register the env where gymnasium is installed (the `train` extra); a no-op elsewhere."""
    try:
        import gymnasium as gym
    except ModuleNotFoundError as err:  # the thin agent install has no training
        if err.name != "gymnasium":
            raise
        return

    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point="training.env:PolarNavEnv")
