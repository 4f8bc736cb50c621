"""The robot's thin install: the base package alone, in a fresh virtual environment.

pip (this venv's own, `--python`) installs a copy of the project's sources into a new venv
made without pip, from the registries pip is configured with (locally cached on CI), with
`--no-compile` as docs/ros2.md says to install on a robot. What it brings is measured, the
agent's modules load in it without any extra, the commands that need an extra say which,
and once the `sim` extra is added, a simulated robot from it drives against an edge served
from this process.
"""

from __future__ import annotations

import ast
import importlib.metadata
import json
import os
import re
import shutil
import subprocess
import sys
import tomllib
from collections.abc import Iterator
from pathlib import Path

import pytest
from edgeutil import edge_in_thread
from netutil import loopback_endpoint

from common.config import ZenohSettings
from sacplanner.extras import EXTRA_OF_MODULE
from services.edge import EdgeSettings
from sim.driver import OPEN_START

pytestmark = pytest.mark.timeout(240)  # two pip installs; about 15 s each on an idle machine

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("common", "sim", "training", "services", "robot_agent", "sacplanner")
MAX_SITE_PACKAGES_MB = 120  # the aim for the agent's install, without ROS 2
INSTALL_TIMEOUT_S = 180
AGENT_MODULES = (
    "robot_agent.agent",
    "robot_agent.watchdog",
    "robot_agent.shield",
    "robot_agent.drivers.base",
    "sacplanner.commands.agent",
)


def site_packages(venv: Path) -> Path:
    (path,) = (venv / "lib").glob("python3*/site-packages")
    return path


def size_mb(path: Path) -> float:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file()) / 1e6


def pip_install(venv: Path, requirement: str) -> None:
    subprocess.run(
        [sys.executable, "-m", "pip", "--python", str(venv / "bin" / "python")]
        + ["install", "-q", "--no-compile", "--disable-pip-version-check", requirement],
        check=True,
        timeout=INSTALL_TIMEOUT_S,
        capture_output=True,
    )


def run_in(venv: Path, *argv: str, timeout: float = 60) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "VIRTUAL_ENV"))}
    return subprocess.run(
        [str(venv / "bin" / argv[0]), *argv[1:]],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
        cwd=venv,  # not the work tree: its packages must come from the venv
    )


@pytest.fixture(scope="module")
def source(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The project's installable files, copied so that the build leaves the work tree alone."""
    src = tmp_path_factory.mktemp("src")
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    ignore = shutil.ignore_patterns("__pycache__", "*.egg-info")
    for package in PACKAGES:
        shutil.copytree(ROOT / package, src / package, ignore=ignore)
    return src


@pytest.fixture(scope="module")
def thin(source: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    venv = tmp_path_factory.mktemp("thin") / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    pip_install(venv, str(source))
    yield venv


def test_the_base_install_is_the_agent_alone_within_its_size(thin: Path):
    size = size_mb(site_packages(thin))
    print(f"thin install: {size:.1f} MB of site-packages")
    assert size <= MAX_SITE_PACKAGES_MB, f"{size:.1f} MB"
    # The agent's modules load, and load none of the extras (nor could they).
    probe = (
        "import importlib, importlib.util, json, sys\n"
        f"for m in {AGENT_MODULES!r}: importlib.import_module(m)\n"
        f"extras = {sorted(EXTRA_OF_MODULE)!r}\n"
        "print(json.dumps({'loaded': [m for m in extras if m in sys.modules],"
        " 'installed': [m for m in extras if importlib.util.find_spec(m)]}))\n"
    )
    done = run_in(thin, "python", "-c", probe)
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout) == {"loaded": [], "installed": []}


def test_agent_help_works_and_commands_that_need_an_extra_name_it(thin: Path):
    helped = run_in(thin, "sacplanner", "agent", "--help")
    assert helped.returncode == 0, helped.stderr
    assert "--driver {sim,ros2}" in helped.stdout
    listing = run_in(thin, "sacplanner", "--help")
    assert listing.returncode == 0, listing.stderr
    assert "serve" in listing.stdout and "needs the `sim` extra" in listing.stdout
    for argv in (
        ["serve", "--workers", "1"],
        ["train", "--episodes", "3"],
        ["agent", "--driver", "sim", "--duration", "1"],
    ):
        refused = run_in(thin, "sacplanner", *argv)
        assert refused.returncode == 2, (argv, refused.stderr)
        assert "Traceback" not in refused.stderr
        # It names the missing module, the extra that brings it, and the one with them all.
        found = re.search(r"\(module '(\w+)' is not installed\)", refused.stderr)
        assert found, (argv, refused.stderr)
        extra = EXTRA_OF_MODULE[found.group(1)]
        assert f"pip install 'sacplanner[{extra}]'" in refused.stderr, (argv, refused.stderr)
        assert "'sacplanner[train]' for every extra" in refused.stderr
    # Without the ROS 2 wheels the ros2 driver says where rclpy comes from.
    no_ros = run_in(thin, "sacplanner", "agent", "--driver", "ros2", "--duration", "1")
    assert no_ros.returncode == 2 and "pip install .[ros2]" in no_ros.stderr, no_ros.stderr


def test_with_the_sim_extra_a_simulated_robot_from_it_drives_against_an_edge(
    thin: Path, source: Path
):
    pip_install(thin, f"{source}[sim]")
    print(f"thin install + sim extra: {size_mb(site_packages(thin)):.1f} MB of site-packages")
    endpoint = loopback_endpoint()
    settings = EdgeSettings(zenoh=ZenohSettings(listen=[endpoint]), planner="sp")
    with edge_in_thread(settings):
        done = run_in(
            thin,
            *("sacplanner", "agent", "--driver", "sim", "--scenario", "open"),
            *("--connect", endpoint, "--planner", "sp", "--duration", "5"),
            timeout=60,
        )
    assert done.returncode == 0, done.stderr
    (summary,) = [json.loads(line) for line in done.stdout.splitlines() if line.startswith("{")]
    assert summary["accepted"] > 5 and summary["collision"] is None, summary
    # In 5 s at up to 0.5 m/s the robot is well on its way along x to the goal, 8 m off.
    assert summary["pose"][0] > OPEN_START[0] + 0.5, summary


def test_every_module_an_extra_brings_is_known_with_that_extra():
    """The hint of a missing extra (sacplanner.extras) agrees with pyproject.toml."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    extra_of_dist = {}
    for extra in ("sim", "edge", "train"):  # the first extra listing a package brings it
        for requirement in project["optional-dependencies"][extra]:
            name = re.split(r"[=<>\[;\s]", requirement)[0].lower().replace("_", "-")
            if name != project["name"]:  # an extra that includes another
                extra_of_dist.setdefault(name, extra)
    dists = importlib.metadata.packages_distributions()
    imported = set()
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.Import):
                    imported |= {alias.name.split(".")[0] for alias in node.names}
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    imported.add(node.module.split(".")[0])
    checked = 0
    for module in sorted(imported):
        for dist in dists.get(module, []):
            extra = extra_of_dist.get(dist.lower().replace("_", "-"))
            if extra is not None:
                checked += 1
                assert EXTRA_OF_MODULE.get(module) == extra, (module, dist, extra)
    assert checked >= len(EXTRA_OF_MODULE)
