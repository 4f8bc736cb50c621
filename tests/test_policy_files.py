"""A policy file cannot run code, and the edge serves only the weights its model card
describes: what `sacplanner serve` and `sacplanner eval` do with a crafted file, and with
weights that are not the ones their card's report scored."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from sacplanner.cli import main
from services.inference.checkpoint import PolicyFileError, check_model_card
from services.inference.planners.sac import DEFAULT_POLICY
from services.inference.policy import SACPolicy

SACPLANNER = Path(sys.executable).with_name("sacplanner")
REFUSED = "not unpickled: nothing of it ran"


class _RunsCode:
    """Unpickled, it would make a directory: the proof that its code ran."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (os.mkdir, (str(self.marker),))


@pytest.fixture
def crafted(tmp_path) -> tuple[Path, Path]:
    """(a policy file whose unpickling would run code, the path that code would create)."""
    marker = tmp_path / "the-code-ran"
    path = tmp_path / "crafted.pt"
    blob = {"weights": {}, "policy_meta": {}, "training": {"note": _RunsCode(marker)}}
    torch.save(blob, path)
    assert not marker.exists()
    return path, marker


def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(SACPLANNER), *args], capture_output=True, text=True, timeout=60, check=False
    )


def test_the_crafted_file_would_run_code_when_unpickled_as_a_pickle(crafted):
    # control: what torch.load without weights_only (a plain pickle load) does with it
    path, marker = crafted
    torch.load(path, weights_only=False)
    assert marker.is_dir()


@pytest.mark.parametrize("workers", [[], ["--workers", "1"]], ids=["services", "workers"])
def test_serve_refuses_a_policy_file_that_would_run_code(crafted, workers):
    path, marker = crafted
    only = [] if workers else ["--only", "inference"]
    result = run_cli("serve", *only, *workers, "--policy", str(path))
    assert result.returncode == 2, result.stderr
    assert f"{path}: refused: loading it would call posix.mkdir" in result.stderr
    assert REFUSED in result.stderr and "Traceback" not in result.stderr
    assert not marker.exists()


def test_eval_refuses_a_policy_file_that_would_run_code(crafted, capsys):
    path, marker = crafted
    assert main(["eval", "--policy", str(path), "--episodes", "1"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"sacplanner eval: {path}: refused") and REFUSED in err
    assert not marker.exists()


@pytest.fixture
def carded(tmp_path) -> Path:
    """A copy of the shipped policy with its model card's report beside it."""
    path = tmp_path / "policy.pt"
    shutil.copy(DEFAULT_POLICY, path)
    shutil.copy(DEFAULT_POLICY.with_suffix(".eval.json"), tmp_path / "policy.eval.json")
    return path


def test_served_weights_must_be_the_ones_their_card_describes(carded):
    assert check_model_card(carded) == hashlib.sha256(carded.read_bytes()).hexdigest()
    SACPolicy.load(carded, "cpu", check_card=True)  # control: the weights the card scored
    with carded.open("ab") as file:
        file.write(b"\0")  # the same weights still load, but they are not the scored file
    with pytest.raises(PolicyFileError, match="is not the .* its model card's report"):
        SACPolicy.load(carded, "cpu", check_card=True)
    assert SACPolicy.load(carded, "cpu").obs_shape, "unchecked (eval, training) it loads"
    result = run_cli("serve", "--only", "inference", "--policy", str(carded))
    assert result.returncode == 2
    assert "policy.eval.json) was made for" in result.stderr, result.stderr


def test_a_card_without_a_sha256_is_an_error_and_no_card_is_nothing_to_check(carded):
    report = carded.with_suffix(".eval.json")
    report.write_text(json.dumps({"seed": 0}))
    with pytest.raises(PolicyFileError, match="no policy_sha256"):
        check_model_card(carded)
    report.unlink()
    assert check_model_card(carded) is None
