"""Writes a shipped policy's report (models/NAME.md) from its run and its evaluation."""

from __future__ import annotations

import json
import shlex
import shutil
from pathlib import Path

from services.inference.policy import SACPolicy, stacking

FAMILY_ORDER = ("open", "doorway", "tight_turn", "obstacle_in_way", "moving_obstacle")


def _row(name: str, r: dict) -> str:
    cells = []
    for k in ("goal", "collision", "timeout", "lost_sight"):
        lo, hi = r[k]["ci95"]
        cells.append(f"{100 * r[k]['rate']:.1f}% [{100 * lo:.1f}, {100 * hi:.1f}]")
    return f"| {name} | {r['episodes']} | " + " | ".join(cells) + " |"


def _machine(m: dict) -> str:
    if "cpus" not in m:  # a run resumed from a checkpoint that did not record it
        return m.get("cpu", "not recorded")
    layout = ", channels-last" if m.get("channels_last") else ""
    return (
        f"{m['cpu']} ({m['cpus']} CPUs, {m['torch_threads']} torch threads, {m['device']}; "
        f"{m['conv_precision']} convolutions{layout}; torch {m['torch']})"
    )


def eval_table(rep: dict) -> str:
    lines = [
        "| family | episodes | success | collision | timeout | lost sight |",
        "|---|---|---|---|---|---|",
        _row("**all**", rep["overall"]),
    ]
    fams = rep["per_family"]
    for f in FAMILY_ORDER:
        if f in fams:
            lines.append(_row(f, fams[f]))
    return "\n".join(lines)


def write_model_card(
    policy_path: Path, run_dir: Path, eval_json: Path, out_md: Path, command: str, extra: str = ""
) -> None:
    policy = SACPolicy.load(policy_path, "cpu")
    meta = policy.meta
    rep = json.loads(eval_json.read_text())
    curve = run_dir / "learning_curve.png"
    curve_name = out_md.with_suffix(".curve.png").name
    if curve.exists():
        shutil.copyfile(curve, out_md.parent / curve_name)
    cfg = meta.get("config", {})
    agent = cfg.get("agent", {})
    net = agent.get("network", {})
    conv = f"convs strides {net.get('conv_strides')} x {net.get('conv_filters')} filters"
    mlp = (
        f"{net.get('feature_dim')} features, MLPs {net.get('mlp_layers')} x {net.get('hidden_dim')}"
    )
    algo = (
        f"{agent.get('algo')} (K={agent.get('k_aug')} target / M={agent.get('m_aug')} Q "
        f"augmentations, shift ±{agent.get('pad')} px)"
    )
    demos = (
        f"{cfg.get('demo_episodes')} episodes of the shortest-path planner, BC "
        f"pre-training {cfg.get('bc_pretrain_updates')} updates, BC term weight "
        f"{agent.get('bc_weight')} decaying over {agent.get('bc_decay_updates')} updates"
        f" to {agent.get('bc_floor', 0.0)}"
    )
    labels = (
        f"{cfg.get('expert_label_prob', 0.0):.0%} of visited states labelled with the "
        f"shortest-path planner's action (DAgger); lasting Q-filtered BC term weight "
        f"{agent.get('bc_filtered_weight', 0.0)}; critic-only warm-up "
        f"{agent.get('critic_warmup_updates', 0)} updates"
    )
    expert = cfg.get("expert", {})
    parts = []
    if expert.get("keep_left", 0.0) > 0:
        parts.append(f"passes on the left (keep_left {expert['keep_left']})")
    if expert.get("predict_s", 0.0) > 0:
        parts.append(
            f"waits while its next {expert.get('yield_distance', 1.5)} m cross a pedestrian's "
            f"coming {expert['predict_s']} s"
        )
    teacher = "; ".join(parts) or "the plain shortest path"
    ema = agent.get("served_ema", 0.0)
    served = f"EMA of the actor's weights, rate {ema} per actor step" if ema else "the live actor"
    if averaged := meta.get("averaged_from"):
        at = ", ".join(str(a["episodes"]) for a in averaged)
        served += (
            f"; then the mean of {len(averaged)} checkpoints' served policies (episodes {at}; "
            "`sacplanner average`)"
        )
    state = meta.get("state", {})
    weights = cfg.get("env", {}).get("generator", {}).get("family_weights", {})
    mix = ", ".join(f"{k} {v:g}" for k, v in weights.items())
    machine = "; then ".join(map(_machine, meta.get("machines", []))) or "not recorded"
    eval_cmd = (
        f"sacplanner eval --policy {policy_path.as_posix()} "
        f"--episodes {rep['overall']['episodes']} --seed {rep['seed']}"
    )
    rows = [
        ("preset", f"{_preset_name(cfg, command)} (`training/presets.py`)"),
        ("algorithm", algo),
        ("seed", meta.get("seed")),
        (
            "state",
            f"polar {net.get('obs_shape')} (channels, angle rows, range columns), "
            f"{state.get('max_range', 4.0)} m, inflated costs at gamma "
            f"{state.get('cost_gamma', 1.0)}" + _stacking(*stacking(meta)),
        ),
        ("network", f"{conv}, {mlp}"),
        (
            "actor encoder",
            "its own, trained by the actor loss and the BC terms"
            if agent.get("actor_encoder")
            else "the critic's, features detached (the paper's DrQ)",
        ),
        ("episodes", f"{meta.get('episodes')} (demos included)"),
        ("environment steps", meta.get("env_steps")),
        ("gradient updates", meta.get("updates")),
        ("training wall time", f"{meta.get('wall_s', 0) / 60:.1f} min"),
        ("machine", machine),
        ("n-step / lock-step envs", f"{cfg.get('n_step')} / {cfg.get('num_envs')}"),
        ("demonstrations", demos),
        ("expert labels", labels),
        ("teacher", teacher),
        ("served weights", served),
        ("training family mix", mix),
        ("temperature floor", agent.get("alpha_min")),
    ]
    table = "\n".join(["| | |", "|---|---|"] + [f"| {k} | {v} |" for k, v in rows])
    text = "\n\n".join(
        [
            f"# {out_md.stem}",
            "The policy that `sacplanner serve --planner sac` serves by default.",
            "## How it was trained",
            f"```\n{command}\n```",
            table,
            f"![learning curve]({curve_name})",
            "## Evaluation",
            f"`{eval_cmd}`: held-out episodes of the training generator (eval split: disjoint "
            "from every training seed), deterministic actions (the mean); rates with 95% Wilson "
            "intervals.",
            eval_table(rep),
            f"Mean return {rep['mean_return']:.2f}, mean episode length {rep['mean_steps']:.1f}.",
            extra,
        ]
    )
    out_md.write_text(text + "\n")


def _preset_name(cfg: dict, command: str) -> str:
    """The run's preset: its meta's (runs since the name was recorded), else the command's."""
    if cfg.get("name"):
        return cfg["name"]
    words = shlex.split(command)
    return words[words.index("--preset") + 1] if "--preset" in words[:-1] else "unrecorded"


def _stacking(frames: int, period: float) -> str:
    if frames <= 1:
        return "; one state per step, as the paper"
    return f"; {frames} states {period:g} s apart stacked on the channels"
