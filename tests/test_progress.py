"""Progress checking and goal outcomes at the edge (services.progress, services.goal_outcome),
alone on the messages of a tick and in the closed loop with the deployment's stages."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest

from common.codec import decode, encode
from common.grid import empty_grid
from common.gridpath import plan_bearing
from common.messages import RECOVERY_BEHAVIOURS, ROBOT_RECOVERIES, VelocityCommand, Waypoint
from robot_agent.shield import SafetyShield
from services.goal_outcome import GoalParams, GoalSupervisor, RecoveryParams
from services.inference.registry import make_planner
from services.inference.stage import InferenceStage
from services.progress import ProgressChecker, ProgressParams
from sim.runner import ClosedLoop
from sim.scenarios.unix_maze import Scenario
from sim.shapes import border_walls, fill_box
from sim.world import MovingObstacle, World

TICK = 0.2
NO_POINTS = np.zeros((0, 2), np.float32)


def waypoint(seq: int, goal_id: int = 7, **fields) -> Waypoint:
    values = {
        "robot_id": "r1",
        "seq": seq,
        "stamp": seq * TICK,
        "x": 1.0,
        "y": 0.0,
        "path": NO_POINTS,
        "waypoints": NO_POINTS,
        "goal_x": 5.0,
        "goal_y": 0.0,
        "goal_id": goal_id,
        "goal_reached": False,
        "plan_ok": True,
    }
    return Waypoint(**(values | fields))


def drive(supervisor, ticks, *, start=0, position=lambda seq: (0.0, 0.0), status="ok", **fields):
    """Review `ticks` ticks of a robot at `position(seq)` whose plan has `status`; the
    waypoints planned on and the GoalResults sent."""
    planned, results = [], []
    for seq in range(start, start + ticks):
        wp, result = supervisor.review(
            waypoint(seq, **fields), position(seq), "clear", status, "sac"
        )
        planned.append(wp)
        if result is not None:
            results.append(result)
    return planned, results


# --- the progress checker -------------------------------------------------------------------


def test_a_robot_that_keeps_moving_is_never_stuck():
    checker = ProgressChecker()
    # 0.1 m/s for 100 s: 0.5 m every 5 s, within every 10-s window.
    assert not any(checker.update(0.1 * k * TICK, 0.0, k * TICK) for k in range(500))
    assert checker.progressed >= 19


def test_a_robot_that_stands_is_stuck_once_the_timeout_has_passed_not_before():
    params = ProgressParams()
    checker = ProgressChecker(params)
    stuck_at = next(k * TICK for k in range(1000) if checker.update(0.0, 0.0, k * TICK))
    assert stuck_at == pytest.approx(params.progress_timeout_s)


def test_motion_on_refused_ticks_is_no_progress_and_refusals_in_a_row_are_stuck_at_once():
    params = ProgressParams(progress_timeout_s=60.0)
    checker = ProgressChecker(params)
    # It slides 0.1 m per tick (what a creeping fallback might move), every command refused.
    stuck = [checker.update(0.1 * k, 0.0, k * TICK, "shield_stop") for k in range(20)]
    assert checker.progressed == 0
    assert stuck.index(True) == params.max_refused_ticks - 1
    assert checker.refused_total == 20


def test_a_slowed_command_still_makes_progress():
    checker = ProgressChecker()
    assert not any(checker.update(0.05 * k, 0.0, k * TICK, "shield_slow") for k in range(100))
    assert checker.progressed > 0


def test_a_robot_the_shield_holds_back_to_a_crawl_is_stuck_after_the_held_window():
    params = ProgressParams()
    crawl = 0.5 * params.held_progress_m / params.held_window_s  # half the rate asked for
    checker = ProgressChecker(params)
    stuck = [checker.update(crawl * k * TICK, 0.0, k * TICK, "shield_slow") for k in range(60)]
    assert stuck.index(True) * TICK == pytest.approx(params.held_window_s)
    assert params.held_window_s < params.progress_timeout_s
    # Creeping on at the shield's creep speed (a quarter of 0.5 m/s) is progress, and a clear
    # tick between held ones starts the held window over.
    checker = ProgressChecker(params)
    assert not any(
        checker.update(0.125 * k * TICK, 0.0, k * TICK, "shield_slow") for k in range(60)
    )
    checker = ProgressChecker(params)
    verdicts = ["clear" if k % 10 == 9 else "shield_slow" for k in range(45)]
    assert not any(checker.update(0.0, 0.0, k * TICK, v) for k, v in enumerate(verdicts))


# --- the goal supervisor --------------------------------------------------------------------


def test_a_robot_that_never_moves_gets_every_recovery_in_order_then_is_aborted_with_the_reason():
    supervisor = GoalSupervisor()
    planned, results = drive(supervisor, 600)
    order = RecoveryParams().order_for("sac")
    assert set(order) <= set(RECOVERY_BEHAVIOURS) and order[0] == "turn_to_path"
    assert "sp_handoff" in order and "sp_handoff" not in RecoveryParams().order_for("dwa")
    assert supervisor.history("r1") == order
    ended = [r for r in results if r.outcome != "active"]
    assert ended[0].outcome == "aborted"
    assert ended[0].reason == f"stuck after {len(order)} recoveries"
    assert ended[0].recoveries == len(order)
    # Each recovery was on the waypoints planned on while it ran, in the same order.
    seen = [wp.recovery for wp in planned if wp.recovery is not None]
    assert [name for k, name in enumerate(seen) if k == 0 or seen[k - 1] != name] == order
    assert planned[-1].goal_outcome == "aborted"
    # The first stuck comes after the progress timeout, from the goal's first tick.
    first = next(k for k, wp in enumerate(planned) if wp.recovery is not None)
    assert first * TICK == pytest.approx(ProgressParams().progress_timeout_s)


def first_abort(supervisor, planner: str, shield: str = "clear", ticks: int = 2000):
    """Robot time of the tick a goal that never moves is aborted at, and its GoalResult."""
    for seq in range(ticks):
        wp, result = supervisor.review(waypoint(seq), (0.0, 0.0), shield, "ok", planner)
        if wp.goal_outcome == "aborted":
            return seq * TICK, result
    raise AssertionError("never aborted")


@pytest.mark.parametrize(
    "params",
    [
        GoalParams(),
        # Times that are no multiple of the tick: the rounding must not add up.
        GoalParams(
            progress=ProgressParams(progress_timeout_s=3.3, retry_timeout_s=1.1),
            recovery=RecoveryParams(back_off_s=0.7, turn_to_free_s=0.9, wait_s=0.3),
        ),
        GoalParams(recovery=RecoveryParams(max_recoveries=2)),
    ],
    ids=["defaults", "off_tick_times", "two_recoveries"],
)
@pytest.mark.parametrize("planner", ["sac", "dwa"])
def test_a_robot_that_never_moves_is_aborted_within_the_computed_bound_with_its_reason(
    params, planner
):
    bound = params.abort_bound_s(planner)
    t, result = first_abort(GoalSupervisor(params), planner)
    assert bound - 1e-9 <= t < bound + TICK - 1e-9  # the first tick at or after the bound
    expected = len(params.recoveries_for(planner))
    assert (result.outcome, result.reason) == ("aborted", f"stuck after {expected} recoveries")
    assert result.recoveries == expected


def test_the_default_bound_is_the_documented_figure_and_refusals_only_shorten_it():
    params = GoalParams()
    assert params.abort_bound_s("sac") == pytest.approx(55.5)
    assert params.abort_bound_s("dwa") == pytest.approx(37.5)
    assert params.abort_bound_s("sac", has_sp=False) == pytest.approx(45.5)
    t, result = first_abort(GoalSupervisor(params), "sac", shield="shield_stop")
    assert t < params.abort_bound_s("sac")
    assert result.reason == "stuck after 6 recoveries"


def test_sp_handoff_is_tried_only_for_the_sac_planner():
    supervisor = GoalSupervisor()
    for seq in range(600):
        supervisor.review(waypoint(seq), (0.0, 0.0), "clear", "ok", "dwa")
    assert supervisor.history("r1") == RecoveryParams().order_for("dwa")
    assert supervisor.history("r1")[0] == "clear_and_replan"  # DWA keeps driving first
    assert "sp_handoff" not in supervisor.history("r1")
    assert supervisor.snapshot()["r1"]["reason"] == "stuck after 4 recoveries"


def test_progress_after_a_recovery_starts_the_order_over():
    supervisor = GoalSupervisor(GoalParams(recovery=RecoveryParams(max_recoveries=3)))
    _, _ = drive(supervisor, 60)  # stuck at 10 s: the turn towards the plan first (SAC)
    assert supervisor.history("r1") == ["turn_to_path"]
    # It moves on (1 m in 10 s), then stands again.
    moved = drive(supervisor, 50, start=60, position=lambda seq: (0.02 * (seq - 60), 0.0))
    assert moved[1][-1].outcome == "active"
    drive(supervisor, 200, start=110, position=lambda seq: (1.0, 0.0))
    assert supervisor.history("r1") == ["turn_to_path", "turn_to_path", "sp_handoff"]
    assert supervisor.snapshot()["r1"]["reason"] == "stuck after 3 recoveries"


def test_a_turn_to_the_path_ends_once_the_robot_has_moved_clear_and_its_planner_plans_again():
    params = GoalParams()
    supervisor = GoalSupervisor(params)
    planned, _ = drive(supervisor, 51)  # stuck at 10 s: turn_to_path
    assert planned[-1].recovery == "turn_to_path"
    # It turns, then drives on along the plan at 0.15 m/s: 0.2 m from where it began at 1.4 s.
    speed = 0.15
    on, _ = drive(supervisor, 15, start=51, position=lambda seq: (speed * (seq - 51) * TICK, 0))
    running = [wp.recovery for wp in on]
    ended_at = running.index(None) * TICK
    assert ended_at == pytest.approx(params.recovery.turn_done_m / speed, abs=TICK + 1e-9)
    assert ended_at < params.recovery.turn_to_path_s  # before the recovery's time is up
    # A robot that only turns (stays put) keeps the recovery for its whole time.
    supervisor = GoalSupervisor(params)
    planned, _ = drive(supervisor, 51 + round(params.recovery.turn_to_path_s / TICK) - 1)
    assert planned[-1].recovery == "turn_to_path"


def test_the_plan_bearing_is_the_direction_of_the_plan_ahead_of_its_nearest_point():
    path = np.array([[float(x), 0.0] for x in np.arange(0.0, 2.05, 0.05)], np.float32)
    path = np.vstack([path, [[2.0, y] for y in np.arange(0.05, 2.05, 0.05)]]).astype(np.float32)
    # Beside the plan's start, facing away from it: the plan leads on 0.5 m along it.
    assert plan_bearing(path, 0.0, 0.0, math.pi) == pytest.approx(math.pi, abs=1e-6)
    assert plan_bearing(path, 1.0, 0.1, math.pi / 2) == pytest.approx(
        math.atan2(-0.1, 0.5) - math.pi / 2, abs=1e-3
    )
    # Past the corner the way on is up the second leg.
    assert plan_bearing(path, 2.0, 1.0, 0.0) == pytest.approx(math.pi / 2, abs=1e-3)
    assert plan_bearing(path[:1], 0.0, 0.0, 0.0) is None
    assert plan_bearing(path, *path[-1], 0.0) is None  # at its end: nowhere on to go


def test_a_goal_in_an_obstacle_of_the_map_or_outside_it_is_aborted_at_its_first_tick():
    for status, reason in (
        ("goal_blocked", "goal in an obstacle"),
        ("goal_outside_map", "no plan: goal outside the map"),
    ):
        supervisor = GoalSupervisor()
        planned, results = drive(supervisor, 1, plan_ok=False, status=status)
        assert (results[0].outcome, results[0].reason) == ("aborted", reason)
        assert planned[0].goal_outcome == "aborted"


class Replans:
    """The supervisor's clear and replan hooks, recording the robot time of each call."""

    def __init__(self):
        self.t = 0.0
        self.cleared: list[float] = []
        self.replanned: list[float] = []

    def supervisor(self, params: GoalParams | None = None) -> GoalSupervisor:
        return GoalSupervisor(
            params,
            clear_obstacles=lambda r: self.cleared.append(self.t),
            request_replan=lambda r: self.replanned.append(self.t),
        )


