"""What a policy file tells the server about its policy (``PolicyMeta``), and the file.

A policy file holds the served network's weights, the ``PolicyMeta`` needed to rebuild
that network and to feed it the states it was trained on, and the run's training record.
The record is typed in ``training`` (which services do not import) and passes through
here as a plain dict.

Everything saved is tensors, dicts, lists, numbers and strings, so a file is read with
``torch.load(weights_only=True)``: loading a policy unpickles no code, and a file that asks
for any (a crafted pickle) is refused before anything of it runs.

Served, a policy file is also checked against its model card's evaluation report beside
it (``<name>.eval.json``, written by ``sacplanner eval``): the report names the sha256 of
the weights it scored, and different bytes are refused (``check_model_card``).

Two forms are read:

- ``{"weights", "policy_meta", "training"}``: what is written now.
- ``{"policy", "network_config", "meta"}``: the form of the shipped model and of runs
  saved before ``PolicyMeta``. Its state is ``meta["state"]`` shown as ``meta["obs"]``,
  its stacking ``meta["frame_stack"]`` and ``meta["config"]["env"]``'s ``frame_gap`` and
  ``dt``, and the input shape stored in ``network_config`` must agree with the one these
  give.
"""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass
from pathlib import Path
from pickle import UnpicklingError

import torch
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from torch.torch_version import TorchVersion

from common.polar import StateBuilder, StateParams
from common.robot import CONTROL_PERIOD_S

# Keys of a legacy meta that describe the served policy, not the run.
LEGACY_POLICY_KEYS = ("obs", "state", "frame_stack")


class PolicyFileError(ValueError):
    """A file that is not a readable policy, or whose metadata is wrong (the field named)."""


class NetworkSizes(BaseModel):
    """The served network's layers; its input shape is the state's (``PolicyMeta``)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    conv_filters: int = Field(ge=1)
    conv_strides: tuple[int, ...] = Field(min_length=1)
    feature_dim: int = Field(ge=1)
    hidden_dim: int = Field(ge=1)
    mlp_layers: int = Field(ge=1)


class PolicyMeta(BaseModel):
    """All that serving needs besides the weights: the network, the state it sees, how
    states are stacked, and the action range its tanh is scaled to."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    network: NetworkSizes
    state: StateParams = Field(description="The state image; its kind is the image's kind.")
    frame_stack: int = Field(ge=1, description="States stacked on the channels.")
    frame_gap: int = Field(ge=1, description="Control periods between stacked states.")
    dt: float = Field(gt=0, description="The training env's control period, s.")
    action_low: tuple[float, float] = Field(description="(v, w) at tanh = -1.")
    action_high: tuple[float, float] = Field(description="(v, w) at tanh = +1.")

    @property
    def state_shape(self) -> tuple[int, int, int]:
        """(channels, height, width) of one state."""
        return StateBuilder(self.state).shape

    @property
    def obs_shape(self) -> tuple[int, int, int]:
        """The network's input: ``frame_stack`` states on the channels."""
        c, h, w = self.state_shape
        return (c * self.frame_stack, h, w)

    @property
    def stack_period(self) -> float:
        """Seconds between the stacked states, as served."""
        return self.dt * self.frame_gap


@dataclass(frozen=True)
class PolicyFile:
    weights: dict[str, torch.Tensor]
    meta: PolicyMeta
    training: dict


def policy_file_blob(weights: dict[str, torch.Tensor], meta: PolicyMeta, training: dict) -> dict:
    """What ``torch.save`` writes for a policy file."""
    return {"weights": weights, "policy_meta": meta.model_dump(mode="json"), "training": training}


def load_plain(path: str | Path, device: str | torch.device, what: str) -> object:
    """``torch.load`` of a file that may hold only tensors and plain data;
    ``PolicyFileError`` naming the call a crafted file asks for (none of it runs)."""
    try:
        # Runs since they recorded their machines hold torch.__version__, a str subclass.
        with torch.serialization.safe_globals([TorchVersion]):
            return torch.load(path, map_location=device, weights_only=True)
    except UnpicklingError as exc:
        wanted = re.search(r"GLOBAL (\S+)", str(exc))
        raise PolicyFileError(
            f"{path}: refused: loading it would call {wanted.group(1) if wanted else 'code'}, "
            f"and {what} holds only tensors and plain data (not unpickled: nothing of it ran)"
        ) from exc


