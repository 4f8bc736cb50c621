"""The shipped policy's report is written from the checkpoint's own metadata."""

import json

import torch

from common.polar import StateParams
from services.inference.planners.sac import DEFAULT_POLICY
from services.inference.policy import NetworkConfig, PolicyNetwork, policy_blob
from training.evaluate import report
from training.model_card import write_model_card

RESULTS = [
    {"index": i, "family": f, "outcome": o, "return": 1.0, "steps": 10}
    for i, (f, o) in enumerate([("open", "goal"), ("doorway", "goal"), ("doorway", "collision")])
]


def _card(tmp_path, record: dict, command: str, frame_stack: int = 1, frame_gap: int = 1) -> str:
    net = NetworkConfig(obs_shape=(2 * frame_stack, 32, 32))
    meta = net.policy_meta(StateParams(), frame_stack, frame_gap, dt=0.2)
    policy = tmp_path / "policy.pt"
    torch.save(policy_blob(PolicyNetwork(net), meta, record), policy)
    rep = tmp_path / "eval.json"
    rep.write_text(json.dumps(report(RESULTS, seed=0)))
    out = tmp_path / "card.md"
    write_model_card(policy, tmp_path, rep, out, command)
    return out.read_text()


def test_the_card_names_the_runs_preset_and_its_stacking(tmp_path):
    record = {"config": {"name": "edge-cpu-gap"}}
    text = _card(tmp_path, record, "sacplanner train --preset edge-cpu --seed 0", 2, frame_gap=3)
    assert "| preset | edge-cpu-gap (" in text  # the record's, not the command's
    assert "2 states 0.6 s apart" in text
    assert "| **all** | 3 | 66.7%" in text and "| doorway | 2 | 50.0%" in text


def test_a_run_without_a_recorded_preset_takes_it_from_the_command(tmp_path):
    command = "# its first part, then:\nsacplanner train --preset paper --resume"
    text = _card(tmp_path, {"config": {}}, command)
    assert "| preset | paper (" in text
    assert "one state per step" in text


def test_the_card_names_the_machines_the_run_trained_on(tmp_path):
    amx = {"cpu": "Xeon", "cpus": 2, "torch_threads": 2, "device": "cpu", "torch": "2.13.0"}
    amx |= {"conv_precision": "bf16", "channels_last": True}
    record = {"config": {}, "machines": [{"cpu": "not recorded"}, amx]}
    text = _card(tmp_path, record, "sacplanner train --preset edge-cpu")
    row = "| machine | not recorded; then Xeon (2 CPUs, 2 torch threads, cpu; bf16 "
    assert row + "convolutions, channels-last; torch 2.13.0) |" in text
    assert "| machine | not recorded |" in _card(tmp_path, {"config": {}}, "sacplanner train")


def test_the_shipped_card_is_what_the_writer_makes_of_the_shipped_checkpoint(tmp_path, monkeypatch):
    card = DEFAULT_POLICY.with_suffix(".md")
    shipped = card.read_text()
    command = shipped.split("```\n", 1)[1].split("\n```", 1)[0]
    extra = shipped[shipped.index("## What changed") :]
    monkeypatch.chdir(DEFAULT_POLICY.parents[1])  # the card names the policy from the root
    policy = DEFAULT_POLICY.relative_to(DEFAULT_POLICY.parents[1])
    eval_json = DEFAULT_POLICY.with_suffix(".eval.json")
    write_model_card(policy, tmp_path, eval_json, tmp_path / card.name, command, extra[:-1])
    written, kept = (tmp_path / card.name).read_text().splitlines(), shipped.splitlines()
    # Two rows were written by hand: the machine (the checkpoint predates its record)
    # and the stacking, in an earlier wording.
    edited = [i for i, (a, b) in enumerate(zip(written, kept, strict=True)) if a != b]
    assert [kept[i].split(" | ")[0] for i in edited] == ["| state", "| machine"]
    assert written[edited[0]].replace("2 states", "2 consecutive states") == kept[edited[0]]
