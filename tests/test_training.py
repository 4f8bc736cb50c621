"""Training: augmentation, EMA targets, checkpoints, resume, and a short run that learns."""

from __future__ import annotations

import csv
import os
import re
import signal
import subprocess
import sys
import time
from dataclasses import replace

import numpy as np
import pytest
import torch

from common.host import cpu_model
from common.polar import StateParams
from services.inference.checkpoint import PolicyFileError
from services.inference.policy import NetworkConfig, SACPolicy, policy_blob
from training.agent import AgentConfig, SACAgent
from training.augment import random_shift
from training.env import PolarNavEnv
from training.evaluate import (
    env_params_for,
    policy_actor,
    run_episodes,
    shielded_actor,
    wilson_interval,
)
from training.presets import preset
from training.record import read_recorded_policy
from training.replay import NStepAccumulator, ReplayBuffer
from training.train import Trainer

TINY_NET = NetworkConfig(
    obs_shape=(2, 32, 32), conv_strides=(2, 2, 1, 1), hidden_dim=64, mlp_layers=2
)


def _batch(b=8):
    g = torch.Generator().manual_seed(0)
    return {
        "obs": torch.randint(0, 255, (b, 2, 32, 32), dtype=torch.uint8, generator=g),
        "next_obs": torch.randint(0, 255, (b, 2, 32, 32), dtype=torch.uint8, generator=g),
        "action": torch.rand(b, 2, generator=g) * 0.4 - 0.2,
        "reward": torch.randn(b, generator=g),
        "not_done": torch.ones(b),
        "discount": torch.full((b,), 0.99),
    }


def test_random_shift_moves_content_and_keeps_shape():
    img = torch.zeros(64, 2, 32, 32, dtype=torch.uint8)
    img[:, :, 16, 16] = 255
    out = random_shift(img, pad=4, generator=torch.Generator().manual_seed(1))
    assert out.shape == img.shape and out.dtype == img.dtype
    pos = [tuple(torch.nonzero(o[0])[0].tolist()) for o in out]
    assert all(abs(r - 16) <= 4 and abs(c - 16) <= 4 for r, c in pos)
    assert len(set(pos)) > 10  # each image gets its own shift
    # Replicate padding: a constant image stays constant after any shift.
    flat = torch.full((4, 2, 32, 32), 7, dtype=torch.uint8)
    assert torch.equal(random_shift(flat, 4), flat)


def test_random_shift_is_a_crop_of_the_replicate_padded_image():
    img = torch.arange(16 * 2 * 8 * 5, dtype=torch.float32).reshape(16, 2, 8, 5)
    out = random_shift(img, pad=2, generator=torch.Generator().manual_seed(3))
    shifts = torch.randint(0, 5, (16, 2), generator=torch.Generator().manual_seed(3))
    padded = torch.nn.functional.pad(img, (2, 2, 2, 2), mode="replicate")
    for i, (dy, dx) in enumerate(shifts.tolist()):
        assert torch.equal(out[i], padded[i, :, dy : dy + 8, dx : dx + 5])


def test_target_update_follows_ema():
    agent = SACAgent(AgentConfig(network=TINY_NET, tau=0.01))
    with torch.no_grad():
        for p in agent.critic.parameters():
            p.add_(1.0)
    before = [p.clone() for p in agent.critic_target.parameters()]
    online = [p.clone() for p in agent.critic.parameters()]
    agent.soft_update()
    for b, o, t in zip(before, online, agent.critic_target.parameters(), strict=True):
        assert torch.allclose(t, 0.99 * b + 0.01 * o, atol=1e-6)


def test_targets_update_every_second_step():
    agent = SACAgent(AgentConfig(network=TINY_NET, target_update_every=2))
    snapshot = [p.clone() for p in agent.critic_target.parameters()]
    agent.update(_batch())  # update 0: targets move
    moved = [p.clone() for p in agent.critic_target.parameters()]
    assert any(not torch.equal(a, b) for a, b in zip(snapshot, moved, strict=True))
    agent.update(_batch())  # update 1: targets stay
    assert all(
        torch.equal(a, b) for a, b in zip(moved, agent.critic_target.parameters(), strict=True)
    )


