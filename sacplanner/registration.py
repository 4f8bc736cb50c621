"""Gymnasium registration of the training environment."""

from __future__ import annotations

ENV_ID = "sacplanner/PolarNav-v0"


def register_envs() -> None:
    import gymnasium as gym

    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point="training.env:PolarNavEnv")
