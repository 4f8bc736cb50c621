"""Costmap and inference stages (no network): headers, traces, batching, stops, errors."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from common.costmap import LETHAL, CostmapGrid
from common.messages import Costmap, Goal, LaserScan, Odometry, TraceEntry, Waypoint
from services.costmap.stage import CostmapStage
from services.inference.planners.base import LocalPlanner, PlannerInput, PlannerOutput
from services.inference.planners.dwa import DWAPlanner
from services.inference.planners.shortest_path import ShortestPathPlanner
from services.inference.registry import make_planner
from services.inference.stage import (
    STOP_GOAL_REACHED,
    STOP_NO_PLAN,
    InferenceStage,
    planner_input,
)
from services.waypoint.stage import WaypointStage

BEAMS = 360
INCREMENT = 2 * math.pi / BEAMS


def _scan(robot_id: str = "r1", seq: int = 3, ranges: np.ndarray | None = None) -> LaserScan:
    if ranges is None:
        ranges = np.full(BEAMS, np.inf, np.float32)
    return LaserScan(
        robot_id=robot_id,
        seq=seq,
        stamp=1000.0 + seq,
        angle_min=-math.pi,
        angle_max=math.pi - INCREMENT,
        angle_increment=INCREMENT,
        range_min=0.1,
        range_max=10.0,
        ranges=ranges,
    )


def _wall_ahead(distance: float) -> np.ndarray:
    """No returns except the beams within 5 degrees of straight ahead, at `distance`."""
    ranges = np.full(BEAMS, np.inf, np.float32)
    ranges[BEAMS // 2 - 5 : BEAMS // 2 + 6] = distance  # beam BEAMS // 2 looks along +x
    return ranges


def _odom(robot_id: str = "r1", seq: int = 3, x: float = 1.0, y: float = 2.0) -> Odometry:
    return Odometry(robot_id=robot_id, seq=seq, stamp=999.5 + seq, x=x, y=y, yaw=0.0, v=0.3, w=-0.1)


def _cost(msg: Costmap, x: float, y: float) -> int:
    grid = CostmapGrid(msg.data, msg.resolution, msg.origin_x, msg.origin_y)
    return int(grid.cost_at(x, y))


# --- costmap stage ---


def test_costmap_echoes_the_scan_header_and_appends_its_trace_entry():
    clock = itertools.count(10.0)
    stage = CostmapStage(clock=lambda: next(clock))
    msg = stage.update(_scan(seq=7), _odom(seq=7))
    assert (msg.robot_id, msg.seq, msg.stamp) == ("r1", 7, 1007.0)
    assert msg.trace == [TraceEntry(stage="costmap", t_in=10.0, t_out=11.0)]
    assert (msg.robot_x, msg.robot_y, msg.robot_yaw, msg.robot_v, msg.robot_w) == (
        1.0,
        2.0,
        0.0,
        0.3,
        -0.1,
    )
    assert msg.data.dtype == np.uint8 and msg.data.shape == stage.params.shape
    assert msg.resolution == stage.params.resolution
    # The 8 m window is centred on the robot.
    assert msg.origin_x == pytest.approx(1.0 - 4.0) and msg.origin_y == pytest.approx(2.0 - 4.0)


def test_costmap_marks_what_the_scan_hits_in_the_map_frame():
    msg = CostmapStage().update(_scan(ranges=_wall_ahead(2.0)), _odom(x=1.0, y=2.0))
    assert _cost(msg, 3.0 + 0.02, 2.0) == LETHAL
    assert _cost(msg, 1.0, 2.0) == 0  # the robot's own cell is free
    assert _cost(msg, 1.0, 4.0) == 0  # nothing was seen to the side


def test_each_robot_has_its_own_costmap_until_forgotten():
    stage = CostmapStage()
    blind = np.full(BEAMS, np.nan, np.float32)  # NaN: no information, neither marks nor clears
    stage.update(_scan("r1", ranges=_wall_ahead(2.0)), _odom("r1"))
    other = stage.update(_scan("r2", ranges=blind), _odom("r2"))
    assert (other.data != LETHAL).all()
    remembered = stage.update(_scan("r1", seq=4, ranges=blind), _odom("r1", seq=4))
    assert _cost(remembered, 3.02, 2.0) == LETHAL
    assert stage.robots == ["r1", "r2"]
    stage.forget("r1")
    fresh = stage.update(_scan("r1", seq=5, ranges=blind), _odom("r1", seq=5))
    assert (fresh.data != LETHAL).all()


def test_costmap_refuses_odometry_of_another_robot():
    with pytest.raises(ValueError, match="scan of 'r1' with odometry of 'r2'"):
        CostmapStage().update(_scan("r1"), _odom("r2"))


# --- inference stage ---


class RecordingPlanner(LocalPlanner):
    """A real planner that drives at a fixed speed and records each plan_batch call."""

    def __init__(self, name: str, v: float):
        self.name = name
        self.v = v
        self.batches: list[list[PlannerInput]] = []

    def plan(self, inp: PlannerInput) -> PlannerOutput:
        return PlannerOutput(self.v, 0.5 * self.v, lost_sight=inp.x > 100.0)

    def plan_batch(self, inputs: list[PlannerInput]) -> list[PlannerOutput]:
        self.batches.append(list(inputs))
        return super().plan_batch(inputs)


def _costmap_msg(robot_id: str, seq: int = 1, x: float = 0.0) -> Costmap:
    return Costmap(
        robot_id=robot_id,
        seq=seq,
        stamp=50.0 + seq,
        trace=[TraceEntry(stage="costmap", t_in=1.0, t_out=1.1)],
        resolution=0.05,
        origin_x=x - 4.0,
        origin_y=-4.0,
        data=np.zeros((160, 160), np.uint8),
        robot_x=x,
        robot_y=0.0,
        robot_yaw=0.25,
        robot_v=0.2,
        robot_w=0.1,
    )


def _waypoint_msg(
    costmap: Costmap, *, goal_reached: bool = False, plan_ok: bool = True
) -> Waypoint:
    return Waypoint(
        **costmap.derived_header(TraceEntry(stage="waypoint", t_in=1.2, t_out=1.3)),
        x=costmap.robot_x + 2.0,
        y=0.5,
        path=np.array([[0.0, 0.0], [1.0, 0.2], [2.0, 0.5]], np.float32),
        waypoints=np.array([[2.0, 0.5]], np.float32),
        goal_x=5.0,
        goal_y=1.0,
        goal_id=1,
        goal_reached=goal_reached,
        plan_ok=plan_ok,
    )


def _pair(robot_id: str, seq: int = 1, x: float = 0.0, **flags: bool):
    costmap = _costmap_msg(robot_id, seq, x)
    return costmap, _waypoint_msg(costmap, **flags)


def _stage(*planners: RecordingPlanner) -> InferenceStage:
    return InferenceStage({p.name: p for p in planners}, default=planners[0].name)


def test_batch_groups_robots_by_planner_and_calls_each_plan_batch_once():
    fast, slow = RecordingPlanner("fast", 0.4), RecordingPlanner("slow", 0.1)
    stage = _stage(fast, slow)
    stage.set_planner("r2", "slow")
    pairs = [_pair("r1", 4), _pair("r2", 5), _pair("r3", 6, x=200.0)]
    commands = stage.plan_batch(pairs)
    assert [len(batch) for batch in fast.batches] == [2]
    assert [len(batch) for batch in slow.batches] == [1]
    assert [i.x for i in fast.batches[0]] == [0.0, 200.0]  # r1 and r3, in order
    assert [(c.robot_id, c.seq, c.stamp) for c in commands] == [
        ("r1", 4, 54.0),
        ("r2", 5, 55.0),
        ("r3", 6, 56.0),
    ]
    assert [(c.planner, c.v, c.w) for c in commands] == [
        ("fast", 0.4, 0.2),
        ("slow", 0.1, 0.05),
        ("fast", 0.4, 0.2),
    ]
    assert [c.lost_sight for c in commands] == [False, False, True]
    assert [e.stage for e in commands[0].trace] == ["costmap", "waypoint", "inference"]
    assert commands[0].trace[-1].t_in <= commands[0].trace[-1].t_out


def test_goal_reached_or_no_plan_gives_a_zero_command_without_planning():
    planner = RecordingPlanner("fast", 0.4)
    stage = _stage(planner)
    reached, no_plan = stage.plan_batch(
        [_pair("r1", goal_reached=True), _pair("r2", plan_ok=False)]
    )
    assert (reached.v, reached.w, reached.planner) == (0.0, 0.0, STOP_GOAL_REACHED)
    assert (no_plan.v, no_plan.w, no_plan.planner) == (0.0, 0.0, STOP_NO_PLAN)
    assert planner.batches == []
    assert stage.plan(*_pair("r3")).v == 0.4  # the next robot is planned as usual


def test_unknown_planner_names_are_a_clear_error():
    stage = _stage(RecordingPlanner("fast", 0.4))
    with pytest.raises(ValueError, match=r"unknown planner 'dwa': this service has \['fast'\]"):
        stage.set_planner("r1", "dwa")
    assert stage.planner_of("r1") == "fast"
    with pytest.raises(ValueError, match="default planner 'sac' is not one of"):
        InferenceStage({"fast": RecordingPlanner("fast", 0.4)}, default="sac")


def test_a_forgotten_robot_goes_back_to_the_default_planner():
    stage = _stage(RecordingPlanner("fast", 0.4), RecordingPlanner("slow", 0.1))
    stage.set_planner("r1", "slow")
    assert stage.plan(*_pair("r1")).planner == "slow"
    stage.forget("r1")
    assert stage.plan(*_pair("r1")).planner == "fast"


def test_planner_input_is_read_from_the_two_messages():
    costmap, waypoint = _pair("r1", x=1.5)
    inp = planner_input(costmap, waypoint)
    assert (inp.x, inp.y, inp.yaw, inp.v, inp.w) == (1.5, 0.0, 0.25, 0.2, 0.1)
    assert inp.waypoint == (3.5, 0.5) and inp.goal == (5.0, 1.0)
    assert inp.costmap.data.shape == (160, 160) and inp.costmap.origin_x == -2.5
    assert inp.path.shape == (3, 2)
    with pytest.raises(ValueError, match="costmap r1#1 paired with waypoint r1#2"):
        planner_input(costmap, _waypoint_msg(_costmap_msg("r1", seq=2)))


# --- registry ---


def test_registry_builds_the_baseline_planners_by_name():
    assert isinstance(make_planner("sp"), ShortestPathPlanner) and make_planner("sp").name == "sp"
    assert isinstance(make_planner("dwa"), DWAPlanner) and make_planner("dwa").name == "dwa"
    with pytest.raises(ValueError, match="unknown planner 'teb'"):
        make_planner("teb")


def test_a_missing_policy_names_the_path_and_how_to_train_one(tmp_path):
    missing = tmp_path / "nope.pt"
    with pytest.raises(FileNotFoundError, match="sacplanner train") as err:
        make_planner("sac", policy_path=missing)
    assert str(missing) in str(err.value)


def test_sac_plans_every_robot_of_a_batch_in_one_forward_pass(tmp_path):
    import torch

    from common.polar import StateParams
    from services.inference.policy import NetworkConfig, PolicyNetwork, policy_blob

    torch.manual_seed(0)
    path = tmp_path / "policy.pt"
    net = NetworkConfig()
    meta = net.policy_meta(StateParams(), frame_stack=1, frame_gap=1, dt=0.2)
    torch.save(policy_blob(PolicyNetwork(net), meta, training={}), path)
    planner = make_planner("sac", policy_path=path)
    # Each call of the policy is one forward pass (its served graph, on the CPU).
    batch_sizes: list[int] = []
    act = planner.policy.act
    planner.policy.act = lambda states: (batch_sizes.append(len(states)), act(states))[1]
    commands = InferenceStage({"sac": planner}, "sac").plan_batch(
        [_pair("r1"), _pair("r2", x=1.0), _pair("r3", x=2.0)]
    )
    assert batch_sizes == [3]
    assert [c.robot_id for c in commands] == ["r1", "r2", "r3"]
    assert all(c.planner == "sac" for c in commands)
    assert all(-0.3 <= c.v <= 0.5 and -1.2 <= c.w <= 1.2 for c in commands)  # the action scale


def test_sac_on_stacked_states_sees_each_robots_own_previous_state(tmp_path):
    import torch

    from common.polar import StateParams
    from services.inference.policy import NetworkConfig, PolicyNetwork, policy_blob

    torch.manual_seed(0)
    path = tmp_path / "policy.pt"
    net = NetworkConfig(obs_shape=(4, 32, 32))
    meta = net.policy_meta(StateParams(), frame_stack=2, frame_gap=1, dt=0.2)
    torch.save(policy_blob(PolicyNetwork(net), meta, training={}), path)
    planner = make_planner("sac", policy_path=path)
    stage = InferenceStage({"sac": planner}, "sac")

    def tick(robot_id: str, seq: int, stamp: float, col: int):
        data = np.zeros((160, 160), np.uint8)
        data[80:90, col : col + 10] = LETHAL  # an obstacle ahead, nearer at a larger col
        costmap = _costmap_msg(robot_id, seq).model_copy(update={"stamp": stamp, "data": data})
        pair = (costmap, _waypoint_msg(costmap))
        return pair, planner.state(planner_input(*pair)).image

    (p1, s1), (p2, s2), (q1, t1) = (
        tick("r1", 1, 9.0, 110),
        tick("r1", 2, 9.2, 100),
        tick("r2", 1, 9.2, 120),
    )
    assert not np.array_equal(s1, s2)
    stage.plan(*p1)
    second, other = stage.plan_batch([p2, q1])
    expected = planner.policy.act(np.stack([np.concatenate([s1, s2]), np.concatenate([t1, t1])]))
    assert (second.v, second.w) == pytest.approx(tuple(expected[0]), abs=1e-5)
    assert (other.v, other.w) == pytest.approx(tuple(expected[1]), abs=1e-5)
    stage.forget("r1")  # gone and back: its old state is not stacked again
    again = stage.plan(*tick("r1", 3, 9.4, 100)[0])
    alone = planner.policy.act(np.concatenate([s2, s2]))
    assert (again.v, again.w) == pytest.approx(tuple(alone), abs=1e-5)


def test_a_policy_whose_input_is_not_the_stacked_state_is_refused(tmp_path):
    from dataclasses import asdict

    import torch

    from services.inference.policy import NetworkConfig, PolicyNetwork

    # A file of the form that stored the input shape beside the stacking (the shipped one's).
    path = tmp_path / "policy.pt"
    net = NetworkConfig(obs_shape=(4, 32, 32))
    blob = {"policy": PolicyNetwork(net).state_dict(), "network_config": asdict(net)}
    torch.save(blob | {"meta": {"frame_stack": 3}}, path)
    with pytest.raises(ValueError, match=r"obs_shape \(4, 32, 32\) is not .*: 3 x \(2, 32, 32\)"):
        make_planner("sac", policy_path=path)


# --- the stages composed in-process, as the simulator does ---


def test_stages_composed_in_process_drive_towards_the_goal():
    costmaps, waypoints = CostmapStage(), WaypointStage()
    inference = InferenceStage({"sp": ShortestPathPlanner()}, default="sp")
    goal = Goal(robot_id="r1", stamp=0.0, x=3.0, y=0.0, goal_id=1)
    costmap = costmaps.update(_scan(seq=1), _odom(seq=1, x=0.0, y=0.0))
    waypoint = waypoints.update(costmap, goal)
    command = inference.plan(costmap, waypoint)
    assert waypoint.plan_ok and not waypoint.goal_reached
    assert command.planner == "sp" and command.v > 0.1 and abs(command.w) < 0.5
    assert [e.stage for e in command.trace] == ["costmap", "waypoint", "inference"]
