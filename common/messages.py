"""Pydantic models of every message on the wire.

SI units, angles in radians, frames as in ROS REP 103/105. Floats that carry a
quantity must be finite; only LiDAR ranges may hold NaN/inf, as in ROS.
Models are built leniently from Python (numpy scalars are fine) and validated
strictly when decoded from the wire (see `common.codec`).
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal, get_args

import numpy as np
from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    PlainSerializer,
    PlainValidator,
    ValidationInfo,
    WithJsonSchema,
    field_validator,
    model_serializer,
)

from common.keys import ROBOT_ID_PATTERN

MAX_TRACE_ENTRIES = 16
MAX_SCAN_BEAMS = 8192
MAX_COSTMAP_CELLS_PER_SIDE = 2048
MAX_PATH_POINTS = 65536
MAX_WAYPOINTS = 8

StatusState = Literal[
    "idle",
    "driving",
    "stopped_timeout",
    "stopped_stale",
    "stopped_session",
    "goal_reached",
    "shield_slow",
    "shield_stop",
    "edge_full",
]
STATUS_STATES: tuple[str, ...] = get_args(StatusState)

# How a goal ends: "active" until the edge decides it was reached, aborted or cancelled.
GoalOutcome = Literal["active", "reached", "aborted", "cancelled"]
GOAL_OUTCOMES: tuple[str, ...] = get_args(GoalOutcome)
# The recovery behaviours (the order the edge tries them in is its own setting,
# services.goal_outcome.RecoveryParams). The robot-side ones are motions the robot agent
# runs itself, shield-checked (robot_agent.recovery); the other two happen at the edge (the
# costmap's obstacle layer cleared and a new plan; the SP planner instead of SAC for a short
# stretch).
RECOVERY_BEHAVIOURS: tuple[str, ...] = (
    "back_off",
    "turn_to_free",
    "turn_to_path",
    "wait",
    "clear_and_replan",
    "sp_handoff",
)
# The robot-side ones: while the edge runs one, each tick's command is a zero command whose
# `planner` is RECOVERY_PLANNER_PREFIX + name, with the plan's direction (plan_bearing), and
# the robot drives the motion instead.
ROBOT_RECOVERIES: tuple[str, ...] = ("back_off", "turn_to_free", "turn_to_path", "wait")
RECOVERY_PLANNER_PREFIX = "recovery:"
# The shield's verdict on the commands a robot applied during one tick.
ShieldVerdict = Literal["clear", "shield_slow", "shield_stop"]
MAX_REASON_CHARS = 256


def ndarray_type(
    dtype: type | str, shape: tuple[int | None, ...], max_len: int, *, finite: bool = False
) -> Any:
    """Annotated numpy array field of one dtype and shape.

    `shape` gives each dimension: an int is exact, None is free up to `max_len`.
    `finite` rejects NaN/inf elements (coordinates; not LiDAR ranges).
    The model stores a read-only view, so a frozen message cannot be edited
    through its arrays (the caller's own array stays writeable).
    """
    expected = np.dtype(dtype)

    def validate(value: Any) -> np.ndarray:
        if isinstance(value, np.ndarray):
            if value.dtype != expected:
                raise ValueError(
                    f"expected dtype {expected.name}, got {value.dtype.name}; "
                    f"convert with .astype(np.{expected.name})"
                )
            array = value
        elif isinstance(value, (list, tuple)):
            try:
                array = np.asarray(value, dtype=expected)
            except (ValueError, TypeError, OverflowError) as err:
                raise ValueError(f"not convertible to a {expected.name} array: {err}") from None
        else:
            raise ValueError(f"expected a numpy array or a list, got {type(value).__name__}")
        if array.ndim != len(shape):
            raise ValueError(f"expected {len(shape)} dimension(s), got shape {array.shape}")
        for axis, (size, wanted) in enumerate(zip(array.shape, shape, strict=True)):
            if wanted is not None and size != wanted:
                raise ValueError(f"axis {axis} must have size {wanted}, got shape {array.shape}")
            if wanted is None and size > max_len:
                raise ValueError(f"axis {axis} has {size} entries, more than {max_len}")
        if finite and not np.isfinite(array).all():
            raise ValueError("elements must be finite, got NaN or inf")
        view = array.view()
        view.flags.writeable = False
        return view

    return Annotated[
        np.ndarray,
        PlainValidator(validate),
        PlainSerializer(lambda array: array.tolist(), when_used="json"),
        WithJsonSchema({"type": "array", "description": f"{expected.name} array, shape {shape}"}),
    ]


def _wrap_to_pi(angle: float) -> float:
    """Wrap to (-pi, pi]; exact identity for angles already in range."""
    wrapped = math.remainder(angle, 2.0 * math.pi)
    return math.pi if wrapped <= -math.pi else wrapped


RobotId = Annotated[str, Field(pattern=ROBOT_ID_PATTERN)]
Seq = Annotated[int, Field(ge=0, lt=2**63)]  # fits a msgpack int64
Yaw = Annotated[float, AfterValidator(_wrap_to_pi)]
Positive = Annotated[float, Field(gt=0.0)]
NonNegative = Annotated[float, Field(ge=0.0)]
Name = Annotated[str, Field(min_length=1, max_length=64)]
ScanRanges = ndarray_type(np.float32, (None,), MAX_SCAN_BEAMS)
CostGrid = ndarray_type(np.uint8, (None, None), MAX_COSTMAP_CELLS_PER_SIDE)
PathPoints = ndarray_type(np.float32, (None, 2), MAX_PATH_POINTS, finite=True)
WaypointPoints = ndarray_type(np.float32, (None, 2), MAX_WAYPOINTS, finite=True)


class WireModel(BaseModel):
    """Base of every message: immutable, no unknown fields, no NaN/inf in numbers."""

    model_config = ConfigDict(
        frozen=True, extra="forbid", allow_inf_nan=False, arbitrary_types_allowed=True
    )

    def __eq__(self, other: object) -> bool:
        # pydantic's default compares field dicts with ==, which is ambiguous for arrays.
        if type(other) is not type(self):
            return NotImplemented
        return all(
            _field_equal(getattr(self, name), getattr(other, name))
            for name in type(self).model_fields
        )


def _field_equal(a: Any, b: Any) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        if not (isinstance(a, np.ndarray) and isinstance(b, np.ndarray)):
            return False
        if a.dtype != b.dtype or a.shape != b.shape:
            return False
        return bool(np.array_equal(a, b, equal_nan=a.dtype.kind == "f"))
    return a == b


class TraceEntry(WireModel):
    """One stage's pass over a message, on that stage's own clock (seconds)."""

    stage: Name
    t_in: float
    t_out: float


class Stamped(WireModel):
    """A message from or about one robot, stamped on the robot's own clock."""

    robot_id: RobotId
    stamp: float = Field(description="robot clock, seconds")


class Sequenced(Stamped):
    """A stamped message in a per-robot sequence (one per control tick)."""

    seq: Seq

    def derived_header(self, *stages: TraceEntry) -> dict[str, Any]:
        """Header fields for a message derived from this one, with `stages` appended to the trace.

        Echoing robot_id, seq and stamp lets the robot measure a command's age on its own clock.
        """
        trace = [*getattr(self, "trace", ()), *stages]
        return {"robot_id": self.robot_id, "seq": self.seq, "stamp": self.stamp, "trace": trace}


class Header(Sequenced):
    """Fields carried by every derived message (flat on the wire)."""

    trace: list[TraceEntry] = Field(default_factory=list, max_length=MAX_TRACE_ENTRIES)


class LaserScan(Sequenced):
    """A planar LiDAR scan, ROS sensor_msgs/LaserScan semantics."""

    frame_id: Name = "base_laser"
    angle_min: float
    angle_max: float
    angle_increment: Positive
    range_min: NonNegative
    range_max: Positive
    sensor_x: float = 0.0
    sensor_y: float = 0.0
    sensor_yaw: Yaw = 0.0
    # NaN / inf allowed: ROS uses them for "no return" and "out of range".
    ranges: ScanRanges

    @field_validator("range_max")
    @classmethod
    def _range_max_above_min(cls, range_max: float, info: ValidationInfo) -> float:
        range_min = info.data.get("range_min")
        if range_min is not None and range_max <= range_min:
            raise ValueError(f"range_max {range_max} must exceed range_min {range_min}")
        return range_max

    @field_validator("ranges")
    @classmethod
    def _beam_count_matches_angles(cls, ranges: np.ndarray, info: ValidationInfo) -> np.ndarray:
        angles = [info.data.get(k) for k in ("angle_min", "angle_max", "angle_increment")]
        if any(a is None for a in angles):
            return ranges  # an angle field already failed; that error is reported
        angle_min, angle_max, increment = angles
        expected = round((angle_max - angle_min) / increment) + 1
        if abs(len(ranges) - expected) > 1:
            raise ValueError(
                f"{len(ranges)} beams, but the angles give {expected} "
                f"(round((angle_max - angle_min) / angle_increment) + 1)"
            )
        return ranges


class Odometry(Sequenced):
    """Robot pose in the odom frame and body velocities."""

    frame_id: Name = "odom"
    x: float
    y: float
    yaw: Yaw
    v: float = Field(description="linear velocity, m/s")
    w: float = Field(description="angular velocity, rad/s")
    shield: ShieldVerdict = Field(
        default="clear",
        description="the robot's shield on the commands applied since the previous tick: "
        "the worst of its verdicts (the edge counts a refused command as no progress)",
    )
    round_trip_s: NonNegative | None = Field(
        default=None,
        description="the robot's recent round trip (median age of its latest commands on "
        "arrival), s; an edge with latency compensation plans from the pose this far ahead",
    )


class Goal(Stamped):
    """A navigation goal; goal_id increments for each new goal."""

    frame_id: Name = "map"
    x: float
    y: float
    yaw: Yaw = 0.0
    goal_id: Seq


class GoalCancel(Stamped):
    """Cancel the goal `goal_id`: the robot stops and the goal ends as cancelled."""

    goal_id: Seq


class GoalResult(Stamped):
    """The edge's verdict on a robot's goal, sent on each change (a recovery starts or ends,
    the goal ends) and again now and then while the goal lasts; `stamp` echoes the scan of
    the tick it was decided at (robot clock), so the robot can judge its age."""

    goal_id: Seq
    outcome: GoalOutcome
    reason: str = Field(
        default="", max_length=MAX_REASON_CHARS, description="why aborted or cancelled"
    )
    recoveries: int = Field(default=0, ge=0, description="recoveries run for this goal")
    recovery: Name | None = Field(default=None, description="the recovery running now")


class Costmap(Header):
    """A costmap_2d grid: row index = y, column = x, like ROS OccupancyGrid.

    Values: 0 free .. 252 inflated, 253 inscribed, 254 lethal, 255 unknown.
    """

    resolution: Positive = Field(description="metres per cell")
    origin_x: float = Field(description="world x of the lower-left corner of cell [0, 0]")
    origin_y: float = Field(description="world y of the lower-left corner of cell [0, 0]")
    data: CostGrid
    robot_x: float
    robot_y: float
    robot_yaw: Yaw
    robot_v: float
    robot_w: float


class Waypoint(Header):
    """The waypoint the local planner should head for, with the plan it came from (map frame)."""

    x: float
    y: float
    path: PathPoints = Field(description="global path, (N, 2), may be empty")
    waypoints: WaypointPoints = Field(description=f"up to {MAX_WAYPOINTS} waypoints, (K, 2)")
    goal_x: float
    goal_y: float
    goal_id: Seq
    goal_reached: bool
    plan_ok: bool
    planning: bool = Field(
        default=False,
        description="the goal's first plan is being made (plan_ok false until it comes, about "
        "a tick): the local planner answers with a zero command, `stop:planning`",
    )
    recovery: Name | None = Field(
        default=None,
        description="the recovery running for this robot: the local planner answers a "
        "robot-side one with its zero command, and plans `sp_handoff` with the SP planner",
    )
    goal_outcome: GoalOutcome = Field(
        default="active", description="the edge's verdict on the goal: an ended one is not planned"
    )


class VelocityCommand(Header):
    """Body velocity command answering one scan."""

    v: float = Field(description="linear velocity, m/s")
    w: float = Field(description="angular velocity, rad/s")
    planner: Name
    lost_sight: bool = False
    plan_bearing: Yaw | None = Field(
        default=None,
        description="on a robot-side recovery's command: the direction the global plan leads "
        "on, rad from the robot's heading at the scan answered (turn_to_path turns that way); "
        "None: no plan, or not a recovery",
    )

    @model_serializer(mode="wrap")
    def _without_absent_bearing(self, handler):
        """No `plan_bearing` key when there is none: every other command is encoded as before
        the field, so a robot whose decoder predates it still accepts them."""
        data = handler(self)
        if data.get("plan_bearing") is None:
            data.pop("plan_bearing", None)
        return data


class Refusal(Sequenced):
    """The edge will not plan for this robot now (it echoes the tick it refused): past its
    capacity, the robots admitted first keep being served fresh. The robot stops and keeps
    sending scans; it is served again once a slot is free."""

    reason: Literal["edge_full"] = "edge_full"
    retry_after_s: Positive = Field(description="seconds before asking again is worthwhile")


class Status(Stamped):
    """What the robot agent is doing, published for operators and tests."""

    state: StatusState
    command_age: NonNegative | None = Field(default=None, description="seconds")
    distance_to_goal: NonNegative | None = Field(default=None, description="metres")
    detail: str = Field(default="", max_length=1024)
    goal_id: Seq | None = Field(default=None, description="the robot's current goal")
    goal_outcome: GoalOutcome | None = Field(
        default=None, description="the edge's verdict on it (None: none heard yet)"
    )
    goal_reason: str = Field(
        default="", max_length=MAX_REASON_CHARS, description="why aborted or cancelled"
    )
    recoveries: int = Field(default=0, ge=0, description="recoveries run for the current goal")
    recovery: Name | None = Field(default=None, description="the recovery running now")
    round_trip: NonNegative | None = Field(
        default=None, description="seconds from scan to command, of the latest command"
    )
    round_trip_p99: NonNegative | None = Field(
        default=None, description="seconds, 99th percentile over the latest 100 commands"
    )
    shield_interventions: int = Field(
        default=0, ge=0, description="times the shield began to slow or stop the robot"
    )
    watchdog_stops: int = Field(default=0, ge=0, description="times the watchdog stopped the robot")
