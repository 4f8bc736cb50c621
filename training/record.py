"""The training record a policy file carries: which run made the policy, how and where.

Serving reads only the file's ``PolicyMeta`` (services/inference/checkpoint.py); the
record is read here, by the model card, ``sacplanner average`` and resumed runs.
Fields a run before them did not record are None (or empty).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import torch
from pydantic import BaseModel, ConfigDict, field_validator

from common.polar import StateParams
from services.inference.checkpoint import (
    PolicyMeta,
    policy_file_blob,
    read_policy_file,
    validated,
)
from training.env import EnvParams
from training.presets import TrainConfig

# The preset name of a run whose config predates TrainConfig.name.
UNRECORDED = "unrecorded"


class Machine(BaseModel):
    """Where a run (or a resumed part of it) trained, and in which precision."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    cpu: str = "not recorded"
    cpus: int | None = None
    torch_threads: int | None = None
    torch: str | None = None
    device: str | None = None
    conv_precision: Literal["bf16", "fp32"] | None = None
    channels_last: bool = False


class AveragedSource(BaseModel):
    """One of the policies an averaged policy is the weight mean of."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    path: str
    episodes: int | None = None
    updates: int | None = None
    wall_s: float | None = None


class TrainingRecord(BaseModel):
    model_config = ConfigDict(extra="forbid")

    seed: int | None = None
    algo: str | None = None
    episodes: int | None = None
    env_steps: int | None = None
    updates: int = 0
    wall_s: float = 0.0
    machines: list[Machine] = []
    config: TrainConfig | None = None
    averaged_from: list[AveragedSource] = []

    @field_validator("config", mode="before")
    @classmethod
    def _name_unrecorded(cls, config):
        if isinstance(config, dict) and "name" not in config:
            return config | {"name": UNRECORDED}
        return config


def served_meta(cfg: TrainConfig) -> PolicyMeta:
    """The ``PolicyMeta`` of the policy a run of ``cfg`` trains; refused where the
    network's input is not the env's stacked state."""
    env = cfg.env
    return cfg.agent.network.policy_meta(served_state(env), env.frame_stack, env.frame_gap, env.dt)


def served_state(env: EnvParams) -> StateParams:
    """The state image the env's observations are, as a server builds it."""
    if env.obs == "lidar":
        raise ValueError("a policy on lidar observations has no image state to serve")
    return env.state.model_copy(update={"kind": env.obs})


@dataclass(frozen=True)
class RecordedPolicy:
    """A policy file read with its training record typed."""

    weights: dict[str, torch.Tensor]
    meta: PolicyMeta
    record: TrainingRecord

    def blob(self) -> dict:
        """What ``torch.save`` writes for it."""
        return policy_file_blob(self.weights, self.meta, self.record.model_dump(mode="json"))


def read_recorded_policy(path: str | Path) -> RecordedPolicy:
    file = read_policy_file(path, "cpu")
    record = validated(
        path, "training record", lambda: TrainingRecord.model_validate(file.training)
    )
    return RecordedPolicy(file.weights, file.meta, record)