@pytest.mark.parametrize("status", ["no_path", "goal_blocked_now"])
def test_a_goal_without_a_first_plan_is_replanned_on_schedule_then_aborted_no_plan(status):
    params = GoalParams()
    hooks = Replans()
    supervisor = hooks.supervisor(params)
    for seq in range(100):
        hooks.t = seq * TICK
        wp, result = supervisor.review(
            waypoint(seq, plan_ok=False), (0.0, 0.0), "clear", status, "sac"
        )
        if wp.goal_outcome != "active":
            break
    bound = params.no_plan_bound_s()
    assert bound == pytest.approx(5.0)
    assert bound - 1e-9 <= hooks.t < bound + TICK - 1e-9
    assert result.outcome == "aborted" and result.reason.startswith("no plan")
    # Cleared and replanned at its first tick, then once a retry period, each retry.
    expected = [k * params.no_plan_retry_s for k in range(params.no_plan_retries)]
    assert hooks.cleared == pytest.approx(expected) and hooks.replanned == hooks.cleared
    assert supervisor.history("r1") == []  # no recovery motion for a robot without a plan


def test_a_goal_whose_plan_comes_on_a_retry_goes_on_with_a_full_progress_window():
    hooks = Replans()
    supervisor = hooks.supervisor()
    _, results = drive(supervisor, 12, plan_ok=False, status="no_path")  # 2.4 s without
    assert all(r.outcome == "active" for r in results) and len(hooks.cleared) == 3
    planned, results = drive(supervisor, 60, start=12)  # a plan; the robot stands
    assert all(r.outcome == "active" for r in results)
    # Stuck a full progress window after the plan came, not after the goal's first tick.
    first = next(k for k, wp in enumerate(planned) if wp.recovery is not None)
    assert first * TICK == pytest.approx(ProgressParams().progress_timeout_s)


