"""Writes a shipped policy's report (models/NAME.md) from its run and its evaluation."""

from __future__ import annotations

import json
import shlex
import shutil
from pathlib import Path

from services.inference.checkpoint import PolicyMeta
from training.demos import ExpertParams
from training.presets import TrainConfig
from training.record import (
    UNRECORDED,
    AveragedSource,
    Machine,
    TrainingRecord,
    read_recorded_policy,
)

FAMILY_ORDER = ("open", "doorway", "tight_turn", "obstacle_in_way", "moving_obstacle")


def _row(name: str, r: dict) -> str:
    cells = []
    for k in ("goal", "collision", "timeout", "lost_sight"):
        lo, hi = r[k]["ci95"]
        cells.append(f"{100 * r[k]['rate']:.1f}% [{100 * lo:.1f}, {100 * hi:.1f}]")
    return f"| {name} | {r['episodes']} | " + " | ".join(cells) + " |"


def _machine(m: Machine) -> str:
    if m.cpus is None:  # a run resumed from a checkpoint that did not record it
        return m.cpu
    layout = ", channels-last" if m.channels_last else ""
    return (
        f"{m.cpu} ({m.cpus} CPUs, {m.torch_threads} torch threads, {m.device}; "
        f"{m.conv_precision} convolutions{layout}; torch {m.torch})"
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
    policy = read_recorded_policy(policy_path)
    if policy.record.config is None:
        raise ValueError(f"{policy_path}: no training config recorded, nothing to describe")
    rep = json.loads(eval_json.read_text())
    curve = run_dir / "learning_curve.png"
    curve_name = out_md.with_suffix(".curve.png").name
    if curve.exists():
        shutil.copyfile(curve, out_md.parent / curve_name)
    eval_cmd = (
        f"sacplanner eval --policy {policy_path.as_posix()} "
        f"--episodes {rep['overall']['episodes']} --seed {rep['seed']}"
    )
    rows = _run_rows(policy.meta, policy.record, policy.record.config, command)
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


def _run_rows(
    meta: PolicyMeta, record: TrainingRecord, cfg: TrainConfig, command: str
) -> list[tuple[str, object]]:
    """The card's table: what the run was, then how it was taught and what is served."""
    agent, net, state = cfg.agent, meta.network, meta.state
    axes = "angle rows, range columns" if state.kind == "polar" else "rows, columns"
    return [
        ("preset", f"{_preset_name(cfg, command)} (`training/presets.py`)"),
        (
            "algorithm",
            f"{agent.algo} (K={agent.k_aug} target / M={agent.m_aug} Q augmentations, "
            f"shift ±{agent.pad} px)",
        ),
        ("seed", record.seed),
        (
            "state",
            f"{state.kind} {list(meta.obs_shape)} (channels, {axes}), {state.max_range} m, "
            f"inflated costs at gamma {state.cost_gamma}" + _stacking(meta),
        ),
        (
            "network",
            f"convs strides {list(net.conv_strides)} x {net.conv_filters} filters, "
            f"{net.feature_dim} features, MLPs {net.mlp_layers} x {net.hidden_dim}",
        ),
        (
            "actor encoder",
            "its own, trained by the actor loss and the BC terms"
            if agent.actor_encoder
            else "the critic's, features detached (the paper's DrQ)",
        ),
        ("episodes", f"{record.episodes} (demos included)"),
        ("environment steps", record.env_steps),
        ("gradient updates", record.updates),
        ("training wall time", f"{record.wall_s / 60:.1f} min"),
        ("machine", "; then ".join(map(_machine, record.machines)) or "not recorded"),
        ("n-step / lock-step envs", f"{cfg.n_step} / {cfg.num_envs}"),
        (
            "demonstrations",
            f"{cfg.demo_episodes} episodes of the shortest-path planner, BC pre-training "
            f"{cfg.bc_pretrain_updates} updates, BC term weight {agent.bc_weight} decaying "
            f"over {agent.bc_decay_updates} updates to {agent.bc_floor}",
        ),
        (
            "expert labels",
            f"{cfg.expert_label_prob:.0%} of visited states labelled with the shortest-path "
            f"planner's action (DAgger); lasting Q-filtered BC term weight "
            f"{agent.bc_filtered_weight}; critic-only warm-up {agent.critic_warmup_updates} "
            "updates",
        ),
        ("teacher", _teacher(cfg.expert)),
        ("served weights", _served(agent.served_ema, record.averaged_from)),
        (
            "training family mix",
            ", ".join(f"{k} {v:g}" for k, v in cfg.env.generator.family_weights.items()),
        ),
        ("temperature floor", agent.alpha_min),
    ]


def _teacher(expert: ExpertParams) -> str:
    parts = []
    if expert.keep_left > 0:
        parts.append(f"passes on the left (keep_left {expert.keep_left})")
    if expert.predict_s > 0:
        parts.append(
            f"waits while its next {expert.yield_distance} m cross a pedestrian's "
            f"coming {expert.predict_s} s"
        )
    return "; ".join(parts) or "the plain shortest path"


def _served(ema: float, averaged: list[AveragedSource]) -> str:
    served = f"EMA of the actor's weights, rate {ema} per actor step" if ema else "the live actor"
    if averaged:
        at = ", ".join(str(a.episodes) for a in averaged)
        served += (
            f"; then the mean of {len(averaged)} checkpoints' served policies (episodes {at}; "
            "`sacplanner average`)"
        )
    return served


def _preset_name(cfg: TrainConfig, command: str) -> str:
    """The run's preset: its config's (runs since the name was recorded), else the
    command's (its ``#`` comment lines skipped)."""
    if cfg.name != UNRECORDED:
        return cfg.name
    words = shlex.split(command, comments=True)
    return words[words.index("--preset") + 1] if "--preset" in words[:-1] else UNRECORDED


def _stacking(meta: PolicyMeta) -> str:
    if meta.frame_stack <= 1:
        return "; one state per step, as the paper"
    return f"; {meta.frame_stack} states {meta.stack_period:g} s apart stacked on the channels"
