"""`sacplanner average`: the weight mean of one run's policies, refused across runs."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from common.polar import StateParams
from sacplanner.cli import main
from services.inference.planners.sac import DEFAULT_POLICY
from services.inference.policy import NetworkConfig, PolicyNetwork, SACPolicy, policy_blob
from training.average import average_policies
from training.record import read_recorded_policy

NET = NetworkConfig(obs_shape=(2, 32, 32), conv_strides=(2, 2, 1, 1), hidden_dim=32, mlp_layers=2)
STATE = StateParams(n_angle=32)
RUN = {"seed": 0, "algo": "drq"}


def saved_policy(
    path, init_seed: int, episodes: int, net=NET, frame_stack=1, frame_gap=1, **record
) -> PolicyNetwork:
    torch.manual_seed(init_seed)
    network = PolicyNetwork(net)
    meta = net.policy_meta(STATE, frame_stack, frame_gap, dt=0.2)
    info = RUN | {"episodes": episodes, "updates": episodes * 10, "wall_s": 1.0} | record
    torch.save(policy_blob(network, meta, info), path)
    return network


def test_the_average_has_the_mean_weights_and_the_newest_meta(tmp_path):
    a = saved_policy(tmp_path / "a.pt", 1, episodes=100)
    b = saved_policy(tmp_path / "b.pt", 2, episodes=200)
    out = tmp_path / "avg" / "mean.pt"
    assert main(["average", str(tmp_path / "a.pt"), str(tmp_path / "b.pt"), "--out", str(out)]) == 0
    policy = SACPolicy.load(out, "cpu")
    for name, tensor in policy.network.state_dict().items():
        mean = (a.state_dict()[name] + b.state_dict()[name]) / 2
        torch.testing.assert_close(tensor, mean)
    record = read_recorded_policy(out).record
    assert record.episodes == 200
    assert [s.episodes for s in record.averaged_from] == [100, 200]
    states = np.random.default_rng(0).integers(0, 255, (4, 2, 32, 32), dtype=np.uint8)
    assert policy.act(states).shape == (4, 2)


def test_policies_of_other_runs_or_networks_are_refused(tmp_path):
    saved_policy(tmp_path / "a.pt", 1, episodes=100)
    saved_policy(tmp_path / "seed1.pt", 2, episodes=200, seed=1)
    wider = replace(NET, hidden_dim=64)
    saved_policy(tmp_path / "wide.pt", 3, episodes=200, net=wider)
    with pytest.raises(ValueError, match="another run .*'seed'"):
        average_policies([tmp_path / "a.pt", tmp_path / "seed1.pt"])
    saved_policy(tmp_path / "gap.pt", 4, episodes=200, frame_gap=3)
    two = replace(NET, obs_shape=(4, 32, 32))
    saved_policy(tmp_path / "two.pt", 5, episodes=200, net=two, frame_stack=2)
    for other in ("gap.pt", "two.pt"):
        with pytest.raises(ValueError, match="stacked otherwise"):
            average_policies([tmp_path / "a.pt", tmp_path / other])
    with pytest.raises(ValueError, match="another network"):
        average_policies([tmp_path / "a.pt", tmp_path / "wide.pt"])
    with pytest.raises(ValueError, match="at least two"):
        average_policies([tmp_path / "a.pt"])
    out = tmp_path / "never.pt"
    assert (
        main(["average", str(tmp_path / "a.pt"), str(tmp_path / "seed1.pt"), "--out", str(out)])
        == 2
    )
    assert not out.exists()


def test_policies_of_the_legacy_form_average_to_a_policy_of_the_current_one(tmp_path):
    shipped = read_recorded_policy(DEFAULT_POLICY)
    averaged = average_policies([DEFAULT_POLICY, DEFAULT_POLICY])
    torch.save(averaged.blob(), tmp_path / "mean.pt")
    again = read_recorded_policy(tmp_path / "mean.pt")
    assert again.meta == shipped.meta
    assert again.record.config == shipped.record.config
    assert [s.path for s in again.record.averaged_from] == [str(DEFAULT_POLICY)] * 2
    for name, tensor in shipped.weights.items():
        torch.testing.assert_close(again.weights[name], tensor)
