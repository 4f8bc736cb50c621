"""Held-out evaluation: outcome rates with 95% Wilson intervals, per scenario family.

Episodes come from the generator's ``eval`` split, which never meets a training
seed (the split is part of every episode's seed).
"""

from __future__ import annotations

import math
from collections import Counter, defaultdict
from collections.abc import Callable

import numpy as np

from services.inference.checkpoint import PolicyMeta
from training.env import OUTCOMES, EnvParams, PolarNavEnv

Z95 = 1.959963984540054
# A timeout is a stand-off when the robot stood for the last STANDOFF_WINDOW_S of it: every
# pose then within STANDOFF_M of where it ended (the edge's progress checker's window and
# distance, services.progress); otherwise it was a slow run.
STANDOFF_WINDOW_S = 10.0
STANDOFF_M = 0.5


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """95% Wilson score interval of a binomial proportion."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def rates(outcomes: list[str]) -> dict:
    n = len(outcomes)
    counts = Counter(outcomes)
    out = {"episodes": n}
    for name in OUTCOMES:
        k = counts.get(name, 0)
        lo, hi = wilson_interval(k, n)
        out[name] = {"count": k, "rate": k / n if n else 0.0, "ci95": [lo, hi]}
    return out


def env_params_for(meta: PolicyMeta | None, split: str = "eval") -> EnvParams:
    """The env a policy was trained for (its states, stacked as trained), on the given
    seed split; the default env where there is no policy."""
    params = EnvParams(split=split)
    if meta is None:
        return params
    stacked = {"frame_stack": meta.frame_stack, "frame_gap": meta.frame_gap, "dt": meta.dt}
    return params.model_copy(update={"obs": meta.state.kind, "state": meta.state, **stacked})


def run_episodes(
    act: Callable[[list[PolarNavEnv], np.ndarray], np.ndarray],
    episodes: int,
    seed: int,
    params: EnvParams,
    num_envs: int = 8,
    family: str | None = None,
    progress: Callable[[int], None] | None = None,
) -> list[dict]:
    """Run ``episodes`` episodes in lock-step environments; ``act(envs, obs_batch)``. An
    actor with an ``episode_detail(env)`` adds its own fields to each episode's result."""
    describe = getattr(act, "episode_detail", None)
    num_envs = max(1, min(num_envs, episodes))
    envs = [PolarNavEnv(params) for _ in range(num_envs)]
    # Episode k is (split, seed, k): the same set whatever the number of environments.
    next_index = 0
    obs, active, returns, results = [], [], [0.0] * num_envs, []
    for env in envs:
        o, _ = env.reset(seed=seed, options={"index": next_index, "family": family})
        next_index += 1
        obs.append(o)
        active.append(True)
    while any(active):
        actions = act(envs, np.stack(obs))
        for i, env in enumerate(envs):
            if not active[i]:
                continue
            o, r, term, trunc, info = env.step(actions[i])
            returns[i] += r
            obs[i] = o
            if term or trunc:
                results.append(
                    {
                        "index": env.episode.seed[2],
                        "family": info["family"],
                        "outcome": info["outcome"],
                        "return": returns[i],
                        "steps": env.steps,
                        # tells a collision at the waypoint from one on the way there
                        "end_distance": info["distance"],
                        "stood_m": stood_m(env),
                    }
                    | (describe(env) if describe else {})
                )
                returns[i] = 0.0
                if progress:
                    progress(len(results))
                if next_index < episodes:
                    obs[i], _ = env.reset(options={"index": next_index, "family": family})
                    next_index += 1
                else:
                    active[i] = False
    return sorted(results, key=lambda r: r["index"])


def stood_m(env: PolarNavEnv) -> float:
    """How far the robot moved over the last STANDOFF_WINDOW_S of its episode, m: the
    farthest of its poses then from where it ended."""
    steps = max(1, round(STANDOFF_WINDOW_S / env.params.dt))
    xy = np.array([pose[:2] for pose in env.trajectory[-(steps + 1) :]])
    return float(np.hypot(*(xy - xy[-1]).T).max())


def is_standoff(result: dict) -> bool:
    return result["outcome"] == "timeout" and result.get("stood_m", math.inf) < STANDOFF_M


def report(results: list[dict], seed: int, split: str = "eval") -> dict:
    by_family: dict[str, list[str]] = defaultdict(list)
    for r in results:
        by_family[r["family"]].append(r["outcome"])
    standoffs = [r for r in results if is_standoff(r)]
    return {
        "split": split,
        "seed": seed,
        "overall": rates([r["outcome"] for r in results]),
        # timeouts where the robot stood its last STANDOFF_WINDOW_S (the rest: slow runs)
        "standoffs": {
            "count": len(standoffs),
            "rate": len(standoffs) / len(results) if results else 0.0,
            "ci95": list(wilson_interval(len(standoffs), len(results))),
            "episodes": [r["index"] for r in standoffs],
        },
        "mean_return": float(np.mean([r["return"] for r in results])) if results else 0.0,
        "mean_steps": float(np.mean([r["steps"] for r in results])) if results else 0.0,
        "per_family": {f: rates(o) for f, o in sorted(by_family.items())},
    }


def policy_actor(policy) -> Callable:
    return lambda envs, obs: policy.act(obs)


def shielded_actor(actor: Callable) -> Callable:
    """``actor`` behind the robot agent's on-board safety shield, as a deployed robot drives
    it: each command is filtered against the scan of the state it answers."""
    from robot_agent.shield import SafetyShield

    shields: dict[int, SafetyShield] = {}

    def act(envs: list[PolarNavEnv], obs: np.ndarray) -> np.ndarray:
        actions = np.array(actor(envs, obs), dtype=np.float64)
        for i, env in enumerate(envs):
            shield = shields.get(id(env))
            if shield is None:
                shield = shields[id(env)] = SafetyShield(
                    env.episode.world.footprint, env.params.limits
                )
            stamp = env.steps * env.params.dt
            scan = env.lidar.params.to_laserscan("eval", env.steps, stamp, env.last_ranges)
            shield.set_scan(scan)  # taken where the robot stands: no motion to undo
            actions[i, 0], actions[i, 1], _ = shield.filter(*actions[i])
        return actions

    return act


def planner_actor(planner) -> Callable:
    from training.demos import expert_action

    return lambda envs, obs: np.stack([expert_action(e, planner) for e in envs])


def teacher_actor(
    keep_left: float | None = None, predict_s: float | None = None, escape: bool | None = None
) -> Callable:
    """The training teacher of the edge-cpu preset, its options overridden where given."""
    from training.demos import Expert
    from training.presets import preset

    cfg = preset("edge-cpu")
    given = {"keep_left": keep_left, "predict_s": predict_s, "escape": escape}
    params = cfg.expert.model_copy(update={k: v for k, v in given.items() if v is not None})
    expert = Expert(cfg.env.limits, params)
    return lambda envs, obs: np.stack([expert.action(e) for e in envs])