def test_nstep_returns_and_bootstrapping():
    acc = NStepAccumulator(3, 0.5)
    assert acc.push("s0", 0, 1.0, "s1", False, False) == []
    assert acc.push("s1", 1, 2.0, "s2", False, False) == []
    (t,) = acc.push("s2", 2, 4.0, "s3", False, False)
    assert t[0] == "s0" and t[2] == pytest.approx(1 + 0.5 * 2 + 0.25 * 4) and t[3] == "s3"
    assert t[4] == 1.0 and t[5] == pytest.approx(0.125)
    out = acc.push("s3", 3, 8.0, "s4", True, False)  # terminal: flush with not_done 0
    assert [o[0] for o in out] == ["s1", "s2", "s3"]
    assert all(o[4] == 0.0 for o in out) and out[-1][2] == 8.0 and out[-1][5] == 0.5


@pytest.mark.parametrize("own_actor_encoder", [False, True])
def test_checkpoint_round_trip_gives_identical_actions(tmp_path, own_actor_encoder):
    cfg = AgentConfig(network=TINY_NET, actor_encoder=own_actor_encoder)
    agent = SACAgent(cfg)
    for _ in range(3):
        agent.update(_batch())
    path = tmp_path / "policy.pt"
    meta = TINY_NET.policy_meta(StateParams(), frame_stack=1, frame_gap=1, dt=0.2)
    torch.save(policy_blob(agent.policy_network(), meta, {}), path)
    policy = SACPolicy.load(path, "cpu")
    obs = _batch(16)["obs"].numpy()
    expected = agent.act(obs, sample=False)
    np.testing.assert_allclose(policy.act(obs), expected, atol=1e-6)
    assert policy.act(obs[0]).shape == (2,)
    with pytest.raises(ValueError, match="state shape"):
        policy.act(np.zeros((1, 2, 16, 16), np.uint8))
    restored = SACAgent(cfg, seed=5)
    restored.load_state_dict(agent.state_dict())
    np.testing.assert_allclose(restored.act(obs, sample=False), expected, atol=1e-6)
    assert restored.updates == agent.updates


def test_wilson_interval_known_values():
    lo, hi = wilson_interval(99, 100)
    assert lo == pytest.approx(0.9455, abs=1e-3) and hi == pytest.approx(0.9982, abs=1e-3)
    assert wilson_interval(0, 10)[0] == 0.0


def test_each_episode_reports_how_far_from_the_waypoint_it_ended():
    params = env_params_for(None).model_copy(update={"timeout_slack": 1, "timeout_factor": 0.1})
    results = run_episodes(lambda envs, obs: np.zeros((len(obs), 2)), 3, 5, params, num_envs=2)
    env = PolarNavEnv(params)
    for r in results:
        _, start = env.reset(seed=5, options={"index": r["index"]})
        assert r["outcome"] == "timeout"  # standing still: it ends where it started
        assert r["end_distance"] == pytest.approx(start["distance"])


def test_behind_the_shield_driving_straight_at_a_wall_stops_short_of_it():
    params = env_params_for(None).model_copy(update={"family": "tight_turn"})
    straight = lambda envs, obs: np.tile([0.5, 0.0], (len(envs), 1))  # noqa: E731
    bare = run_episodes(straight, 4, seed=3, params=params, num_envs=2)
    shielded = run_episodes(shielded_actor(straight), 4, seed=3, params=params, num_envs=2)
    assert [r["outcome"] for r in bare] == ["collision"] * 4
    assert [r["outcome"] for r in shielded] == ["timeout"] * 4  # stopped, never touching
    assert all(s["steps"] > b["steps"] for s, b in zip(shielded, bare, strict=True))


def _tiny_config(episodes, **kw):
    cfg = preset("edge-cpu")
    net = replace(cfg.agent.network, hidden_dim=TINY_NET.hidden_dim, mlp_layers=TINY_NET.mlp_layers)
    agent = replace(cfg.agent, network=net, bc_decay_updates=400, critic_warmup_updates=100)
    env = cfg.env.model_copy(update={"family": "open"})
    return replace(
        cfg,
        agent=agent,
        env=env,
        episodes=episodes,
        num_envs=2,
        batch_size=32,
        capacity=20000,
        expert_label_capacity=20000,
        threads=1,
        **kw,
    )


