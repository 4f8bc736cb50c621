"""The clutter family of the training generator: BARN-like fields, drawn on request only,
and `sacplanner eval --family clutter`."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.ndimage import distance_transform_edt

from common.costmap import CostmapParams
from sacplanner.cli import main
from sim.scenarios.training import (
    ALL_FAMILIES,
    FAMILIES,
    GeneratorParams,
    TrainingScenarioGenerator,
)
from training.env import PolarNavEnv

WIDTH = CostmapParams().footprint_width


def test_clutter_is_drawn_on_request_and_never_in_the_training_mix():
    gen = TrainingScenarioGenerator()
    assert "clutter" in ALL_FAMILIES and "clutter" not in FAMILIES
    assert all(gen.sample("train", 0, i).family != "clutter" for i in range(60))
    env = PolarNavEnv()
    _, info = env.reset(seed=0, options={"family": "clutter"})
    assert info["family"] == env.episode.family == "clutter"


def test_an_unknown_family_is_refused_with_the_known_ones():
    with pytest.raises(ValueError, match="clutter"):
        TrainingScenarioGenerator().sample("eval", 0, 0, "forest")


@pytest.mark.parametrize("index", range(6))
def test_the_way_through_a_clutter_field_passes_gaps_of_the_drawn_widths(index):
    params = GeneratorParams()
    lo, hi = (w * WIDTH for w in params.clutter_passages)
    ep = TrainingScenarioGenerator(params).sample("eval", 0, index, "clutter")
    grid = ep.world.grid
    free = ~grid.occupied()
    clearance = distance_transform_edt(free) * grid.resolution  # to the nearest occupied cell
    rows, cols = grid.world_to_cell(ep.path[:, 0], ep.path[:, 1])
    narrowest = 2.0 * float(clearance[rows.astype(int), cols.astype(int)].min())
    # The robot fits (the plan keeps its half width from every obstacle), and there is no
    # way round the field: the way passes a gap no wider than the widest drawn (to the
    # resolution the obstacles are stamped at).
    assert WIDTH - grid.resolution <= narrowest <= hi + 2 * grid.resolution
    assert narrowest >= lo - 2 * grid.resolution


def test_eval_runs_the_clutter_family(tmp_path):
    out = tmp_path / "clutter.json"
    args = ["eval", "--planner", "sp", "--family", "clutter", "--episodes", "2", "--envs", "2"]
    assert main([*args, "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert list(report["per_family"]) == ["clutter"]
    assert report["per_family"]["clutter"]["episodes"] == 2
    assert np.isclose(
        sum(report["overall"][k]["rate"] for k in ("goal", "collision", "timeout", "lost_sight")),
        1.0,
    )
