"""How well a state representation lets the policy network imitate the shortest-path
planner: behaviour cloning on the planner's episodes, then DAgger rounds (the network
drives, the planner labels every state it visits), evaluated on held-out episodes of the
narrow families, where the first shipped policy failed.

A cheap probe of the state (minutes, no RL): if the network cannot copy a planner that
succeeds from the same costmap, RL on that state starts from a handicap.
"""

from __future__ import annotations

DESCRIPTION = "BC + DAgger imitation of the SP planner per state representation (narrow families)"


def add_arguments(parser) -> None:
    parser.add_argument(
        "--states",
        default="32x32@1,64x32@1,32x32@10,64x32@10",
        help="comma-separated ANGLExRANGE@GAMMA polar states to compare",
    )
    parser.add_argument(
        "--pads",
        default=None,
        help="comma-separated random-shift amplitudes (pixels) to compare on every state; "
        "the shift a BC update sees (0: none; default: the edge-cpu preset's)",
    )
    parser.add_argument("--expert-episodes", type=int, default=150)
    parser.add_argument("--rounds", type=int, default=4, help="DAgger rounds")
    parser.add_argument("--round-episodes", type=int, default=60)
    parser.add_argument("--eval-episodes", type=int, default=40, help="per family")
    parser.add_argument("--families", default="tight_turn,doorway")
    parser.add_argument("--threads", type=int, default=2)


def _parse(spec: str) -> tuple[int, int, float]:
    shape, _, gamma = spec.partition("@")
    n_angle, n_range = (int(v) for v in shape.split("x"))
    return n_angle, n_range, float(gamma or 1.0)


def _probe(args, n_angle: int, n_range: int, gamma: float, pad: int) -> dict[str, float]:
    from dataclasses import replace

    import numpy as np

    from services.inference.planners.shortest_path import ShortestPathPlanner
    from sim.scenarios.training import GeneratorParams
    from training.agent import SACAgent
    from training.demos import expert_action
    from training.env import PolarNavEnv
    from training.evaluate import run_episodes
    from training.presets import preset, with_network_input
    from training.replay import ReplayBuffer

    cfg = preset("edge-cpu")
    state = cfg.env.state.model_copy(
        update={"n_angle": n_angle, "n_range": n_range, "cost_gamma": gamma}
    )
    env_params = cfg.env.model_copy(update={"state": state})
    one_state = env_params.model_copy(update={"frame_stack": 1})  # it clones single states
    net = with_network_input(replace(cfg, env=one_state)).agent.network
    agent = SACAgent(replace(cfg.agent, network=net, pad=pad), "cpu", 0)
    labels = ReplayBuffer(200_000, net.obs_shape, None, fields=("obs", "action"))
    rng = np.random.default_rng(0)
    expert = ShortestPathPlanner(cfg.env.limits)
    env = PolarNavEnv(env_params)
    index = 0

    def collect(episodes: int, expert_drives: bool) -> None:
        nonlocal index
        for _ in range(episodes):
            obs, _ = env.reset(seed=77, options={"index": index})
            index += 1
            for _ in range(env.max_steps):
                label = expert_action(env, expert, skip_no_path=True)
                if label is not None:
                    labels.add(obs, label)
                if expert_drives and label is not None:
                    action = label
                else:
                    action = agent.act(obs, sample=False)
                obs, _, terminated, truncated, _ = env.step(action)
                if terminated or truncated:
                    break

    def fit(updates: int) -> None:
        agent.pretrain_bc(lambda: labels.sample(64, rng), updates)

    def evaluate(tag: str) -> dict[str, float]:
        out = {}
        for family in args.families.split(","):
            params = env_params.model_copy(
                update={"family": family, "split": "eval", "generator": GeneratorParams()}
            )
            results = run_episodes(
                lambda envs, obs: agent.act(obs, sample=False),
                args.eval_episodes,
                seed=5,
                params=params,
                num_envs=4,
            )
            outcomes = [r["outcome"] for r in results]
            out[f"{tag}_{family}_success"] = outcomes.count("goal") / len(outcomes)
            out[f"{tag}_{family}_collision"] = outcomes.count("collision") / len(outcomes)
        return out

    collect(args.expert_episodes, expert_drives=True)
    fit(2500)
    figures = evaluate("bc")
    for r in range(args.rounds):
        collect(args.round_episodes, expert_drives=False)
        fit(1500)
        figures |= evaluate(f"dagger{r}")
    figures["labels"] = len(labels)
    return figures


def run(args) -> dict:
    import torch

    from training.presets import preset

    torch.set_num_threads(args.threads)
    figures: dict = {
        "eval_episodes_per_family": args.eval_episodes,
        "dagger_rounds": args.rounds,
    }
    pads = [int(v) for v in args.pads.split(",")] if args.pads else [preset("edge-cpu").agent.pad]
    for spec in args.states.split(","):
        n_angle, n_range, gamma = _parse(spec)
        for pad in pads:
            name = f"{n_angle}x{n_range}_g{gamma:g}_pad{pad}"
            for key, value in _probe(args, n_angle, n_range, gamma, pad).items():
                figures[f"{name}_{key}"] = round(value, 3) if isinstance(value, float) else value
    return figures