@pytest.mark.timeout(300)
def test_short_training_run_beats_random_policy(tmp_path):
    cfg = _tiny_config(60, demo_episodes=30, bc_pretrain_updates=300, random_episodes=2)
    trainer = Trainer(cfg, tmp_path / "run", seed=3)
    trainer.run()
    params = env_params_for(trainer.policy_meta).model_copy(update={"family": "open"})
    policy = SACPolicy.load(tmp_path / "run" / "policy.pt", "cpu")
    trained = run_episodes(policy_actor(policy), 30, seed=11, params=params, num_envs=6)
    rng = np.random.default_rng(0)
    low, high = np.array([-0.3, -1.2]), np.array([0.5, 1.2])
    random = run_episodes(
        lambda envs, obs: rng.uniform(low, high, (len(envs), 2)),
        30,
        seed=11,
        params=params,
        num_envs=6,
    )
    success = lambda rs: np.mean([r["outcome"] == "goal" for r in rs])  # noqa: E731
    assert success(trained) >= success(random) + 0.3
    assert (tmp_path / "run" / "learning_curve.png").stat().st_size > 1000


@pytest.mark.timeout(300)
def test_a_seeded_run_is_reproducible(tmp_path):
    """Random episodes, demonstrations, cloning and SAC: the same seed, the same weights."""
    cfg = _tiny_config(16, demo_episodes=10, bc_pretrain_updates=50, random_episodes=2)
    cfg = replace(cfg, agent=replace(cfg.agent, bf16=False, channels_last=False))
    runs = [Trainer(cfg, tmp_path / f"run{i}", seed=3) for i in range(2)]
    for trainer in runs:
        trainer.run()
    a, b = runs
    assert a.agent.updates == b.agent.updates > 50 and a.env_steps == b.env_steps
    for pa, pb in zip(a.agent.actor.parameters(), b.agent.actor.parameters(), strict=True):
        assert torch.equal(pa, pb)


