"""Policy files: the typed PolicyMeta saved with the weights, the legacy form the shipped
model is in, and clear errors on metadata that is wrong."""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest
import torch

from common.polar import StateBuilder, StateParams
from services.inference.checkpoint import PolicyFileError, read_policy_file
from services.inference.planners.sac import DEFAULT_POLICY, SACPlanner
from services.inference.policy import NetworkConfig, PolicyNetwork, SACPolicy, policy_blob

STATE = StateParams(n_angle=32, n_range=32)
NET = NetworkConfig(obs_shape=(4, 32, 32), conv_strides=(2, 2, 1, 1), hidden_dim=32, mlp_layers=2)


def legacy_file(path: Path, net: NetworkConfig, meta: dict) -> Path:
    """A policy file in the form runs wrote before PolicyMeta (the shipped model's)."""
    network = PolicyNetwork(net)
    torch.save({"policy": network.state_dict(), "network_config": asdict(net), "meta": meta}, path)
    return path


def test_the_shipped_policy_reads_with_its_input_derived_from_its_state():
    raw = torch.load(DEFAULT_POLICY, weights_only=True)  # tensors and plain data only
    meta = read_policy_file(DEFAULT_POLICY).meta
    stored = raw["meta"]
    assert meta.obs_shape == tuple(raw["network_config"]["obs_shape"])
    assert meta.state == StateParams(**stored["state"]) and meta.state.kind == stored["obs"]
    c, h, w = StateBuilder(meta.state).shape
    assert meta.obs_shape == (c * stored["frame_stack"], h, w)
    assert meta.stack_period == pytest.approx(stored["config"]["env"]["dt"])


def test_a_new_policy_file_is_plain_data_and_reads_back_as_written(tmp_path):
    meta = NET.policy_meta(STATE, frame_stack=2, frame_gap=3, dt=0.1)
    network = PolicyNetwork(NET)
    path = tmp_path / "policy.pt"
    torch.save(policy_blob(network, meta, {"seed": 4}), path)
    assert set(torch.load(path, weights_only=True)) == {"weights", "policy_meta", "training"}
    read = read_policy_file(path)
    assert read.meta == meta and read.training == {"seed": 4}
    assert read.meta.obs_shape == NET.obs_shape and read.meta.stack_period == pytest.approx(0.3)
    policy = SACPolicy.load(path, "cpu")
    states = np.random.default_rng(0).integers(0, 256, (3, *NET.obs_shape), dtype=np.uint8)
    np.testing.assert_allclose(
        policy.act(states), network(torch.as_tensor(states)).detach().numpy(), atol=1e-6
    )


def test_a_network_is_not_saved_with_a_meta_of_other_states():
    with pytest.raises(ValueError, match=r"network input \(4, 32, 32\) is not .* = \(6, 32, 32\)"):
        NET.policy_meta(STATE, frame_stack=3, frame_gap=1, dt=0.2)
    other = replace_sizes(NET.policy_meta(STATE, 2, 1, 0.2), hidden_dim=64)
    with pytest.raises(ValueError, match="not the one its meta describes"):
        policy_blob(PolicyNetwork(NET), other, {})


def replace_sizes(meta, **sizes):
    return meta.model_copy(update={"network": meta.network.model_copy(update=sizes)})


def test_a_legacy_file_whose_stored_input_is_not_its_state_is_refused(tmp_path):
    path = legacy_file(tmp_path / "p.pt", NET, {"frame_stack": 3, "state": STATE.model_dump()})
    with pytest.raises(PolicyFileError, match=r"network_config.obs_shape \(4, 32, 32\) is not"):
        read_policy_file(path)


def test_a_legacy_run_that_recorded_its_torch_version_still_reads(tmp_path):
    # torch.__version__ is a str subclass, which a plain-data load would refuse.
    meta = {"frame_stack": 2, "machines": [{"cpu": "x", "torch": torch.__version__}]}
    read = read_policy_file(legacy_file(tmp_path / "p.pt", NET, meta))
    assert read.training["machines"][0]["torch"] == torch.__version__


def test_a_legacy_cartesian_run_is_served_the_image_it_was_trained_on(tmp_path):
    # Its meta's state kept the default kind; the run's image is its "obs".
    net = NetworkConfig(obs_shape=(3, 32, 32), hidden_dim=32, mlp_layers=2)
    meta = {"obs": "cart_channel", "state": StateParams().model_dump(), "frame_stack": 1}
    planner = SACPlanner(legacy_file(tmp_path / "p.pt", net, meta), "cpu")
    assert planner.policy.meta.state.kind == "cart_channel"
    assert planner.states.shape == net.obs_shape


@pytest.mark.parametrize(
    ("meta", "named"),
    [
        ({"frame_stack": "two"}, "frame_stack"),
        ({"config": {"env": {"frame_gap": 0}}}, "frame_gap"),
        ({"config": {"env": ["dt", 0.2]}}, "meta.config.env: not a dict"),
        ({"state": {"n_angle": 2}}, "state.n_angle"),
    ],
)
def test_bad_legacy_metadata_names_the_field(tmp_path, meta, named):
    path = legacy_file(tmp_path / "p.pt", NetworkConfig(), meta)
    with pytest.raises(PolicyFileError, match=named) as err:
        read_policy_file(path)
    assert str(path) in str(err.value)


def test_bad_metadata_of_a_new_file_names_the_field(tmp_path):
    blob = policy_blob(PolicyNetwork(NET), NET.policy_meta(STATE, 2, 1, 0.2), {})
    blob["policy_meta"]["dt"] = -1.0
    del blob["policy_meta"]["action_low"]
    torch.save(blob, tmp_path / "p.pt")
    with pytest.raises(PolicyFileError, match=r"bad policy_meta \(dt: .*; action_low: Field"):
        read_policy_file(tmp_path / "p.pt")


def test_what_is_no_policy_file_or_would_run_pickled_code_is_refused(tmp_path):
    torch.save({"weights": {}}, tmp_path / "other.pt")
    with pytest.raises(PolicyFileError, match="not a sacplanner policy file"):
        read_policy_file(tmp_path / "other.pt")
    blob = policy_blob(PolicyNetwork(NET), NET.policy_meta(STATE, 2, 1, 0.2), {})
    torch.save(blob | {"training": {"run": Path("runs/x")}}, tmp_path / "pickled.pt")
    with pytest.raises(PolicyFileError, match="not unpickled"):
        read_policy_file(tmp_path / "pickled.pt")
