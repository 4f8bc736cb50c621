"""The shipped policy's report is written from the checkpoint's own meta."""

import json

import torch

from services.inference.policy import NetworkConfig, PolicyNetwork, policy_blob
from training.evaluate import report
from training.model_card import write_model_card

RESULTS = [
    {"index": i, "family": f, "outcome": o, "return": 1.0, "steps": 10}
    for i, (f, o) in enumerate([("open", "goal"), ("doorway", "goal"), ("doorway", "collision")])
]


def _card(tmp_path, meta: dict, command: str) -> str:
    policy = tmp_path / "policy.pt"
    torch.save(policy_blob(PolicyNetwork(NetworkConfig(obs_shape=(4, 32, 32))), meta), policy)
    rep = tmp_path / "eval.json"
    rep.write_text(json.dumps(report(RESULTS, seed=0)))
    out = tmp_path / "card.md"
    write_model_card(policy, tmp_path, rep, out, command)
    return out.read_text()


def test_the_card_names_the_runs_preset_and_its_stacking(tmp_path):
    meta = {
        "frame_stack": 2,
        "config": {"name": "edge-cpu-gap", "env": {"dt": 0.2, "frame_gap": 3}},
    }
    text = _card(tmp_path, meta, "sacplanner train --preset edge-cpu --seed 0")
    assert "| preset | edge-cpu-gap (" in text  # the meta's, not the command's
    assert "2 states 0.6 s apart" in text
    assert "| **all** | 3 | 66.7%" in text and "| doorway | 2 | 50.0%" in text


def test_a_run_without_a_recorded_preset_takes_it_from_the_command(tmp_path):
    text = _card(tmp_path, {"frame_stack": 1, "config": {}}, "sacplanner train --preset paper")
    assert "| preset | paper (" in text
    assert "one state per step" in text


def test_the_card_names_the_machines_the_run_trained_on(tmp_path):
    amx = {"cpu": "Xeon", "cpus": 2, "torch_threads": 2, "device": "cpu", "torch": "2.13.0"}
    amx |= {"conv_precision": "bf16", "channels_last": True}
    meta = {"frame_stack": 1, "config": {}, "machines": [{"cpu": "not recorded"}, amx]}
    text = _card(tmp_path, meta, "sacplanner train --preset edge-cpu")
    row = "| machine | not recorded; then Xeon (2 CPUs, 2 torch threads, cpu; bf16 "
    assert row + "convolutions, channels-last; torch 2.13.0) |" in text
    assert "| machine | not recorded |" in _card(tmp_path, {"config": {}}, "sacplanner train")