@pytest.mark.timeout(300)
def test_killed_run_resumes_at_its_checkpoint(tmp_path):
    out = tmp_path / "run"
    cmd = [
        sys.executable,
        "-m",
        "sacplanner.cli",
        "train",
        "--preset",
        "smoke",
        "--episodes",
        "24",
        "--seed",
        "2",
        "--out",
        str(out),
        "--family",
        "open",
        "--checkpoint-every",
        "1",
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 200
    ckpt = out / "checkpoint.pt"
    while time.monotonic() < deadline and proc.poll() is None:
        if ckpt.exists():
            state = torch.load(ckpt, weights_only=False)
            if state["episodes"] >= 8:
                break
        time.sleep(0.5)
    proc.send_signal(signal.SIGKILL)
    proc.wait(10)
    state = torch.load(ckpt, weights_only=False)
    assert 0 < state["episodes"] < 24
    done = subprocess.run(cmd + ["--resume"], capture_output=True, text=True, timeout=250)
    assert done.returncode == 0, done.stderr[-2000:]
    with open(out / "metrics.csv", newline="") as f:
        episodes = [int(r["episode"]) for r in csv.DictReader(f)]
    assert episodes == list(range(1, 25))  # no gap, no repeat across the kill
    final = torch.load(ckpt, weights_only=False)
    assert final["episodes"] == 24
    assert final["agent"]["updates"] >= state["agent"]["updates"]
    assert final["env_steps"] > state["env_steps"]


@pytest.mark.timeout(300)
def test_a_run_records_each_machine_it_trained_on(tmp_path):
    # Random episodes only: what is recorded does not need learning.
    cfg = _tiny_config(4, demo_episodes=0, bc_pretrain_updates=0, random_episodes=8)
    first = Trainer(cfg, tmp_path / "run", seed=1)
    first.run()
    (here,) = read_recorded_policy(tmp_path / "run" / "policy.pt").record.machines
    assert here.cpu == cpu_model() and here.torch == torch.__version__
    assert here.conv_precision == ("bf16" if first.agent.bf16 else "fp32")
    resumed = Trainer(replace(cfg, episodes=6), tmp_path / "run", seed=1)
    resumed.run(resume=True)
    assert resumed.record().machines == [here]  # the same machine is listed once
    # The checkpoint as another host would have left it: this machine comes after it.
    ckpt = torch.load(resumed.ckpt_path, weights_only=True)  # plain data only
    ckpt["machines"] = [here.model_dump() | {"cpu": "another CPU", "conv_precision": "bf16"}]
    torch.save(ckpt, resumed.ckpt_path)
    moved = Trainer(replace(cfg, episodes=8), tmp_path / "run", seed=1)
    moved.run(resume=True)
    machines = read_recorded_policy(tmp_path / "run" / "policy.pt").record.machines
    assert [m.cpu for m in machines] == ["another CPU", cpu_model()]


class _MakesDirectory:
    """Unpickled, it would make a directory: the proof that its code ran."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.mkdir, (str(self.marker),))


def test_a_checkpoint_that_would_run_code_is_refused_on_resume(tmp_path):
    cfg = _tiny_config(2, demo_episodes=0, bc_pretrain_updates=0, random_episodes=2)
    Trainer(cfg, tmp_path / "run", seed=1).run()
    trainer = Trainer(replace(cfg, episodes=4), tmp_path / "run", seed=1)
    ckpt = torch.load(trainer.ckpt_path, weights_only=True)
    marker = tmp_path / "the-code-ran"
    torch.save(ckpt | {"recent": _MakesDirectory(marker)}, trainer.ckpt_path)
    with pytest.raises(PolicyFileError, match="nothing of it ran"):
        trainer.load_checkpoint()
    assert not marker.exists()


def test_a_buffer_of_some_fields_stores_and_samples_only_those(tmp_path):
    buf = ReplayBuffer(4, (2, 3, 3), tmp_path / "labels", fields=("obs", "action"))
    obs = np.full((2, 3, 3), 7, np.uint8)
    buf.add(obs, np.array([0.25, -0.5], np.float32))
    batch = buf.sample(3, np.random.default_rng(0))
    assert set(batch) == {"obs", "action"}
    assert (batch["obs"] == 7).all() and batch["action"][0].tolist() == [0.25, -0.5]
    with pytest.raises(ValueError, match="obs, action"):
        buf.add(obs, np.zeros(2), 1.0)


def _agent_with_critic_peaked_at(best_unit: torch.Tensor, steps: int = 400) -> SACAgent:
    """An agent whose critic has learnt Q(s, a) = -|a - best|^2 (a in unit actions)."""
    agent = SACAgent(AgentConfig(network=TINY_NET, bc_filtered_weight=1.0), seed=0)
    opt = torch.optim.Adam(agent.critic.parameters(), lr=3e-3)
    g = torch.Generator().manual_seed(1)
    obs = _batch(64)["obs"]
    with torch.no_grad():
        f = agent.encoder(obs)
    for _ in range(steps):
        a = torch.rand(64, 2, generator=g) * 2 - 1
        q1, q2 = agent.critic(f, a)
        target = -(a - best_unit).pow(2).sum(-1)
        loss = torch.nn.functional.mse_loss(q1, target) + torch.nn.functional.mse_loss(q2, target)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return agent, obs, f


def test_q_filter_keeps_the_bc_term_only_where_the_expert_action_is_better():
    best = torch.tensor([0.8, 0.8])
    agent, obs, f = _agent_with_critic_peaked_at(best)
    good = {"obs": obs, "action": agent.actor.scale(best.expand(64, 2))}
    bad = {"obs": obs, "action": agent.actor.scale(-best.expand(64, 2))}
    kept_good = agent._update_actor(f, obs, good)["bc_kept"]
    agent = _agent_with_critic_peaked_at(best)[0]
    kept_bad = agent._update_actor(f, obs, bad)["bc_kept"]
    # The untrained actor's mean is near 0: (0.8, 0.8) beats it, (-0.8, -0.8) does not.
    assert kept_good > 0.9
    assert kept_bad < 0.1


def _params(module: torch.nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in module.parameters()]


def _same(a: list[torch.Tensor], b: list[torch.Tensor]) -> bool:
    return all(torch.equal(x, y) for x, y in zip(a, b, strict=True))


def test_the_bc_weight_decays_linearly_to_its_floor():
    agent = SACAgent(
        AgentConfig(network=TINY_NET, bc_weight=2.0, bc_decay_updates=100, bc_floor=0.5), seed=0
    )
    seen = []
    for updates in (0, 25, 50, 75, 100, 1000):
        agent.updates = updates
        seen.append(agent.bc_weight())
    assert seen == pytest.approx([2.0, 1.5, 1.0, 0.5, 0.5, 0.5])
    assert agent.bc_active()
    agent.cfg = replace(agent.cfg, bc_floor=0.0)
    assert agent.bc_weight() == 0.0 and not agent.bc_active()


def test_an_own_actor_encoder_learns_from_the_actor_and_bc_not_from_the_critic():
    cfg = AgentConfig(network=TINY_NET, actor_encoder=True, bc_weight=1.0)
    agent = SACAgent(cfg, seed=0)
    assert agent.actor_encoder is not agent.encoder
    batch = _batch(16)
    demo = {"obs": batch["obs"], "action": batch["action"]}
    agent.updates = 1  # odd: a critic-only update
    actor_enc, critic_enc = _params(agent.actor_encoder), _params(agent.encoder)
    agent.update(batch, demo)
    assert _same(_params(agent.actor_encoder), actor_enc)
    assert not _same(_params(agent.encoder), critic_enc)
    critic_enc = _params(agent.encoder)
    metrics = agent.update(batch, demo)  # updates == 2: the actor steps too
    assert "bc_loss" in metrics
    assert not _same(_params(agent.actor_encoder), actor_enc)
    # What deployment serves is the actor's encoder, not the critic's.
    served = agent.policy_network()
    assert _same(_params(served.encoder), _params(agent.actor_encoder))
    assert not _same(_params(served.encoder), _params(agent.encoder))
    # Cloning trains the actor's encoder and hands the critic the cloned features.
    agent.pretrain_bc(lambda: demo, 3)
    assert _same(_params(agent.encoder), _params(agent.actor_encoder))
    assert _same(_params(agent.encoder_target), _params(agent.actor_encoder))
    assert not _same(_params(agent.encoder), critic_enc)


def test_a_shared_encoder_learns_from_the_critic_only():
    agent = SACAgent(AgentConfig(network=TINY_NET, bc_weight=1.0), seed=0)
    assert agent.actor_encoder is agent.encoder
    batch = _batch(16)
    agent.updates = 2
    agent.update(batch, {"obs": batch["obs"], "action": batch["action"]})
    actor_only = _params(agent.encoder)
    # An actor step alone leaves the shared encoder as the critic step left it.
    with torch.no_grad():
        f = agent.encoder(batch["obs"])
    agent._update_actor(f, batch["obs"], {"obs": batch["obs"], "action": batch["action"]})
    assert _same(_params(agent.encoder), actor_only)


def test_visited_states_are_labelled_with_the_expert_action(tmp_path):
    cfg = _tiny_config(4, demo_episodes=0, bc_pretrain_updates=0, expert_label_prob=1.0)
    trainer = Trainer(cfg, tmp_path / "run", seed=5)
    trainer._start_envs()
    trainer.label_visited_states()
    expected = [trainer.expert.action(env, skip_no_path=True) for env in trainer.envs]
    expected = [a for a in expected if a is not None]
    assert len(trainer.labels) == len(expected) > 0
    stored = trainer.labels.arrays["action"][: len(expected)]
    np.testing.assert_allclose(stored, np.stack(expected))
    assert (trainer.labels.arrays["obs"][0] == trainer.obs[0]).all()
    assert np.abs(stored).sum() > 0  # the open-room expert drives


def test_the_served_policy_is_an_ema_of_the_actor(tmp_path):
    cfg = AgentConfig(network=TINY_NET, actor_encoder=True, served_ema=0.25)
    agent = SACAgent(cfg, seed=0)
    batch = _batch(16)
    assert _same(_params(agent.policy_network()), _params(agent.policy_network(live=True)))
    agent.updates = 2  # even: the actor steps
    before = _params(agent.served)
    agent.update(batch)
    live = _params(agent.policy_network(live=True))
    expected = [b + 0.25 * (p - b) for b, p in zip(before, live, strict=True)]
    served = _params(agent.policy_network())
    assert all(torch.allclose(s, e, atol=1e-6) for s, e in zip(served, expected, strict=True))
    assert not _same(served, live) and not _same(served, before)
    agent.updates = 3  # odd: a critic-only step leaves the average alone
    agent.update(batch)
    assert _same(_params(agent.policy_network()), served)
    restored = SACAgent(cfg, seed=9)
    restored.load_state_dict(agent.state_dict())
    assert _same(_params(restored.policy_network()), served)
    # Cloning restarts the average at the cloned actor.
    agent.pretrain_bc(lambda: {"obs": batch["obs"], "action": batch["action"]}, 2)
    assert _same(_params(agent.policy_network()), _params(agent.policy_network(live=True)))


def test_a_checkpoint_writes_the_served_and_the_live_policy(tmp_path):
    cfg = _tiny_config(2, demo_episodes=0, bc_pretrain_updates=0)
    cfg = replace(cfg, agent=replace(cfg.agent, served_ema=0.5, critic_warmup_updates=0))
    trainer = Trainer(cfg, tmp_path / "run", seed=1)
    batch = _batch(16)
    batch["obs"] = torch.randint(0, 255, (16, *cfg.agent.network.obs_shape), dtype=torch.uint8)
    batch["next_obs"] = batch["obs"].flip(0)
    for _ in range(4):
        trainer.agent.update(batch)
    trainer._start_envs()
    trainer.save_checkpoint()
    obs = batch["obs"].numpy()
    served = SACPolicy.load(tmp_path / "run" / "policy.pt", "cpu").act(obs)
    live = SACPolicy.load(tmp_path / "run" / "policy-live.pt", "cpu").act(obs)
    np.testing.assert_allclose(live, trainer.agent.act(obs, sample=False), atol=1e-2)
    assert np.abs(served - live).max() > 1e-3
    # Each checkpoint's served policy is kept besides, named by its episode.
    kept = SACPolicy.load(tmp_path / "run" / "snapshots" / "policy-e00000.pt", "cpu")
    np.testing.assert_array_equal(kept.act(obs), served)
    # Tensors and plain data only, the run's record and the served states typed in them.
    torch.load(tmp_path / "run" / "policy.pt", weights_only=True)
    saved = read_recorded_policy(tmp_path / "run" / "policy.pt")
    assert saved.record == trainer.record() and saved.meta == trainer.policy_meta
    assert saved.meta.obs_shape == trainer.envs[0].observation_space.shape


def test_a_run_whose_network_input_is_not_the_envs_stacked_state_is_refused(tmp_path):
    cfg = _tiny_config(2)
    one_state = (2, *cfg.agent.network.obs_shape[1:])
    net = replace(cfg.agent.network, obs_shape=one_state)  # edge-cpu stacks two states
    with pytest.raises(
        ValueError, match=re.escape(f"network input {one_state} is not the stacked")
    ):
        Trainer(replace(cfg, agent=replace(cfg.agent, network=net)), tmp_path / "run", seed=0)
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("obs", ["polar", "cart_rotated", "cart_channel"])
def test_the_network_input_is_the_envs_observation_for_every_preset(obs):
    from training.env import PolarNavEnv
    from training.presets import PRESETS, preset, with_network_input

    for name in PRESETS:
        cfg = preset(name)
        cfg = with_network_input(replace(cfg, env=cfg.env.model_copy(update={"obs": obs})))
        env = PolarNavEnv(cfg.env)
        assert cfg.agent.network.obs_shape == env.observation_space.shape, (name, obs)
