"""The training loop: lock-step environments, n-step replay, SAC/RAD/DrQ updates,
CSV metrics, a learning curve, atomic checkpoints and exact resume."""

from __future__ import annotations

import csv
import json
import logging
import os
import time
from pathlib import Path

import numpy as np
import torch

from common.host import cpu_model
from services.inference.checkpoint import PolicyFileError, load_plain
from services.inference.policy import policy_blob
from training.agent import SACAgent
from training.demos import Expert
from training.env import PolarNavEnv
from training.presets import TrainConfig
from training.record import Machine, TrainingRecord, served_meta
from training.replay import NStepAccumulator, ReplayBuffer

log = logging.getLogger(__name__)

CSV_FIELDS = (
    "episode",
    "env_steps",
    "updates",
    "wall_s",
    "family",
    "outcome",
    "return",
    "length",
    "success_100",
    "collision_100",
    "alpha",
    "critic_loss",
    "updates_per_s",
    "phase",
)


def atomic_save(obj, path: Path) -> None:
    """Write to a temporary file, fsync, then rename: a kill never leaves half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    with open(tmp, "wb") as f:
        torch.save(obj, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def training_machine(agent: SACAgent, device: torch.device) -> Machine:
    """Where a run (or a resumed part of it) trains, and in which precision."""
    return Machine(
        cpu=cpu_model(),
        cpus=os.cpu_count(),
        torch_threads=torch.get_num_threads(),
        torch=torch.__version__,
        device=torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
        conv_precision="bf16" if agent.bf16 else "fp32",
        channels_last=agent.channels_last,
    )


class Trainer:
    def __init__(self, cfg: TrainConfig, out: Path, seed: int, device: str = "cpu", progress=None):
        self.cfg, self.out, self.seed = cfg, Path(out), int(seed)
        self.device = torch.device(device)
        if self.device.type == "cpu":
            torch.set_num_threads(cfg.threads)
        # What is served, checked first: a network whose input is not the env's stacked
        # state would fail only at its first forward pass.
        self.policy_meta = served_meta(cfg)
        self.out.mkdir(parents=True, exist_ok=True)
        self.agent = SACAgent(cfg.agent, self.device, seed)
        self.machines = [training_machine(self.agent, self.device)]
        self.envs = [PolarNavEnv(cfg.env) for _ in range(cfg.num_envs)]
        shape = self.envs[0].observation_space.shape
        self.replay = ReplayBuffer(cfg.capacity, shape, self.out / "replay")
        self.demos = ReplayBuffer(max(1, cfg.demo_episodes * 200), shape, self.out / "demos")
        labelling = cfg.expert_label_prob > 0
        self.labels = ReplayBuffer(  # an empty in-memory stand-in when labelling is off
            cfg.expert_label_capacity if labelling else 1,
            shape,
            self.out / "labels" if labelling else None,
            fields=("obs", "action"),
        )
        self.expert = Expert(cfg.env.limits, cfg.expert)
        self.rng = np.random.default_rng([self.seed, 7])
        self.episodes = 0
        self.env_steps = 0
        self.wall_s = 0.0
        self.recent: list[str] = []
        self.phase = "init"
        self.progress = progress
        self.metrics: dict[str, float] = {}
        self._csv_rows = 0
        self._ups = 0.0

    # -- environments -------------------------------------------------------------------
    def _env_seed(self, i: int) -> int:
        return self.seed * 1000 + i  # disjoint per env; the eval split never meets them

    def _start_envs(self, next_index: list[int] | None = None):
        self.obs, self.acc = [], []
        self.returns = [0.0] * len(self.envs)
        for i, env in enumerate(self.envs):
            o, _ = env.reset(seed=self._env_seed(i))
            env.action_space.seed(self._env_seed(i))  # the random episodes: seeded too
            if next_index is not None:
                o, _ = env.reset(options={"index": next_index[i]})
            self.obs.append(o)
            self.acc.append(NStepAccumulator(self.cfg.n_step, self.cfg.agent.gamma))

    # -- checkpoints ----------------------------------------------------------------------
    @property
    def ckpt_path(self) -> Path:
        return self.out / "checkpoint.pt"

    def save_checkpoint(self) -> None:
        state = {
            "agent": self.agent.state_dict(),
            "replay": self.replay.state(),
            "demos": self.demos.state(),
            "labels": self.labels.state(),
            "episodes": self.episodes,
            "env_steps": self.env_steps,
            "wall_s": self.wall_s,
            "recent": self.recent,
            "phase": self.phase,
            "rng": json.dumps(self.rng.bit_generator.state),  # plain data: weights_only loads it
            "env_index": [env._index for env in self.envs],
            "torch_rng": torch.get_rng_state(),
            "csv_rows": self._csv_rows,
            "machines": [m.model_dump() for m in self.machines],
        }
        atomic_save(state, self.ckpt_path)
        record = self.record().model_dump(mode="json")
        served = policy_blob(self.agent.policy_network(), self.policy_meta, record)
        atomic_save(served, self.out / "policy.pt")
        # Every checkpoint's served policy stays, for `sacplanner average` (after the
        # checkpoint: a resumed run never finds a snapshot newer than where it resumes).
        atomic_save(served, self.out / "snapshots" / f"policy-e{self.episodes:05d}.pt")
        if self.agent.served is not None:  # the live actor too, to measure what the EMA buys
            live = policy_blob(self.agent.policy_network(live=True), self.policy_meta, record)
            atomic_save(live, self.out / "policy-live.pt")
        self.plot_curve()
        log.info("checkpoint at episode %d, %d updates", self.episodes, self.agent.updates)

    def load_checkpoint(self) -> bool:
        if not self.ckpt_path.exists():
            return False
        state = load_plain(self.ckpt_path, self.device, "a training checkpoint")
        self.agent.load_state_dict(state["agent"])
        self.replay.restore(state["replay"])
        self.demos.restore(state["demos"])
        self.labels.restore(state.get("labels", {"size": 0, "ptr": 0}))
        self.episodes, self.env_steps = state["episodes"], state["env_steps"]
        self.wall_s, self.recent, self.phase = state["wall_s"], state["recent"], state["phase"]
        if not isinstance(state["rng"], str):
            raise PolicyFileError(
                f"{self.ckpt_path}: its generator state is a pickle (a checkpoint written "
                "before they were plain JSON): not unpickled; start the run anew"
            )
        self.rng.bit_generator.state = json.loads(state["rng"])
        torch.set_rng_state(state["torch_rng"])
        self._truncate_csv(state["csv_rows"])
        # A run resumed elsewhere lists each machine it trained on, in order.
        here = self.machines[-1]
        self.machines = [Machine.model_validate(m) for m in state.get("machines", [{}])]
        if self.machines[-1] != here:
            self.machines.append(here)
        self._start_envs(state["env_index"])
        return True

    def record(self) -> TrainingRecord:
        """The run so far, as its policy files carry it."""
        return TrainingRecord(
            seed=self.seed,
            algo=self.cfg.agent.algo,
            episodes=self.episodes,
            env_steps=self.env_steps,
            updates=self.agent.updates,
            wall_s=round(self.wall_s, 1),
            machines=self.machines,
            config=self.cfg,
        )

    # -- metrics ----------------------------------------------------------------------------
    @property
    def csv_path(self) -> Path:
        return self.out / "metrics.csv"

    def _truncate_csv(self, rows: int) -> None:
        """Drop rows written after the checkpoint being resumed."""
        if not self.csv_path.exists():
            self._csv_rows = 0
            return
        with open(self.csv_path, newline="") as f:
            lines = list(csv.reader(f))
        with open(self.csv_path, "w", newline="") as f:
            csv.writer(f).writerows(lines[: rows + 1])
        self._csv_rows = rows

    def _log_episode(self, family: str, outcome: str, ret: float, length: int) -> None:
        self.episodes += 1
        self.recent = (self.recent + [outcome])[-100:]
        new = not self.csv_path.exists()
        row = {
            "episode": self.episodes,
            "env_steps": self.env_steps,
            "updates": self.agent.updates,
            "wall_s": round(self.wall_s, 2),
            "family": family,
            "outcome": outcome,
            "return": round(ret, 3),
            "length": length,
            "success_100": self.success_rate(),
            "collision_100": self.recent.count("collision") / len(self.recent),
            "alpha": round(self.agent.alpha.item(), 5),
            "critic_loss": round(self.metrics.get("critic_loss", float("nan")), 4),
            "updates_per_s": round(self._ups, 2),
            "phase": self.phase,
        }
        with open(self.csv_path, "a", newline="") as f:
            w = csv.DictWriter(f, CSV_FIELDS)
            if new:
                w.writeheader()
            w.writerow(row)
        self._csv_rows += 1

    def success_rate(self) -> float:
        return self.recent.count("goal") / len(self.recent) if self.recent else 0.0

    def plot_curve(self) -> None:
        from training.curves import plot_learning_curve

        if self.csv_path.exists():
            plot_learning_curve(self.csv_path, self.out / "learning_curve.png")

    # -- the loop ----------------------------------------------------------------------------
    def _step_envs(self, actions: np.ndarray, store_demo: bool = False) -> None:
        for i, env in enumerate(self.envs):
            nxt, r, term, trunc, info = env.step(actions[i])
            self.env_steps += 1
            self.returns[i] += r
            for tr in self.acc[i].push(self.obs[i], actions[i], r, nxt, term, trunc):
                self.replay.add(*tr)
                if store_demo:
                    self._demo_episode.setdefault(i, []).append(tr)
            if term or trunc:
                if store_demo:
                    if info["outcome"] == "goal":
                        for t in self._demo_episode.get(i, []):
                            self.demos.add(*t)
                    self._demo_episode[i] = []
                self._log_episode(info["family"], info["outcome"], self.returns[i], env.steps)
                self.returns[i] = 0.0
                nxt, _ = env.reset()
            self.obs[i] = nxt

    def collect_demonstrations(self) -> None:
        self.phase = "demos"
        self._demo_episode: dict[int, list] = {}
        target = self.episodes + min(self.cfg.demo_episodes, self.cfg.episodes)
        while self.episodes < target:
            actions = np.stack([self.expert.action(env) for env in self.envs])
            t0 = time.perf_counter()
            self._step_envs(actions, store_demo=True)
            self.wall_s += time.perf_counter() - t0
            self._report()

    def label_visited_states(self) -> None:
        """Store some of the states the agent is in with the expert's action (DAgger):
        the BC terms then also cover the states the agent's own mistakes lead to."""
        p = self.cfg.expert_label_prob
        if p <= 0:
            return
        for i, env in enumerate(self.envs):
            if self.rng.random() < p:
                action = self.expert.action(env, skip_no_path=True)
                if action is not None:
                    self.labels.add(self.obs[i], action)

    def demo_batch(self):
        # Half a batch of expert actions is enough for the BC terms and halves their cost;
        # it is split between demonstration episodes and labelled visited states.
        n = max(1, self.cfg.batch_size // 2)
        if not len(self.labels):
            return self.demos.sample(n, self.rng, self.device)
        if not len(self.demos):
            return self.labels.sample(n, self.rng, self.device)
        a = self.demos.sample(n // 2, self.rng, self.device)
        b = self.labels.sample(n - n // 2, self.rng, self.device)
        return {k: torch.cat([a[k], b[k]]) for k in ("obs", "action")}

    def run(self, resume: bool = False) -> dict:
        cfg = self.cfg
        if not (resume and self.load_checkpoint()):
            if self.csv_path.exists():
                self.csv_path.unlink()
            self._start_envs()
            t0 = time.perf_counter()
            if cfg.demo_episodes > 0:
                self.collect_demonstrations()
                if cfg.bc_pretrain_updates > 0 and len(self.demos) > 0:
                    self.phase = "bc"
                    loss = self.agent.pretrain_bc(self.demo_batch, cfg.bc_pretrain_updates)
                    log.info(
                        "behaviour cloning: %d updates, loss %.4f", cfg.bc_pretrain_updates, loss
                    )
            self.wall_s += time.perf_counter() - t0
            self.phase = "random"
        last_ckpt = time.perf_counter()
        window_t, window_u = time.perf_counter(), self.agent.updates
        total = cfg.episodes  # demonstration episodes count towards the budget
        credit = 0.0
        while self.episodes < total:
            t0 = time.perf_counter()
            learning = self.episodes >= cfg.demo_episodes + cfg.random_episodes
            if learning:
                self.phase = "sac"
                actions = self.agent.act(np.stack(self.obs), sample=True)
                self.label_visited_states()
            else:
                actions = np.stack([env.action_space.sample() for env in self.envs])
            self._step_envs(actions)
            if learning and len(self.replay) >= cfg.batch_size:
                credit += cfg.updates_per_step
                while credit >= 1.0:
                    has_expert = len(self.demos) or len(self.labels)
                    demo = self.demo_batch() if has_expert and self.agent.bc_active() else None
                    self.metrics = self.agent.update(
                        self.replay.sample(cfg.batch_size, self.rng, self.device), demo
                    )
                    credit -= 1.0
            self.wall_s += time.perf_counter() - t0
            now = time.perf_counter()
            if now - window_t >= 10.0:
                self._ups = (self.agent.updates - window_u) / (now - window_t)
                window_t, window_u = now, self.agent.updates
            self._report()
            if now - last_ckpt >= cfg.checkpoint_every_s:
                self.save_checkpoint()
                last_ckpt = time.perf_counter()
        self.save_checkpoint()
        summary = self.record().model_dump(mode="json") | {
            "policy_meta": self.policy_meta.model_dump(mode="json"),
            "success_100": self.success_rate(),
        }
        (self.out / "summary.json").write_text(json.dumps(summary, indent=2))
        return summary

    def _report(self) -> None:
        if self.progress is not None:
            self.progress(self)
