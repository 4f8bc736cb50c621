"""`sacplanner eval --shield --recoveries`: the training env's robot driven as deployed, with
the edge's goal supervisor and the robot's recovery motions (training.recovering)."""

from __future__ import annotations

import json

import numpy as np

from sacplanner.cli import main
from services.progress import ProgressParams
from training.env import EnvParams
from training.evaluate import run_episodes, shielded_actor
from training.recovering import recovering_actor


def forward(envs, obs):
    """An actor that only ever asks to drive straight on at full speed."""
    return np.tile([0.5, 0.0], (len(envs), 1))


def applied_commands(wrap) -> np.ndarray:
    """The commands `wrap(forward)` applied over one doorway episode (it runs into a wall)."""
    act, applied = wrap(forward), []

    def recording(envs, obs):
        actions = act(envs, obs)
        applied.append(actions[0].copy())
        return actions

    (result,) = run_episodes(recording, 1, 0, EnvParams(), 1, "doorway")
    assert result["outcome"] == "timeout"  # it never finds the door
    return np.array(applied)


def test_held_by_the_shield_the_robot_backs_off_only_with_the_recoveries():
    shielded = applied_commands(shielded_actor)
    assert (shielded[:, 0] >= 0.0).all()  # the shield alone holds it at the wall for good
    recovering = applied_commands(recovering_actor)
    reversed_at = np.flatnonzero(recovering[:, 0] < 0.0)
    assert len(reversed_at) > 0  # back_off
    # Before that it stood, held by the shield (under 5% of top speed), long enough to be
    # declared stuck on the refusals.
    held = np.abs(recovering[: reversed_at[0], 0]) < 0.05 * 0.5
    assert held[-ProgressParams().max_refused_ticks :].all()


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