def read_policy_file(path: str | Path, device: str | torch.device = "cpu") -> PolicyFile:
    """A policy file of either form; ``PolicyFileError`` where it is none or its metadata
    is wrong."""
    path = Path(path)
    blob = load_plain(path, device, "a policy file")
    if isinstance(blob, dict) and {"weights", "policy_meta"} <= blob.keys():
        meta = validated(
            path, "policy_meta", lambda: PolicyMeta.model_validate(blob["policy_meta"])
        )
        return PolicyFile(blob["weights"], meta, _dict(path, blob, "training"))
    if isinstance(blob, dict) and {"policy", "network_config"} <= blob.keys():
        legacy = _dict(path, blob, "meta")
        network = _dict(path, blob, "network_config")
        meta = validated(
            path, "legacy meta read as policy_meta", lambda: _legacy_policy_meta(network, legacy)
        )
        _check_stored_shape(path, network, meta)
        training = {k: v for k, v in legacy.items() if k not in LEGACY_POLICY_KEYS}
        return PolicyFile(blob["policy"], meta, training)
    raise PolicyFileError(f"{path}: not a sacplanner policy file")


def card_report_path(path: str | Path) -> Path:
    """Where a policy's evaluation report lies: beside it, ``<name>.eval.json``."""
    return Path(path).with_suffix(".eval.json")


def check_model_card(path: str | Path) -> str | None:
    """The sha256 of the policy file at ``path``; ``PolicyFileError`` where its model card's
    report (beside it) names other weights. None where it has no report (a run's own
    ``policy.pt``): nothing to check against."""
    path = Path(path)
    report_path = card_report_path(path)
    if not report_path.exists():
        return None
    try:
        claimed = json.loads(report_path.read_text())["policy_sha256"]
    except (ValueError, KeyError, TypeError) as exc:
        raise PolicyFileError(
            f"{report_path}: no policy_sha256 to check {path.name} against ({exc!r})"
        ) from exc
    actual = hashlib.sha256(path.read_bytes()).hexdigest()
    if actual != claimed:
        raise PolicyFileError(
            f"{path}: sha256 {actual} is not the {claimed} its model card's report "
            f"({report_path.name}) was made for: the weights were replaced or damaged; serve "
            "the file the card describes, or evaluate this one (sacplanner eval --json) first"
        )
    return actual


def _legacy_policy_meta(network: dict, meta: dict) -> PolicyMeta:
    env = _section(meta, "config", "env")
    state = dict(_section(meta, "state"))
    if meta.get("obs"):  # the run's image kind: its meta's state kept the default
        state["kind"] = meta["obs"]
    return PolicyMeta.model_validate(
        {
            "network": {k: network.get(k) for k in NetworkSizes.model_fields},
            "state": state,
            "frame_stack": meta.get("frame_stack", 1),
            "frame_gap": env.get("frame_gap", 1),
            "dt": env.get("dt", CONTROL_PERIOD_S),  # the env's default where unrecorded
            "action_low": network.get("action_low"),
            "action_high": network.get("action_high"),
        }
    )


def _check_stored_shape(path: Path, network: dict, meta: PolicyMeta) -> None:
    stored = network.get("obs_shape")
    if stored is None:
        return
    if isinstance(stored, list | tuple):
        stored = tuple(stored)
    if stored != meta.obs_shape:
        raise PolicyFileError(
            f"{path}: network_config.obs_shape {stored} is not the shape of the states the "
            f"meta describes: {meta.frame_stack} x {meta.state_shape} = {meta.obs_shape}"
        )


def _section(meta: dict, *keys: str) -> dict:
    """``meta[k1][k2]...``, {} where absent; a value that is not a dict is an error."""
    node = meta
    for depth, key in enumerate(keys, 1):
        node = node.get(key) or {}
        if not isinstance(node, dict):
            raise PolicyFileError(f"meta.{'.'.join(keys[:depth])}: not a dict")
    return node


def _dict(path: Path, blob: dict, key: str) -> dict:
    value = blob.get(key, {})
    if not isinstance(value, dict):
        raise PolicyFileError(f"{path}: {key!r} is a {type(value).__name__}, not a dict")
    return value


def validated(path: str | Path, where: str, parse):
    """``parse()``; its validation errors raised as one ``PolicyFileError`` naming each
    field (``where``: what was parsed)."""
    try:
        return parse()
    except ValidationError as exc:
        fields = "; ".join(
            f"{'.'.join(str(p) for p in err['loc'])}: {err['msg']}" for err in exc.errors()
        )
        raise PolicyFileError(f"{path}: bad {where} ({fields})") from exc
    except PolicyFileError as exc:
        raise PolicyFileError(f"{path}: {exc}") from exc