def test_without_plan_retries_a_goal_without_a_path_is_aborted_at_once():
    _, results = drive(
        GoalSupervisor(GoalParams(no_plan_retries=0)), 1, plan_ok=False, status="no_path"
    )
    assert (results[0].outcome, results[0].reason) == ("aborted", "no plan")


def test_a_plan_lost_later_is_not_aborted_at_once():
    supervisor = GoalSupervisor()
    drive(supervisor, 1)
    _, results = drive(supervisor, 5, start=1, plan_ok=False, status="no_path")
    assert all(r.outcome == "active" for r in results)


def test_a_cancelled_goal_ends_cancelled_and_its_ticks_get_a_stop():
    supervisor = GoalSupervisor()
    drive(supervisor, 3)
    assert not supervisor.cancel("r1", 6)  # not its goal
    assert supervisor.cancel("r1", 7)
    planned, results = drive(supervisor, 3, start=3)
    assert (results[0].outcome, results[0].reason) == ("cancelled", "cancelled on request")
    stage = InferenceStage({"sp": make_planner("sp")}, "sp")
    costmap = _costmap(planned[0])
    assert stage.plan(costmap, planned[0]).planner == "stop:cancelled"
    # Re-sent with the same id, it stays ended.
    _, results = drive(supervisor, 10, start=6)
    assert {r.outcome for r in results} == {"cancelled"}


