"""Training presets: ``edge-cpu`` (the shipped policy, sized for a 2-core CPU),
``edge-cpu-pure`` (its state and network trained the paper's way), ``paper`` (Table I and
the paper's network sizes, for a GPU) and ``smoke`` (for tests)."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from common.polar import StateParams
from services.inference.policy import NetworkConfig
from sim.scenarios.training import GeneratorParams
from training.agent import AgentConfig
from training.demos import ExpertParams
from training.env import EnvParams, observation_shape


@dataclass
class TrainConfig:
    name: str = "custom"
    """The preset it came from (recorded in the run's meta, shown in the model card)."""
    agent: AgentConfig = field(default_factory=AgentConfig)
    """The SAC agent."""
    env: EnvParams = field(default_factory=EnvParams)
    """The training environment."""
    episodes: int = 10000
    """Training episodes (paper: 10,000)."""
    random_episodes: int = 10
    """Episodes of uniform random actions before learning (paper: 10)."""
    batch_size: int = 128
    """Mini-batch (paper: 128)."""
    capacity: int = 1_000_000
    """Replay capacity (paper: 10^6); memory-mapped, so only what is filled uses RAM."""
    num_envs: int = 1
    """Environments stepped in lock-step, their states batched through the actor."""
    updates_per_step: float = 1.0
    """Gradient updates per lock-step of all environments."""
    n_step: int = 1
    """n-step returns (1: the paper's SAC)."""
    demo_episodes: int = 0
    """Episodes of the shortest-path planner stored as demonstrations (0: none)."""
    bc_pretrain_updates: int = 0
    """Behaviour-cloning updates of encoder + actor on demonstrations before SAC."""
    expert_label_prob: float = 0.0
    """Chance that a state the agent visits is labelled with the shortest-path planner's
    action (DAgger-style), for the BC terms; 0: only the demonstration episodes."""
    expert_label_capacity: int = 300_000
    """Labelled states kept (memory-mapped, oldest overwritten)."""
    expert: ExpertParams = field(default_factory=ExpertParams)
    """What the teacher (demonstrations, labels) knows beyond the plain shortest path."""
    checkpoint_every_s: float = 300.0
    """Seconds between atomic checkpoints."""
    threads: int = 2
    """Torch intra-op threads on CPU."""


def _paper() -> TrainConfig:
    """The paper's 2x68x116 state, stride-1 convolutions and 4 x 1024 MLPs, DrQ at +-4 px."""
    net = NetworkConfig(conv_strides=(1, 1, 1, 1), hidden_dim=1024, mlp_layers=4)
    env = EnvParams(state=StateParams(n_range=116, n_angle=68))
    return TrainConfig(agent=AgentConfig(algo="drq", network=net, pad=4, k_aug=2, m_aug=2), env=env)


def _edge_cpu() -> TrainConfig:
    """The shipped policy's recipe: DrQ on two stacked polar states, taught by the
    shortest-path planner (demonstrations, DAgger labels, a Q-filtered BC term)."""
    # 64 angle rows (5.6 degrees) and inflated costs at gamma 10: imitating the shortest-path
    # planner (DAgger, 40 tight-turn/doorway episodes) went from 6/40 and 24/40 successes
    # at 32 rows, gamma 1, to 19/40 and 39/40 (docs/results.md).
    state = StateParams(n_angle=64, n_range=32, cost_gamma=10.0)
    # Two states 0.2 s apart: one shows where a pedestrian is, two which way it walks (the
    # teacher, told the pedestrians' velocities, waits for them) and which way the robot
    # is already turning. On 1,000 validation episodes, one state: 96.0% success, 13
    # collisions with a pedestrian, 19 timeouts turning back and forth before a box or a wall;
    # two: 98.6%, 3 collisions with a pedestrian (docs/results.md).
    frames = 2
    net = NetworkConfig(conv_strides=(2, 2, 1, 1), hidden_dim=256, mlp_layers=3)
    agent = AgentConfig(
        algo="drq",
        network=net,
        # A 1-pixel shift (5.6 degrees, 0.125 m): imitating the shortest-path planner on
        # this state, +-2 pixels left 19/40 tight turns and 39/40 doorways after 4 DAgger
        # rounds, +-1 36/40 and 39/40, none 33/40 and 40/40 (docs/results.md). A shifted
        # polar image is a rotated or nearer world, whose right action is another one.
        pad=1,
        k_aug=2,
        m_aug=1,
        alpha_min=0.02,
        bc_weight=2.0,
        bf16=None,  # bf16 convolutions + channels-last: 2.9x fp32 on the AMX host (bench train)
        channels_last=None,
        bc_decay_updates=30000,
        bc_filtered_weight=4.0,
        critic_warmup_updates=2000,
        # The actor's own encoder: shared, the critic loss reshapes the cloned features
        # under the actor (300 validation episodes: tight turns 80% at 27 minutes shared,
        # 98% at 16 minutes with its own; docs/results.md).
        actor_encoder=True,
        served_ema=0.001,  # about 1,000 actor steps (2 minutes of training) averaged
    )
    # More of the narrow families, where a policy trained on the default mix fails most
    # (tight turns 15%, doorways 61%, open space 97% success; docs/results.md). Evaluation
    # keeps the generator's default mix.
    weights = {
        "open": 0.1,
        "doorway": 0.25,
        "tight_turn": 0.3,
        "obstacle_in_way": 0.15,
        "moving_obstacle": 0.2,
    }
    env = EnvParams(
        state=state, frame_stack=frames, generator=GeneratorParams(family_weights=weights)
    )
    return TrainConfig(
        agent=agent,
        env=env,
        num_envs=4,
        updates_per_step=1.0,
        n_step=3,
        demo_episodes=400,
        bc_pretrain_updates=3000,
        expert_label_prob=0.5,
        # The teacher driving 100 eval moving-obstacle episodes itself: 24 collisions as
        # the plain shortest path, 21 passing on the left, 2 when it also waits while its
        # next 1.5 m cross a pedestrian's coming 2.5 s (1 s: 12, 2 s: 5; docs/results.md).
        expert=ExpertParams(keep_left=0.25, predict_s=2.5, yield_distance=1.5),
    )


def _edge_cpu_pure() -> TrainConfig:
    """edge-cpu's state and network the paper's way: one state, no teacher, 1-step returns."""
    cfg = _edge_cpu()
    return replace(
        cfg,
        agent=replace(
            cfg.agent,
            alpha_min=0.0,
            bc_weight=0.0,
            bc_filtered_weight=0.0,
            critic_warmup_updates=0,
            actor_encoder=False,
            pad=2,  # the shift of its run in docs/results.md
            served_ema=0.0,
        ),
        env=EnvParams(state=cfg.env.state),  # one state, as the paper's DrQ
        n_step=1,
        demo_episodes=0,
        expert_label_prob=0.0,
        bc_pretrain_updates=0,
        expert=ExpertParams(),
    )


def _smoke() -> TrainConfig:
    """A tiny network and budget: for tests and a quick look, not for a policy to ship."""
    cfg = _edge_cpu()
    net = replace(cfg.agent.network, hidden_dim=64, mlp_layers=2)
    return replace(
        cfg,
        agent=replace(cfg.agent, network=net, bc_decay_updates=400),
        num_envs=2,
        batch_size=32,
        capacity=20000,
        demo_episodes=4,
        bc_pretrain_updates=50,
        expert_label_capacity=5000,
        threads=1,
    )


PRESETS = {
    "paper": _paper,
    "edge-cpu": _edge_cpu,
    "edge-cpu-pure": _edge_cpu_pure,
    "smoke": _smoke,
}


def preset(name: str) -> TrainConfig:
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose from {sorted(PRESETS)}")
    return with_network_input(replace(PRESETS[name](), name=name))


def with_network_input(cfg: TrainConfig) -> TrainConfig:
    """`cfg` with its network's input shape that of the env's observation (derived, never
    written by hand: change the state or the stacking and the network follows)."""
    shape = observation_shape(cfg.env)
    if len(shape) != 3:  # a LiDAR vector: the image network does not take it
        return cfg
    network = replace(cfg.agent.network, obs_shape=shape)
    return replace(cfg, agent=replace(cfg.agent, network=network))
