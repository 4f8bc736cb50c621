"""Local planners by name: what the inference service and the CLI build from a setting."""

from __future__ import annotations

from pathlib import Path

from common.robot import DEFAULT_ROBOT, RobotModel
from services.inference.planners.base import LocalPlanner

PLANNER_NAMES = ("sac", "dwa", "sp")


def make_planner(
    name: str, policy_path: str | Path | None = None, robot: RobotModel | None = None
) -> LocalPlanner:
    """The planner called `name`: "sac" (the shipped policy), "dwa" or "sp" (shortest path).

    `policy_path` is for "sac" only (default: the shipped models/sacplanner-drq.pt); the
    policy's own action scale bounds its commands, so `robot` (its drive limits, and for
    dwa its footprint) applies to dwa and sp.
    """
    robot = robot or DEFAULT_ROBOT
    if name == "sac":
        return _sac_planner(policy_path)
    if name == "dwa":
        from services.inference.planners.dwa import DWAParams, DWAPlanner

        fp = robot.footprint
        params = DWAParams(footprint_length=fp.length, footprint_width=fp.width)
        return DWAPlanner(robot.limits, params)
    if name == "sp":
        from services.inference.planners.shortest_path import ShortestPathPlanner

        return ShortestPathPlanner(robot.limits)
    raise ValueError(f"unknown planner {name!r}, choose one of {', '.join(PLANNER_NAMES)}")


def check_planners(names: list[str], policy_path: str | Path | None = None) -> None:
    """Refuse, before anything loads, planner names that do not exist and a policy file
    given that is not there (what `make_planner` would fail on later, in a worker)."""
    unknown = [name for name in names if name not in PLANNER_NAMES]
    if unknown:
        raise ValueError(f"unknown planner(s) {unknown}, choose from {', '.join(PLANNER_NAMES)}")
    if "sac" in names and policy_path is not None:
        _require_policy(Path(policy_path))


def _sac_planner(policy_path: str | Path | None) -> LocalPlanner:
    if policy_path is not None:
        _require_policy(Path(policy_path))  # before importing torch: a typo fails fast
    # Imported here: torch is only loaded by deployments that serve the policy.
    from services.inference.planners.sac import DEFAULT_POLICY, SACPlanner

    path = Path(policy_path) if policy_path is not None else DEFAULT_POLICY
    _require_policy(path)
    return SACPlanner(path)


def _require_policy(path: Path) -> None:
    if not path.is_file():
        raise FileNotFoundError(
            f"SAC policy checkpoint not found: {path}. Train one with "
            "`sacplanner train --out runs/drq` and copy runs/drq/policy.pt to "
            "models/sacplanner-drq.pt, pass --policy PATH (SACP_POLICY_PATH), "
            "or serve --planner dwa|sp."
        )