def test_a_cancel_that_comes_before_the_goals_first_tick_cancels_it():
    supervisor = GoalSupervisor()
    supervisor.cancel("r1", 7)
    _, results = drive(supervisor, 1)
    assert results[0].outcome == "cancelled"


def test_the_inference_stage_answers_robot_side_recoveries_with_their_tagged_zero_command():
    stage = InferenceStage({"sac": make_planner("dwa"), "sp": make_planner("sp")}, "sac")
    # The plan leads off to the robot's left (it stands at the origin facing +x).
    path = np.array([[0.0, 0.05 * k] for k in range(40)], np.float32)
    for name in ROBOT_RECOVERIES:
        wp = waypoint(0, path=path).model_copy(update={"recovery": name})
        command = stage.plan(_costmap(wp), wp)
        assert (command.planner, command.v, command.w) == (f"recovery:{name}", 0.0, 0.0)
        assert command.plan_bearing == pytest.approx(math.pi / 2)
        assert decode(encode(command), VelocityCommand) == command
    no_plan = waypoint(0, plan_ok=False).model_copy(update={"recovery": "turn_to_path"})
    assert stage.plan(_costmap(no_plan), no_plan).plan_bearing is None
    handoff = waypoint(0, path=path).model_copy(update={"recovery": "sp_handoff"})
    assert stage.plan(_costmap(handoff), handoff).planner == "sp"
    # A planned command carries no bearing, nor its key on the wire: decoders older than
    # the field accept it.
    planned = stage.plan(_costmap(waypoint(0, path=path)), waypoint(0, path=path))
    assert planned.plan_bearing is None
    assert "plan_bearing" not in msgpack.unpackb(encode(planned))
    old_payload = msgpack.packb({k: v for k, v in planned.model_dump().items()}, use_bin_type=True)
    assert decode(old_payload, VelocityCommand).plan_bearing is None


