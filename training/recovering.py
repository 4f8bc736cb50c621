"""An actor in the training env driven as a deployed robot with recoveries: behind the
agent's safety shield, followed by the edge's goal supervisor (services.goal_outcome), and
running its recovery motions (robot_agent.recovery) when stuck.

The env's goal is its waypoint, planned once by the generator: ``clear_and_replan`` has no
costmap or plan of its own to redo here and passes; ``sp_handoff`` drives with the SP
planner on the env's costmap. A goal the supervisor aborts stands still (zero commands) to
the env's end, which counts it as a timeout; so do the stand-offs that no recovery ends.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from common.gridpath import plan_bearing
from common.messages import ROBOT_RECOVERIES, Waypoint
from robot_agent.recovery import RecoveryMotion
from robot_agent.shield import RECOVERY_STOP_MARGIN, SafetyShield, planner_verdict
from services.goal_outcome import GoalParams, GoalSupervisor
from training.env import PolarNavEnv

ROBOT_ID = "eval"
NO_WAYPOINTS = np.zeros((0, 2), np.float32)


class _Robot:
    """One env's deployed robot for the length of an episode."""

    def __init__(self, env: PolarNavEnv, params: GoalParams | None, recovery_stop_margin: float):
        self.episode = env.episode
        limits, footprint = env.params.limits, env.episode.world.footprint
        self.shield = SafetyShield(footprint, limits, recovery_stop_margin=recovery_stop_margin)
        self.goals = GoalSupervisor(params)
        self.motion = RecoveryMotion(
            limits=limits, footprint=footprint, stop_margin=recovery_stop_margin
        )
        self.verdict = "clear"  # the shield's on the last command, as the odometry reports it
        self.refused = 0  # commands the shield refused, recoveries' own included

    def command(self, env: PolarNavEnv, v: float, w: float, planned_by_sp) -> tuple[float, float]:
        t = env.steps * env.params.dt
        pose = (env.robot.x, env.robot.y, env.robot.yaw)
        scan = env.lidar.params.to_laserscan(ROBOT_ID, env.steps, t, env.last_ranges)
        waypoint, _ = self.goals.review(self._waypoint(env, t), pose[:2], self.verdict, "ok", "sac")
        if waypoint.goal_outcome == "aborted":
            v, w = 0.0, 0.0
        elif waypoint.recovery in ROBOT_RECOVERIES:
            self.motion.set_scan(scan, pose)
            bearing = plan_bearing(self.episode.path, *pose)  # as the edge's command carries it
            v, w = self.motion.command(
                waypoint.recovery, pose, self.verdict == "shield_stop", bearing
            )
        else:
            self.motion.stop()
            self.motion.record(pose)
            if waypoint.recovery == "sp_handoff":
                v, w = (float(a) for a in planned_by_sp(env))
        self.shield.set_scan(scan)  # taken where the robot stands: no motion to undo
        v_out, w_out, state = self.shield.filter(v, w, recovering=self.motion.running is not None)
        self.verdict = planner_verdict((v, w), (v_out, w_out), state, self.shield.limits)
        self.refused += self.verdict == "shield_stop"
        return v_out, w_out

    def detail(self) -> dict:
        """What the recoveries did in this episode, for its eval result."""
        goal = self.goals.snapshot().get(ROBOT_ID, {})
        return {
            "recoveries": self.goals.history(ROBOT_ID),
            "goal_outcome": goal.get("outcome", "active"),
            "goal_reason": goal.get("reason", ""),
            "refused": self.refused,
        }

    def _waypoint(self, env: PolarNavEnv, t: float) -> Waypoint:
        ep = env.episode
        return Waypoint(
            robot_id=ROBOT_ID,
            seq=env.steps,
            stamp=t,
            x=ep.waypoint[0],
            y=ep.waypoint[1],
            path=ep.path,
            waypoints=NO_WAYPOINTS,
            goal_x=ep.waypoint[0],
            goal_y=ep.waypoint[1],
            goal_id=1,
            goal_reached=False,  # the env ends the episode at its goal
            plan_ok=True,
        )


def recovering_actor(
    actor: Callable,
    params: GoalParams | None = None,
    recovery_stop_margin: float = RECOVERY_STOP_MARGIN,
) -> Callable:
    """``actor`` as a deployed robot drives it, with the recovery behaviours (held by the
    shield to ``recovery_stop_margin``, ShieldSettings' default)."""
    from services.inference.registry import make_planner
    from training.demos import expert_action

    sp = make_planner("sp")
    robots: dict[int, _Robot] = {}

    def act(envs: list[PolarNavEnv], obs: np.ndarray) -> np.ndarray:
        actions = np.array(actor(envs, obs), dtype=np.float64)
        for i, env in enumerate(envs):
            robot = robots.get(id(env))
            if robot is None or robot.episode is not env.episode:
                robot = robots[id(env)] = _Robot(env, params, recovery_stop_margin)
            actions[i] = robot.command(env, *actions[i], lambda e: expert_action(e, sp))
        return actions

    def episode_detail(env: PolarNavEnv) -> dict:
        robot = robots.get(id(env))
        return robot.detail() if robot is not None and robot.episode is env.episode else {}

    act.episode_detail = episode_detail
    return act
