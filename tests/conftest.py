"""Suite-wide settings for running the tests in parallel (`make test`: pytest -n 3).

- Three workers on a 2-core machine: most of the suite waits on real time (robots driving,
  Zenoh round trips, denials awaited), so a third worker runs while two compute.
- Each xdist worker keeps torch (and the processes a test starts) to one thread, so the
  computing tests take a core each and leave the real-time tests beside them a share.
- The longest modules are collected first, so that xdist hands them out at the start and
  no worker is left alone with one of them at the end. The order of tests within a
  module is kept, and no test depends on another's order.
- Tests that must not run beside one another, or that share an expensive module fixture,
  carry `pytest.mark.xdist_group(...)`; `--dist loadgroup` keeps a group on one worker.
- SIGINT is handled as in a terminal even when the run was started as a background job.
"""

from __future__ import annotations

import os
import signal

import pytest

# A shell starts a background job (`make test &`, nohup) with SIGINT ignored, and what is
# ignored stays ignored in every process started from it: the tests that stop a process
# with SIGINT, as compose stops the sim robots and the demo its fleet, then wait in vain
# and kill it. Python's own handler again; a process this run starts gets the default.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)

if os.environ.get("PYTEST_XDIST_WORKER"):
    for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(_var, "1")

# Modules whose tests take tens of seconds each (pytest --durations), longest first.
LONG_MODULES = (
    "test_training.py",
    "test_shipped_model.py",
    "test_deploy_smoke.py",
    "test_system.py",
    "test_ros2_shim.py",
    "test_ros2_launch.py",
    "test_ros2_action.py",
    "test_thin_install.py",
    "test_teacher.py",
    "test_stress_bench.py",
)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    def rank(item: pytest.Item) -> int:
        name = item.path.name
        return LONG_MODULES.index(name) if name in LONG_MODULES else len(LONG_MODULES)

    items.sort(key=rank)  # stable: each module keeps its own order