def _costmap(wp: Waypoint):
    from common.messages import Costmap

    return Costmap(
        **wp.derived_header(),
        resolution=0.05,
        origin_x=-4.0,
        origin_y=-4.0,
        data=np.zeros((160, 160), np.uint8),
        robot_x=0.0,
        robot_y=0.0,
        robot_yaw=0.0,
        robot_v=0.0,
        robot_w=0.0,
    )


# --- in the closed loop ---------------------------------------------------------------------


def facing_a_wall() -> Scenario:
    """A 6 x 4 m room; the robot parked 3 cm from a wall it faces, its goal behind it: it
    cannot turn on the spot without its corners sweeping into the wall."""
    grid = empty_grid(6.0, 4.0, 0.05)
    border_walls(grid, 0.15)
    fill_box(grid, 4.0, 2.0, 0.2, 2.0)  # the wall: x 3.9 .. 4.1
    return Scenario(
        "facing_a_wall",
        grid,
        lambda: World(grid.copy()),
        start=(3.66, 2.0, 0.0),  # front at 3.87
        goal=(1.5, 2.0, math.pi),
        description="parked facing a wall, the goal behind",
    )


@pytest.mark.parametrize("planner", ["sp", "dwa"])
def test_a_robot_parked_facing_a_wall_is_stuck_recovers_and_reaches_its_goal_behind(planner):
    scenario = facing_a_wall()

    def run(recoveries):
        loop = ClosedLoop(
            scenario,
            make_planner(planner),
            pose_jitter=0.0,
            max_time=40.0,
            shield=SafetyShield(),
            recoveries=recoveries,
        )
        return loop.run()

    without = run(None)
    assert without.aborted == "timeout" and not without.reached  # it stands there for good
    result = run(GoalParams())
    assert result.reached and result.aborted is None and not result.collisions
    params = GoalParams()
    order = params.recoveries_for(planner)
    assert result.recoveries == order[: len(result.recoveries)] and "back_off" in result.recoveries
    # Stuck declared within the progress timeout (the shield's refusals counted at once), and
    # each recovery before the back-off judged within its own time and retry window.
    before = order[: order.index("back_off")]
    bound = params.progress.progress_timeout_s + sum(
        params.recovery.duration(n) + params.progress.retry_timeout_s for n in before
    )
    moved_back = next(k for k in result.ticks if k.v_cmd < 0.0)
    assert moved_back.t <= bound + TICK + 1e-6
    assert min(k.x for k in result.ticks) < scenario.start[0] - 0.2  # it backed off


