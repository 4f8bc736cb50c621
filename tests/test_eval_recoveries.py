"""`sacplanner eval --shield --recoveries`: the training env's robot driven as deployed, with
the edge's goal supervisor and the robot's recovery motions (training.recovering)."""

from __future__ import annotations

import json

import numpy as np

from sacplanner.cli import main
from services.inference.registry import make_planner
from services.progress import ProgressParams
from training.env import EnvParams, PolarNavEnv
from training.evaluate import planner_actor, run_episodes, shielded_actor
from training.recovering import recovering_actor


def forward(envs, obs):
    """An actor that only ever asks to drive straight on at full speed."""
    return np.tile([0.5, 0.0], (len(envs), 1))


def applied_commands(wrap) -> tuple[np.ndarray, dict]:
    """The commands `wrap(forward)` applied over one doorway episode (it runs into a wall),
    and the episode's result."""
    act, applied = wrap(forward), []

    def recording(envs, obs):
        actions = act(envs, obs)
        applied.append(actions[0].copy())
        return actions

    if hasattr(act, "episode_detail"):
        recording.episode_detail = act.episode_detail
    (result,) = run_episodes(recording, 1, 0, EnvParams(), 1, "doorway")
    return np.array(applied), result


def test_held_back_by_the_shield_the_robot_turns_towards_the_plan_before_the_window_ends():
    shielded, held = applied_commands(shielded_actor)
    assert held["outcome"] == "timeout"  # it never finds the door
    assert held["stood_m"] < 0.5  # a stand-off: held at the wall for good
    assert (shielded[:, 0] >= 0.0).all() and (np.abs(shielded[:, 1]) < 0.1).all()
    recovering, result = applied_commands(recovering_actor)
    # The shield slows it to a crawl at the wall: the held rule declares it stuck, and the
    # SAC robot turns towards its plan first.
    assert result["recoveries"][0] == "turn_to_path"
    params = ProgressParams()
    turned = int(np.flatnonzero(np.abs(recovering[:, 1]) >= 0.1)[0])  # the recovery's turn
    assert turned * 0.2 < params.progress_timeout_s  # sooner than the progress window
    # In the held window before, it crept less than the progress rate asks for.
    window = round(params.held_window_s / 0.2)
    assert 0.0 < recovering[turned - window : turned, 0].sum() * 0.2 < params.held_progress_m
    # It moved off the spot it was held at (the actor then drives on into the wall again).
    assert result["stood_m"] > held["stood_m"] + 0.2


def test_eval_with_recoveries_needs_the_shield_and_reports_both(tmp_path, capsys):
    assert main(["eval", "--planner", "sp", "--episodes", "1", "--recoveries"]) == 2
    assert "--shield" in capsys.readouterr().err
    out = tmp_path / "eval.json"
    args = ["eval", "--planner", "sp", "--episodes", "2", "--envs", "2", "--shield"]
    assert main([*args, "--recoveries", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["shield"] is True and report["recoveries"] is True
    assert report["policy"] == "sp + shield + recoveries"
    assert report["overall"]["episodes"] == 2


def run_episode(act, params: EnvParams, index: int) -> str:
    """The outcome of eval-split episode `index` driven by `act`."""
    env = PolarNavEnv(params)
    obs, _ = env.reset(seed=0, options={"index": index})
    while True:
        obs, _, terminated, truncated, info = env.step(act([env], obs[None])[0])
        if terminated or truncated:
            return info["outcome"]


def test_a_wedged_start_is_left_by_a_recovery_turn_the_planners_margin_would_refuse():
    # Episode 1387: the robot starts across a tight turn, corners 1.7 cm from the walls; the
    # way out sweeps them within 6 mm. Held to the planner's 2 cm, no recovery moves it; at
    # the shield's 5 mm for recovery motions, the turn towards the plan frees it.
    params = EnvParams(split="eval")
    sp = planner_actor(make_planner("sp"))
    assert run_episode(recovering_actor(sp, recovery_stop_margin=0.02), params, 1387) == "timeout"
    assert run_episode(recovering_actor(sp), params, 1387) == "goal"
