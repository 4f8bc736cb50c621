"""The served policy: the paper's convolutional encoder and the SAC actor.

Training imports these modules (train what you serve); deployment loads a
checkpoint into them and acts with the mean of the squashed Gaussian.
"""

from __future__ import annotations

import io
import math
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from common.polar import StateParams
from common.robot import DEFAULT_ROBOT
from services.inference.checkpoint import (
    NetworkSizes,
    PolicyMeta,
    check_model_card,
    policy_file_blob,
    read_policy_file,
)

LOG_STD_MIN, LOG_STD_MAX = -10.0, 2.0


@dataclass
class NetworkConfig:
    """Network sizes. Paper: four 3x3 convs of 32 filters (stride 1: ``conv_strides``
    has one stride per conv, the first configurable as the paper's), 50 features,
    actor and critic MLPs of "4 fully connected layers of 1024 hidden units", read
    here as 4 linear layers in total (3 hidden layers of 1024, then the output)."""

    obs_shape: tuple[int, int, int] = (2, 32, 32)
    conv_filters: int = 32
    conv_strides: tuple[int, ...] = (1, 1, 1, 1)
    feature_dim: int = 50
    hidden_dim: int = 1024
    mlp_layers: int = 4
    action_low: tuple[float, float] = DEFAULT_ROBOT.limits.action_low
    action_high: tuple[float, float] = DEFAULT_ROBOT.limits.action_high

    @classmethod
    def serving(cls, meta: PolicyMeta) -> NetworkConfig:
        """The network a policy file describes, its input the states it was trained on."""
        return cls(
            obs_shape=meta.obs_shape,
            **meta.network.model_dump(),
            action_low=meta.action_low,
            action_high=meta.action_high,
        )

    def policy_meta(
        self, state: StateParams, frame_stack: int, frame_gap: int, dt: float
    ) -> PolicyMeta:
        """This network's ``PolicyMeta`` when fed ``frame_stack`` of these states; refused
        where its input shape is not theirs."""
        meta = PolicyMeta(
            network=NetworkSizes(
                conv_filters=self.conv_filters,
                conv_strides=self.conv_strides,
                feature_dim=self.feature_dim,
                hidden_dim=self.hidden_dim,
                mlp_layers=self.mlp_layers,
            ),
            state=state,
            frame_stack=frame_stack,
            frame_gap=frame_gap,
            dt=dt,
            action_low=self.action_low,
            action_high=self.action_high,
        )
        if tuple(self.obs_shape) != meta.obs_shape:
            raise ValueError(
                f"network input {tuple(self.obs_shape)} is not the stacked state's: "
                f"{frame_stack} x {meta.state_shape} = {meta.obs_shape}"
            )
        return meta


class Encoder(nn.Module):
    """Convs -> flatten -> linear -> LayerNorm -> tanh (the paper's encoder).

    ``conv_dtype``: where set (training sets bfloat16 on hardware with bf16 units), the
    convolutions run under autocast to it; the head and everything after stay fp32.
    """

    conv_dtype: torch.dtype | None = None

    def __init__(self, cfg: NetworkConfig):
        super().__init__()
        c, h, w = cfg.obs_shape
        layers: list[nn.Module] = []
        for i, stride in enumerate(cfg.conv_strides):
            layers += [
                nn.Conv2d(c if i == 0 else cfg.conv_filters, cfg.conv_filters, 3, stride=stride),
                nn.ReLU(inplace=True),
            ]
        self.convs = nn.Sequential(*layers)
        with torch.no_grad():
            n = self.convs(torch.zeros(1, c, h, w)).numel()
        self.head = nn.Sequential(
            nn.Linear(n, cfg.feature_dim), nn.LayerNorm(cfg.feature_dim), nn.Tanh()
        )

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        # uint8 images in, features out
        if self.conv_dtype is None:
            return self.head(self.convs(obs.float() / 255.0).flatten(1))
        # Scaled in the convolutions' dtype: the autocast would cast an fp32 copy anyway.
        x = obs.to(self.conv_dtype).mul_(1.0 / 255.0)
        with torch.autocast(x.device.type, dtype=self.conv_dtype):
            maps = self.convs(x)
        return self.head(maps.float().flatten(1))


def mlp(inp: int, hidden: int, out: int, layers: int) -> nn.Sequential:
    dims = [inp] + [hidden] * (layers - 1) + [out]
    mods: list[nn.Module] = []
    for i in range(len(dims) - 1):
        mods.append(nn.Linear(dims[i], dims[i + 1]))
        if i < len(dims) - 2:
            mods.append(nn.ReLU())
    return nn.Sequential(*mods)