def test_a_goal_inside_an_obstacle_of_the_map_ends_the_run_at_once():
    grid = empty_grid(6.0, 4.0, 0.05)
    border_walls(grid, 0.15)
    fill_box(grid, 4.0, 2.0, 1.6, 1.6)  # a block: its centre is 0.8 m from any free floor
    scenario = Scenario(
        "goal_in_a_block", grid, lambda: World(grid.copy()), (1.0, 2.0, 0.0), (4.0, 2.0, 0.0), ""
    )
    result = ClosedLoop(
        scenario, make_planner("sp"), shield=SafetyShield(), recoveries=GoalParams()
    ).run()
    assert result.aborted == "goal_aborted" and result.goal_reason == "goal in an obstacle"
    assert result.time == 0.0


def through_a_gap(gap_m: float, pedestrians: list | None = None) -> Scenario:
    """A 6 x 4 m room split by a wall at x = 3 with one gap of `gap_m` at y = 2 (none at 0);
    the robot at x = 1, its goal at x = 5 beyond the wall."""
    grid = empty_grid(6.0, 4.0, 0.05)
    border_walls(grid, 0.15)
    wall = 4.0 - gap_m
    if wall > 0:
        fill_box(grid, 3.0, (4.0 - gap_m) / 4 + 2.0 + gap_m / 2, 0.2, wall / 2)  # above the gap
        fill_box(grid, 3.0, (4.0 - gap_m) / 4, 0.2, wall / 2)  # below it
    return Scenario(
        f"gap_{gap_m}",
        grid,
        lambda: World(grid.copy(), [MovingObstacle(**p) for p in pedestrians or []]),
        start=(1.0, 2.0, 0.0),
        goal=(5.0, 2.0, 0.0),
        description="a wall with one gap between robot and goal",
    )


def test_a_pedestrian_standing_in_the_only_gap_at_the_first_tick_delays_the_goal_not_ends_it():
    # A pedestrian stands in the gap for 1.5 s, then walks out of the way beyond the wall.
    standing = {"x": 3.0, "y": 2.0, "radius": 0.3, "waypoints": [(3.8, 3.4)], "start_delay": 1.5}
    scenario = through_a_gap(0.9, [standing])

    def run(params):
        loop = ClosedLoop(
            scenario, make_planner("sp"), pose_jitter=0.0, max_time=40.0, recoveries=params
        )
        return loop.run()

    at_once = run(GoalParams(no_plan_retries=0))  # as before the retries: no plan at its tick
    assert at_once.aborted == "goal_aborted" and at_once.goal_reason == "no plan"
    assert at_once.time == 0.0
    result = run(GoalParams())
    assert result.reached and result.aborted is None and not result.collisions
    assert result.recoveries == []


def test_a_map_with_no_path_to_the_goal_aborts_no_plan_within_the_bound():
    params = GoalParams()
    result = ClosedLoop(
        through_a_gap(0.0), make_planner("sp"), pose_jitter=0.0, recoveries=params
    ).run()
    assert result.aborted == "goal_aborted" and result.goal_reason == "no plan"
    bound = params.no_plan_bound_s()
    assert bound - 1e-9 <= result.time < bound + TICK - 1e-9
    assert math.dist((result.ticks[-1].x, result.ticks[-1].y), (1.0, 2.0)) < 0.05  # it held
