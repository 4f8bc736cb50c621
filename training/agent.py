"""SAC with the RAD and DrQ image augmentations, in one file.

- twin critics on encoder features + action, target critics (and encoder) as an EMA
  (tau every ``target_update_every`` updates), actor every ``actor_update_every``;
- learned temperature with target entropy -|A| (optionally floored, so exploration
  cannot collapse);
- the encoder is trained by the critic loss only; the actor sees detached features (or,
  with ``actor_encoder``, the actor has an encoder of its own, trained by the actor loss
  and the BC terms: features shaped by the critic alone lose the geometry imitation needs);
- RAD: a random shift before every encoder pass; DrQ: additionally the critic target
  averaged over K augmentations and the Q loss over M;
- optional behaviour-cloning terms on demonstrations: one decaying to zero, one lasting
  but Q-filtered (applied only where Q(s, a_expert) > Q(s, actor mean)).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from common.host import cpu_flags
from services.inference.policy import Actor, Encoder, NetworkConfig, PolicyNetwork, mlp
from training.augment import random_shift


@dataclass
class AgentConfig:
    algo: Literal["sac", "rad", "drq"] = "drq"
    """sac: no augmentation; rad: random shift; drq: shift + K/M averaging."""
    lr: float = 1e-3
    """Adam learning rate of actor, critic and temperature (paper: 1e-3)."""
    gamma: float = 0.99
    """Discount factor (paper: 0.99)."""
    tau: float = 0.01
    """EMA rate of the target critic and encoder (paper: 0.01)."""
    target_update_every: int = 2
    """Updates between target EMA steps (paper: 2)."""
    actor_update_every: int = 2
    """Updates between actor and temperature steps (paper: 2)."""
    init_temperature: float = 0.1
    """Initial entropy temperature alpha."""
    alpha_min: float = 0.0
    """Floor on alpha (0: none, the paper's SAC)."""
    target_entropy: float | None = None
    """Target entropy; None: -|A|."""
    k_aug: int = 2
    """DrQ: augmentations averaged in the critic target (paper: K=2)."""
    m_aug: int = 2
    """DrQ: augmentations averaged in the Q loss."""
    pad: int = 4
    """Random-shift amplitude, pixels (paper: +-4)."""
    bf16: bool | None = False
    """bf16 autocast for the encoders' convolutions; None: where the hardware has bf16
    units. Only the convolutions: autocast around the MLPs too re-cast their weights on
    every pass, an eighth of an edge-cpu DrQ update in a profile (docs/results.md)."""
    channels_last: bool | None = False
    """Channels-last memory format for the convolutions."""
    bc_weight: float = 0.0
    """Initial weight of the behaviour-cloning loss on demonstrations."""
    bc_decay_updates: int = 20000
    """Updates over which the BC weight decays linearly to ``bc_floor``."""
    bc_floor: float = 0.0
    """Weight the (unfiltered) BC term keeps after its decay (0: it ends)."""
    critic_warmup_updates: int = 0
    """Updates at the start of SAC in which only the critic learns: it first values the
    (behaviour-cloned) policy it is given, before the actor follows its gradient."""
    bc_filtered_weight: float = 0.0
    """Weight of a lasting BC term that counts only where the critic rates the expert's
    action above the actor's (a Q-filter): the expert is followed where it is better,
    and overruled where it is not (e.g. the shortest path walking into a pedestrian)."""
    actor_encoder: bool = False
    """The actor gets its own encoder (trained by the actor loss and the BC terms) instead of
    reading the critic's features detached (the paper's DrQ). Measured on the edge-cpu state:
    behaviour cloning that trains the encoder copies the planner through tight turns, but
    during SAC the critic loss reshapes a shared encoder under the cloned actor."""
    served_ema: float = 0.0
    """EMA rate, per actor step, of the served copy of the actor's encoder + actor (0: serve
    the live actor). Between 5-minute checkpoints the live actor's success moves by several
    points (82-98% on 300 validation episodes); an average of its recent weights is steadier
    (93.5% live, 96.0% averaged on 1,000; docs/results.md)."""
    network: NetworkConfig = field(default_factory=NetworkConfig)


def bf16_supported(device: torch.device) -> bool:
    """bf16 pays only with hardware for it: AVX-512 BF16 / AMX on x86, or a CUDA GPU."""
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    return bool(cpu_flags() & {"avx512_bf16", "amx_bf16"})


class Critic(nn.Module):
    def __init__(self, cfg: NetworkConfig):
        super().__init__()
        self.q1 = mlp(cfg.feature_dim + 2, cfg.hidden_dim, 1, cfg.mlp_layers)
        self.q2 = mlp(cfg.feature_dim + 2, cfg.hidden_dim, 1, cfg.mlp_layers)

    def forward(self, features: torch.Tensor, action_unit: torch.Tensor):
        x = torch.cat([features, action_unit], dim=-1)
        return self.q1(x).float().squeeze(-1), self.q2(x).float().squeeze(-1)


class SACAgent:
    def __init__(self, cfg: AgentConfig, device: torch.device | str = "cpu", seed: int = 0):
        self.cfg = cfg
        self.device = torch.device(device)
        torch.manual_seed(seed)
        net = cfg.network
        self.encoder = Encoder(net).to(self.device)
        self.actor = Actor(net).to(self.device)
        self.critic = Critic(net).to(self.device)
        # The actor's encoder: the critic's own unless configured apart.
        self.actor_encoder = Encoder(net).to(self.device) if cfg.actor_encoder else self.encoder
        self.encoder_target = copy.deepcopy(self.encoder).requires_grad_(False)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.bf16 = bf16_supported(self.device) if cfg.bf16 is None else cfg.bf16
        self.channels_last = self.bf16 if cfg.channels_last is None else cfg.channels_last
        for m in {self.encoder, self.encoder_target, self.actor_encoder}:
            if self.channels_last:
                m.to(memory_format=torch.channels_last)
            m.conv_dtype = torch.bfloat16 if self.bf16 else None
        self.log_alpha = torch.tensor(
            math.log(cfg.init_temperature), device=self.device, requires_grad=True
        )
        self.target_entropy = -2.0 if cfg.target_entropy is None else cfg.target_entropy
        self.critic_opt = torch.optim.Adam(
            list(self.critic.parameters()) + list(self.encoder.parameters()), lr=cfg.lr
        )
        self.actor_opt = torch.optim.Adam(self._actor_parameters(), lr=cfg.lr)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=cfg.lr, betas=(0.5, 0.999))
        self.updates = 0
        self.generator = torch.Generator(device=self.device).manual_seed(seed)
        self.served = self._live_copy() if cfg.served_ema > 0 else None

    def _actor_parameters(self) -> list[nn.Parameter]:
        own = list(self.actor_encoder.parameters()) if self.cfg.actor_encoder else []
        return own + list(self.actor.parameters())

    # -- acting --------------------------------------------------------------------------
    @property
    def alpha(self) -> torch.Tensor:
        """The temperature in use (no gradient: log_alpha is trained by its own loss)."""
        return self.log_alpha.detach().exp().clamp(min=self.cfg.alpha_min)

    def _prep(self, obs: torch.Tensor) -> torch.Tensor:
        if self.channels_last:
            return obs.contiguous(memory_format=torch.channels_last)
        return obs

    @torch.no_grad()
    def act(self, obs: np.ndarray, sample: bool = True) -> np.ndarray:
        """Actions (SI units) for a batch of uint8 states; ``sample`` False gives the mean."""
        x = torch.as_tensor(obs, device=self.device)
        single = x.ndim == 3
        if single:
            x = x[None]
        f = self.actor_encoder(self._prep(x))
        a, _, mean = self.actor.sample(f, self.generator)
        out = (a if sample else mean).float().cpu().numpy()
        return out[0] if single else out

    def _live_copy(self) -> PolicyNetwork:
        net = PolicyNetwork(self.cfg.network).to(self.device)
        net.encoder.load_state_dict(self.actor_encoder.state_dict())
        net.actor.load_state_dict(self.actor.state_dict())
        return net.requires_grad_(False)

    def policy_network(self, live: bool = False) -> PolicyNetwork:
        """A copy of encoder + actor, what deployment serves: the EMA copy where configured
        (``live``: the actor as it is now)."""
        if self.served is None or live:
            return self._live_copy()
        return copy.deepcopy(self.served)

    @torch.no_grad()
    def _update_served(self) -> None:
        pairs = ((self.served.encoder, self.actor_encoder), (self.served.actor, self.actor))
        for avg, net in pairs:
            for pa, p in zip(avg.parameters(), net.parameters(), strict=True):
                pa.lerp_(p, self.cfg.served_ema)

    # -- learning ------------------------------------------------------------------------
    def _aug(self, obs: torch.Tensor, copies: int) -> torch.Tensor:
        """``copies`` independently shifted versions stacked along the batch."""
        if self.cfg.algo == "sac":
            return obs.repeat(copies, 1, 1, 1)
        return random_shift(obs.repeat(copies, 1, 1, 1), self.cfg.pad, self.generator)

    def update(
        self, batch: dict[str, torch.Tensor], demo: dict[str, torch.Tensor] | None = None
    ) -> dict[str, float]:
        cfg = self.cfg
        k = cfg.k_aug if cfg.algo == "drq" else 1
        m = cfg.m_aug if cfg.algo == "drq" else 1
        obs, action = batch["obs"], batch["action"]
        b = obs.shape[0]
        a_unit = self.actor.unscale(action)
        metrics: dict[str, float] = {}

        with torch.no_grad():
            nxt = self._prep(self._aug(batch["next_obs"], k))
            a_next, logp_next, _ = self.actor.sample(self.actor_encoder(nxt), self.generator)
            tq1, tq2 = self.critic_target(self.encoder_target(nxt), self.actor.unscale(a_next))
            soft = torch.min(tq1, tq2) - self.alpha * logp_next.float()
            soft = soft.view(k, b).mean(0)
            target = batch["reward"] + batch["not_done"] * batch["discount"] * soft

        seen = self._prep(self._aug(obs, m))
        f = self.encoder(seen)
        q1, q2 = self.critic(f, a_unit.repeat(m, 1))
        tgt = target.repeat(m)
        critic_loss = F.mse_loss(q1, tgt) + F.mse_loss(q2, tgt)
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_opt.step()
        metrics.update(
            critic_loss=critic_loss.item(), q=q1.mean().item(), target=target.mean().item()
        )

        warming = self.updates < cfg.critic_warmup_updates
        if self.updates % cfg.actor_update_every == 0 and not warming:
            metrics.update(self._update_actor(f[:b].detach(), seen[:b], demo))
        if self.updates % cfg.target_update_every == 0:
            self.soft_update()
        self.updates += 1
        return metrics

    def bc_weight(self) -> float:
        c = self.cfg
        decaying = 0.0
        if c.bc_weight > 0 and c.bc_decay_updates > 0:
            decaying = c.bc_weight * max(0.0, 1.0 - self.updates / c.bc_decay_updates)
        return max(decaying, c.bc_floor)

    def bc_active(self) -> bool:
        return self.bc_weight() > 0 or self.cfg.bc_filtered_weight > 0

    def _actor_features(self, obs: torch.Tensor, critic_features: torch.Tensor) -> torch.Tensor:
        """What the actor acts on: its own encoder's features of ``obs`` (with gradient), or
        the critic's, detached, as given."""
        return self.actor_encoder(obs) if self.cfg.actor_encoder else critic_features

    def _update_actor(
        self, critic_features: torch.Tensor, obs: torch.Tensor, demo
    ) -> dict[str, float]:
        """``critic_features``: the critic encoder's (detached) features of the augmented
        ``obs`` the critic was just trained on."""
        a, logp, _ = self.actor.sample(self._actor_features(obs, critic_features), self.generator)
        q1, q2 = self.critic(critic_features, self.actor.unscale(a))
        logp = logp.float()
        actor_loss = (self.alpha * logp - torch.min(q1, q2)).mean()
        out = {}
        w, wf = self.bc_weight(), self.cfg.bc_filtered_weight
        if demo is not None and (w > 0 or wf > 0):
            target_unit = self.actor.unscale(demo["action"]).clamp(-0.999, 0.999)
            demo_obs = self._prep(self._aug(demo["obs"], 1))
            with torch.no_grad():
                fd = self.encoder(demo_obs)
            mu, _ = self.actor(self._actor_features(demo_obs, fd))
            pred = torch.tanh(mu.float())
            err = (pred - target_unit).pow(2).mean(-1)
            bc = err.mean()
            actor_loss = actor_loss + w * bc
            out["bc_loss"] = bc.item()
            if wf > 0:
                with torch.no_grad():
                    qe = torch.min(*self.critic(fd, target_unit))
                    qp = torch.min(*self.critic(fd, pred.detach()))
                keep = (qe > qp).float()
                actor_loss = actor_loss + wf * (keep * err).mean()
                out["bc_kept"] = keep.mean().item()
        self.actor_opt.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.actor_opt.step()
        if self.served is not None:
            self._update_served()
        alpha_loss = (self.log_alpha.exp() * (-logp.detach() - self.target_entropy)).mean()
        self.alpha_opt.zero_grad(set_to_none=True)
        alpha_loss.backward()
        self.alpha_opt.step()
        out.update(
            actor_loss=actor_loss.item(), alpha=self.alpha.item(), entropy=-logp.mean().item()
        )
        return out

    @torch.no_grad()
    def soft_update(self) -> None:
        tau = self.cfg.tau
        for net, tgt in ((self.critic, self.critic_target), (self.encoder, self.encoder_target)):
            for p, tp in zip(net.parameters(), tgt.parameters(), strict=True):
                tp.lerp_(p, tau)

    def pretrain_bc(self, demo_sampler, updates: int) -> float:
        """Behaviour cloning of encoder + actor on demonstrations (before SAC). Returns the loss."""
        opt = torch.optim.Adam(
            list(self.actor_encoder.parameters()) + list(self.actor.parameters()), lr=self.cfg.lr
        )
        loss = torch.tensor(0.0)
        for _ in range(updates):
            demo = demo_sampler()
            mu, _ = self.actor(self.actor_encoder(self._prep(self._aug(demo["obs"], 1))))
            loss = F.mse_loss(
                torch.tanh(mu.float()), self.actor.unscale(demo["action"]).clamp(-0.999, 0.999)
            )
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        # The critic starts from the cloned features too (the same object when shared).
        self.encoder.load_state_dict(self.actor_encoder.state_dict())
        self.encoder_target.load_state_dict(self.encoder.state_dict())
        if self.served is not None:  # the average starts from the cloned actor
            self.served = self._live_copy()
        return float(loss.item())

    # -- checkpoints ---------------------------------------------------------------------
    def state_dict(self) -> dict:
        own = {"actor_encoder": self.actor_encoder.state_dict()} if self.cfg.actor_encoder else {}
        if self.served is not None:
            own["served"] = self.served.state_dict()
        return own | {
            "encoder": self.encoder.state_dict(),
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "encoder_target": self.encoder_target.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "log_alpha": self.log_alpha.detach(),
            "critic_opt": self.critic_opt.state_dict(),
            "actor_opt": self.actor_opt.state_dict(),
            "alpha_opt": self.alpha_opt.state_dict(),
            "updates": self.updates,
            "generator": self.generator.get_state(),
        }

    def load_state_dict(self, state: dict) -> None:
        names = ["encoder", "actor", "critic", "encoder_target", "critic_target"]
        for name in names + (["actor_encoder"] if self.cfg.actor_encoder else []):
            getattr(self, name).load_state_dict(state[name])
        if self.served is not None:
            self.served.load_state_dict(state["served"])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        for name in ("critic_opt", "actor_opt", "alpha_opt"):
            getattr(self, name).load_state_dict(state[name])
        self.updates = int(state["updates"])
        self.generator.set_state(state["generator"])