class Actor(nn.Module):
    """Gaussian policy on encoder features, squashed by tanh, scaled to the action limits."""

    def __init__(self, cfg: NetworkConfig):
        super().__init__()
        self.net = mlp(cfg.feature_dim, cfg.hidden_dim, 4, cfg.mlp_layers)
        low = torch.tensor(cfg.action_low, dtype=torch.float32)
        high = torch.tensor(cfg.action_high, dtype=torch.float32)
        self.register_buffer("action_scale", (high - low) / 2)
        self.register_buffer("action_bias", (high + low) / 2)

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mu, log_std = self.net(features).float().chunk(2, dim=-1)
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (torch.tanh(log_std) + 1)
        return mu, log_std

    def scale(self, squashed: torch.Tensor) -> torch.Tensor:
        return squashed * self.action_scale + self.action_bias

    def unscale(self, action: torch.Tensor) -> torch.Tensor:
        return (action - self.action_bias) / self.action_scale

    def sample(self, features: torch.Tensor, generator: torch.Generator | None = None):
        """Reparameterised sample: (action in SI units, log-prob, deterministic action).
        ``generator``: the noise's source (training passes its own, for reproducible runs)."""
        mu, log_std = self(features)
        std = log_std.exp()
        noise = torch.randn(mu.shape, generator=generator, dtype=mu.dtype, device=mu.device)
        u = mu + std * noise
        squashed = torch.tanh(u)
        log_prob = (-0.5 * ((u - mu) / std) ** 2 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        log_prob = log_prob - (
            torch.log(1 - squashed.pow(2) + 1e-6) + torch.log(self.action_scale)
        ).sum(-1)
        return self.scale(squashed), log_prob, self.scale(torch.tanh(mu))


class PolicyNetwork(nn.Module):
    """What is served: encoder + actor."""

    def __init__(self, cfg: NetworkConfig):
        super().__init__()
        self.cfg = cfg
        self.encoder = Encoder(cfg)
        self.actor = Actor(cfg)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Deterministic actions (the mean, squashed and scaled) for a batch of states."""
        mu, _ = self.actor(self.encoder(obs))
        return self.actor.scale(torch.tanh(mu))


def pick_device(prefer: str = "auto") -> torch.device:
    if prefer == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(prefer)


class SACPolicy:
    """Deployment wrapper: a network, the ``PolicyMeta`` of the states it takes, and the
    run's training record (a dict, typed by ``training``); acts deterministically."""

    def __init__(
        self,
        network: PolicyNetwork,
        meta: PolicyMeta,
        device: torch.device | None = None,
        training: dict | None = None,
    ):
        _check_described(network, meta)
        self.device = device or pick_device()
        self.network = network.to(self.device).eval()
        self.meta = meta
        self.training = training or {}
        self._served: Any = None  # the onnxruntime session, built at the first act (CPU)

    @property
    def obs_shape(self) -> tuple[int, int, int]:
        return self.meta.obs_shape

    @classmethod
    def load(cls, path: str | Path, device: str = "auto", check_card: bool = False) -> SACPolicy:
        """The policy of a file; ``check_card`` (serving): refused where the model card's
        report beside it was made for other weights."""
        dev = pick_device(device)
        if check_card:
            check_model_card(path)
        file = read_policy_file(path, dev)
        net = PolicyNetwork(NetworkConfig.serving(file.meta))
        net.load_state_dict(file.weights)
        return cls(net, file.meta, dev, file.training)

    @torch.no_grad()
    def act(self, states: np.ndarray) -> np.ndarray:
        """(B, C, H, W) uint8 -> (B, 2) float32 (v, w); a single state gives (2,)."""
        single = states.ndim == 3
        batch = np.asarray(states[None] if single else states)
        if tuple(batch.shape[1:]) != self.obs_shape:
            raise ValueError(f"state shape {tuple(batch.shape[1:])} != policy's {self.obs_shape}")
        if self._on_session() and batch.dtype == np.uint8:
            a = self._session().run(None, {OBS_INPUT: np.ascontiguousarray(batch)})[0]
        else:
            a = self.network(torch.as_tensor(batch, device=self.device)).float().cpu().numpy()
        return a[0] if single else a

    def warm_up(self, max_batch: int) -> None:
        """Act once on every batch size up to ``max_batch``: the first pass of each size
        builds its kernels (1-3 ms more than the next on a 2-core EPYC), which no served
        tick should wait for."""
        for size in range(1, max_batch + 1):
            self.act(np.zeros((size, *self.obs_shape), np.uint8))

    def _on_session(self) -> bool:
        """On the CPU the network runs as an ONNX Runtime session: a policy this small
        spends most of a PyTorch forward pass in per-operator overhead, and the session
        acts in a quarter of the time at batch 1 and half at 8-32 (0.13 against 0.56 ms and
        2.4 against 5.2 ms on the 2-core EPYC host; docs/results.md), the same actions to
        within float rounding (5e-7; tests/test_shipped_model.py). Elsewhere, or with
        autocast convolutions, the modules."""
        return self.device.type == "cpu" and self.network.encoder.conv_dtype is None

    def _session(self) -> Any:
        if self._served is None:
            self._served = _inference_session(self.network, self.obs_shape)
        return self._served


OBS_INPUT = "obs"  # the served session's input: (B, C, H, W) uint8 states


def _inference_session(network: PolicyNetwork, obs_shape: tuple[int, ...]) -> Any:
    """``network`` exported to ONNX (in memory, any batch size) and loaded for CPU inference
    on one thread: an edge runs one worker per core, and these layers are too small for
    more threads to pay. The exporter's notices (its TorchScript path is deprecated
    upstream; with torch pinned it stays what it is) are kept out of the edge's log."""
    import onnxruntime

    example = torch.zeros((1, *obs_shape), dtype=torch.uint8)
    graph = io.BytesIO()
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            network,
            example,
            graph,
            input_names=[OBS_INPUT],
            output_names=["action"],
            dynamic_axes={OBS_INPUT: {0: "batch"}, "action": {0: "batch"}},
            opset_version=17,
            dynamo=False,
        )
    options = onnxruntime.SessionOptions()
    options.intra_op_num_threads = options.inter_op_num_threads = 1
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return onnxruntime.InferenceSession(
        graph.getvalue(), options, providers=["CPUExecutionProvider"]
    )


def policy_blob(network: PolicyNetwork, meta: PolicyMeta, training: dict) -> dict:
    """What ``torch.save`` writes for a deployment checkpoint of ``network``."""
    _check_described(network, meta)
    return policy_file_blob(network.state_dict(), meta, training)


def _check_described(network: PolicyNetwork, meta: PolicyMeta) -> None:
    if network.cfg != NetworkConfig.serving(meta):
        raise ValueError(f"network {network.cfg} is not the one its meta describes")
