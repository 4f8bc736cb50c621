"""The shipped policy loads, serves batches, and scores on fresh held-out episodes what its
report says it scores (models/sacplanner-drq.eval.json, made by `sacplanner eval`)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from sacplanner.cli import main
from services.inference.planners.sac import DEFAULT_POLICY
from services.inference.policy import SACPolicy
from training.evaluate import env_params_for, policy_actor, run_episodes, wilson_interval
from training.model_card import eval_table

REPORT = DEFAULT_POLICY.with_suffix(".eval.json")
CARD = DEFAULT_POLICY.with_suffix(".md")


def test_the_report_and_the_card_are_of_the_shipped_weights():
    # A replaced model with the old report beside it went unnoticed once (v7's report
    # stayed beside v8): the report names the weights it evaluated, the card its table.
    report = json.loads(Path(REPORT).read_text())
    assert report["policy_sha256"] == hashlib.sha256(DEFAULT_POLICY.read_bytes()).hexdigest()
    assert report["seed"] == 0 and report["overall"]["episodes"] == 1000
    assert eval_table(report) in CARD.read_text()


def test_shipped_policy_loads_and_acts_on_a_batch():
    policy = SACPolicy.load(DEFAULT_POLICY, "cpu")
    states = np.random.default_rng(0).integers(0, 256, (5, *policy.obs_shape), dtype=np.uint8)
    actions = policy.act(states)
    assert actions.shape == (5, 2) and np.isfinite(actions).all()
    assert (actions[:, 0] >= -0.3 - 1e-5).all() and (actions[:, 0] <= 0.5 + 1e-5).all()
    np.testing.assert_allclose(policy.act(states[2]), actions[2], atol=1e-5)


def test_the_served_graph_acts_as_the_network_it_was_made_of():
    # On the CPU, act() runs the network exported to an ONNX Runtime session; it must give
    # the eager modules' actions, for every batch size a fleet makes.
    policy = SACPolicy.load(DEFAULT_POLICY, "cpu")
    rng = np.random.default_rng(1)
    for batch in (1, 2, 7, 32):
        states = rng.integers(0, 256, (batch, *policy.obs_shape), dtype=np.uint8)
        with torch.no_grad():
            eager = policy.network(torch.as_tensor(states)).numpy()
        np.testing.assert_allclose(policy.act(states), eager, rtol=0, atol=1e-5)
    assert policy._served is not None  # the session, not the modules, answered


@pytest.mark.timeout(400)
def test_shipped_policy_scores_what_its_report_says_on_fresh_held_out_episodes():
    report = json.loads(Path(REPORT).read_text())
    claimed = report["overall"]["goal"]
    policy = SACPolicy.load(DEFAULT_POLICY, "cpu")
    # Seed 2 of the eval split: episodes neither the report (seed 0) nor the checkpoint
    # choice (seed 1) used, nor training.
    results = run_episodes(
        policy_actor(policy), 100, seed=2, params=env_params_for(policy.meta), num_envs=10
    )
    successes = sum(r["outcome"] == "goal" for r in results)
    assert successes >= 95, f"{successes}/100 held-out successes"
    lo, hi = wilson_interval(successes, len(results))
    assert lo <= claimed["ci95"][1] and hi >= claimed["ci95"][0], (
        f"{successes}/100 here against {claimed['rate']:.3f} reported"
    )


def test_eval_names_the_checkpoint_it_scored(tmp_path):
    out = tmp_path / "eval.json"
    args = ["eval", "--policy", str(DEFAULT_POLICY), "--episodes", "6", "--envs", "3"]
    assert main([*args, "--seed", "2", "--json", str(out)]) == 0
    rep = json.loads(out.read_text())
    assert rep["policy_sha256"] == hashlib.sha256(DEFAULT_POLICY.read_bytes()).hexdigest()
    assert rep["overall"]["episodes"] == len(rep["episodes_detail"]) == 6
