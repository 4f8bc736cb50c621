"""`sacplanner bench stress`: its matrix and flags, and the --quick matrix end to end (a real
`sacplanner serve` edge, a simulated robot through the impaired link)."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

import pytest

from sacplanner.benchmarks import stress_bench
from sacplanner.benchmarks.stress_bench import CELL_KEYS, Cell, matrix


def _args(**overrides) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    stress_bench.add_arguments(parser)
    args = parser.parse_args([])
    for key, value in overrides.items():
        setattr(args, key, value)
    return args


def test_the_matrix_starts_clean_and_holds_each_cell_once():
    cells = matrix(_args(delays_ms=[0.0, 100.0], losses=[0.0, 0.05], partitions=[(2.0, 10.0)]))
    assert cells[0] == Cell() and cells[0].clean
    assert cells[1:] == [
        Cell(0.0, 0.0, 0.05),
        Cell(100.0, 30.0, 0.0),
        Cell(100.0, 30.0, 0.05),
        Cell(partition=(2.0, 10.0)),
        Cell(bandwidth_mbps=0.1),
    ]
    impairment = Cell(100.0, 30.0, 0.05).impairment()  # half the round trip each way
    assert (impairment.delay_s, impairment.jitter_s, impairment.loss) == (0.05, 0.015, 0.05)
    assert Cell(bandwidth_mbps=0.1).impairment().bandwidth_bps == 1e5
    assert matrix(_args(partitions=[], bandwidths_mbps=[], delays_ms=[0.0], losses=[0.0])) == [
        Cell()
    ]


@pytest.mark.parametrize(
    "flags",
    [
        ["--partitions", "10/2"],
        ["--bandwidths-mbps", "0"],
        ["--partitions", "2"],
        ["--delays-ms", "-5"],
        ["--mitigations", "sometimes"],
        ["--scenarios", "c9"],
    ],
)
def test_bad_matrix_flags_are_refused(flags):
    parser = argparse.ArgumentParser()
    stress_bench.add_arguments(parser)
    with pytest.raises(SystemExit):
        parser.parse_args(flags)


@pytest.mark.timeout(120)
def test_the_quick_matrix_runs_end_to_end_and_its_json_holds_every_cell(tmp_path):
    out, png = tmp_path / "stress.json", tmp_path / "stress.png"
    command = [sys.executable, "-m", "sacplanner.cli", "bench", "stress", "--quick"]
    done = subprocess.run(
        [*command, "--json", str(out), "--png", str(png)],
        capture_output=True,
        text=True,
        timeout=110,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    figures = json.loads(out.read_text())
    cells = figures["cells"]
    assert [(c["mitigation"], c["delay_ms"], c["loss"]) for c in cells] == [
        ("on", 0.0, 0.0),
        ("on", 200.0, 0.0),
    ]
    for cell in cells:
        assert set(CELL_KEYS) <= set(cell), sorted(set(CELL_KEYS) - set(cell))
        assert cell["robots"] == 1 and len(cell["per_robot"]) == 1
        assert cell["reached"] == 1 and cell["collisions"] == 0
    clean, slow = cells
    assert clean["time_ratio"] == 1.0 and clean["guard_slowed"] == 0
    # 200 ms beyond the watchdog's 150 ms: only the latency guard let it drive, slower.
    assert slow["rtt_p50_ms"] >= 200 and slow["guard_slowed"] > 0 and slow["time_ratio"] > 1.0
    assert figures["aims"]["on"]["all_cells_all_reached_no_collision"] is True
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
