"""Message models and the msgpack codec: round trips and every malformed payload."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from pydantic import ValidationError

from common.codec import MAX_CONTAINERS, MAX_PAYLOAD_BYTES, MessageError, decode, encode
from common.messages import (
    MAX_TRACE_ENTRIES,
    MAX_WAYPOINTS,
    STATUS_STATES,
    Costmap,
    Goal,
    LaserScan,
    Odometry,
    Status,
    TraceEntry,
    VelocityCommand,
    Waypoint,
)

FAST = settings(max_examples=30, deadline=None)


# --- builders for valid messages ---


def _scan(ranges) -> LaserScan:
    return LaserScan(
        robot_id="r1",
        seq=7,
        stamp=12.5,
        angle_min=-0.3,
        angle_max=0.3,
        angle_increment=0.2,
        range_min=0.1,
        range_max=10.0,
        ranges=ranges,
    )


def _odom_fields(**changes) -> dict:
    fields = {
        "robot_id": "r1",
        "seq": 3,
        "stamp": 1.0,
        "x": 1.0,
        "y": 2.0,
        "yaw": 0.5,
        "v": 0.2,
        "w": -0.1,
    }
    return {**fields, **changes}


def _costmap_fields(**changes) -> dict:
    fields = {
        "robot_id": "r1",
        "seq": 0,
        "stamp": 0.0,
        "resolution": 0.05,
        "origin_x": -1.0,
        "origin_y": -1.0,
        "data": np.zeros((4, 4), dtype=np.uint8),
        "robot_x": 0.0,
        "robot_y": 0.0,
        "robot_yaw": 0.0,
        "robot_v": 0.0,
        "robot_w": 0.0,
    }
    return {**fields, **changes}


def _waypoint_fields(**changes) -> dict:
    fields = {
        "robot_id": "r1",
        "seq": 0,
        "stamp": 0.0,
        "x": 1.0,
        "y": 1.0,
        "path": np.zeros((0, 2), dtype=np.float32),
        "waypoints": np.zeros((1, 2), dtype=np.float32),
        "goal_x": 2.0,
        "goal_y": 2.0,
        "goal_id": 1,
        "goal_reached": False,
        "plan_ok": True,
    }
    return {**fields, **changes}


def _command() -> VelocityCommand:
    return VelocityCommand(robot_id="r1", seq=1, stamp=1.0, v=0.3, w=0.1, planner="sac")


# --- strategies ---

finite = st.floats(allow_nan=False, allow_infinity=False)
non_negative = st.floats(min_value=0.0, max_value=1e9)
positive = st.floats(min_value=1e-6, max_value=1e9)
robot_ids = st.from_regex(r"[A-Za-z0-9_-]{1,64}", fullmatch=True)
seqs = st.integers(min_value=0, max_value=2**63 - 1)
names = st.text(min_size=1, max_size=64)
finite_f32 = st.floats(allow_nan=False, allow_infinity=False, width=32)
traces = st.lists(
    st.builds(TraceEntry, stage=names, t_in=finite, t_out=finite), max_size=MAX_TRACE_ENTRIES
)


def points(max_rows: int):
    return hnp.arrays(
        np.float32, st.tuples(st.integers(0, max_rows), st.just(2)), elements=finite_f32
    )


def headers():
    return st.fixed_dictionaries(
        {"robot_id": robot_ids, "seq": seqs, "stamp": finite, "trace": traces}
    )


@st.composite
def laser_scans(draw) -> LaserScan:
    beams = draw(st.integers(1, 720))
    increment = draw(st.floats(min_value=1e-3, max_value=0.1))
    angle_min = draw(st.floats(min_value=-math.pi, max_value=math.pi))
    range_min = draw(st.floats(min_value=0.0, max_value=1.0))
    return LaserScan(
        robot_id=draw(robot_ids),
        seq=draw(seqs),
        stamp=draw(finite),
        angle_min=angle_min,
        angle_max=angle_min + (beams - 1) * increment,
        angle_increment=increment,
        range_min=range_min,
        range_max=range_min + draw(positive),
        sensor_x=draw(finite),
        sensor_yaw=draw(finite),
        # NaN and inf are legal ranges, as in ROS.
        ranges=draw(hnp.arrays(np.float32, beams, elements=st.floats(width=32))),
    )


@st.composite
def costmaps(draw) -> Costmap:
    return Costmap(
        **draw(headers()),
        resolution=draw(positive),
        origin_x=draw(finite),
        origin_y=draw(finite),
        data=draw(hnp.arrays(np.uint8, hnp.array_shapes(min_dims=2, max_dims=2, max_side=64))),
        robot_x=draw(finite),
        robot_y=draw(finite),
        robot_yaw=draw(finite),
        robot_v=draw(finite),
        robot_w=draw(finite),
    )


@st.composite
def waypoints(draw) -> Waypoint:
    return Waypoint(
        **draw(headers()),
        x=draw(finite),
        y=draw(finite),
        path=draw(points(300)),
        waypoints=draw(points(MAX_WAYPOINTS)),
        goal_x=draw(finite),
        goal_y=draw(finite),
        goal_id=draw(seqs),
        goal_reached=draw(st.booleans()),
        plan_ok=draw(st.booleans()),
    )


@st.composite
def any_message(draw):
    kind = draw(st.sampled_from(["scan", "odom", "goal", "costmap", "waypoint", "cmd", "status"]))
    if kind == "scan":
        return draw(laser_scans())
    if kind == "costmap":
        return draw(costmaps())
    if kind == "waypoint":
        return draw(waypoints())
    if kind == "odom":
        return Odometry(
            robot_id=draw(robot_ids),
            seq=draw(seqs),
            stamp=draw(finite),
            x=draw(finite),
            y=draw(finite),
            yaw=draw(finite),
            v=draw(finite),
            w=draw(finite),
        )
    if kind == "goal":
        return Goal(
            robot_id=draw(robot_ids),
            stamp=draw(finite),
            x=draw(finite),
            y=draw(finite),
            yaw=draw(finite),
            goal_id=draw(seqs),
        )
    if kind == "cmd":
        return VelocityCommand(
            **draw(headers()),
            v=draw(finite),
            w=draw(finite),
            planner=draw(names),
            lost_sight=draw(st.booleans()),
        )
    return Status(
        robot_id=draw(robot_ids),
        stamp=draw(finite),
        state=draw(st.sampled_from(STATUS_STATES)),
        command_age=draw(st.none() | non_negative),
        distance_to_goal=draw(st.none() | non_negative),
        detail=draw(st.text(max_size=100)),
    )


@settings(max_examples=100, deadline=None)
@given(any_message())
def test_every_model_survives_a_round_trip(message):
    decoded = decode(encode(message), type(message))
    assert decoded == message
    for name in type(message).model_fields:
        value = getattr(decoded, name)
        if isinstance(value, np.ndarray):
            assert not value.flags.writeable  # decoded arrays share the payload's bytes


def test_laser_scan_round_trip_keeps_nan_and_inf_ranges():
    scan = _scan(np.array([np.nan, np.inf, -np.inf, 1.5], dtype=np.float32))
    decoded = decode(encode(scan), LaserScan)
    assert np.isnan(decoded.ranges[0]) and decoded.ranges[1] == np.inf
    assert decoded.ranges[3] == np.float32(1.5)


def test_yaw_is_wrapped_to_minus_pi_pi():
    assert Odometry(**_odom_fields(yaw=3 * math.pi / 2)).yaw == pytest.approx(-math.pi / 2)
    assert Odometry(**_odom_fields(yaw=-math.pi)).yaw == math.pi
    assert Odometry(**_odom_fields(yaw=0.25)).yaw == 0.25


def test_models_are_frozen_and_arrays_read_only():
    ranges = np.ones(4, dtype=np.float32)
    scan = _scan(ranges)
    with pytest.raises(ValidationError):
        scan.seq = 3
    with pytest.raises(ValueError, match="read-only"):
        scan.ranges[0] = 2.0
    ranges[0] = 7.0  # the caller's own array stays writeable
    assert scan.ranges[0] == 7.0


def test_derived_header_echoes_the_scan_and_appends_the_trace():
    scan = _scan(np.ones(4, dtype=np.float32))
    stage = TraceEntry(stage="costmap", t_in=1.0, t_out=1.5)
    command = VelocityCommand(**scan.derived_header(stage), v=0.1, w=0.0, planner="dwa")
    follow = TraceEntry(stage="inference", t_in=2.0, t_out=2.1)
    header = command.derived_header(follow)
    assert (header["robot_id"], header["seq"], header["stamp"]) == ("r1", 7, 12.5)
    assert header["trace"] == [stage, follow]


@pytest.mark.parametrize(
    ("ranges", "problem"),
    [
        (np.ones(4, dtype=np.float64), "dtype float32"),
        (np.ones((4, 1), dtype=np.float32), "dimension"),
        (np.ones(9, dtype=np.float32), "beams"),
        ("1234", "numpy array"),
    ],
)
def test_scan_rejects_bad_ranges_in_python(ranges, problem):
    with pytest.raises(ValidationError, match=problem):
        _scan(ranges)


def test_costmap_and_waypoint_limits():
    with pytest.raises(ValidationError, match="more than 2048"):
        Costmap(**_costmap_fields(data=np.zeros((2049, 1), dtype=np.uint8)))
    with pytest.raises(ValidationError, match="more than 8"):
        Waypoint(**_waypoint_fields(waypoints=np.zeros((9, 2), dtype=np.float32)))
    with pytest.raises(ValidationError, match="finite"):
        Waypoint(**_waypoint_fields(path=np.array([[0.0, np.nan]], dtype=np.float32)))
    with pytest.raises(ValidationError, match="trace"):
        VelocityCommand(
            robot_id="r1",
            seq=0,
            stamp=0.0,
            v=0.0,
            w=0.0,
            planner="dwa",
            trace=[TraceEntry(stage="s", t_in=0, t_out=0)] * 17,
        )


def test_encode_refuses_a_payload_receivers_would_refuse():
    full = Costmap(**_costmap_fields(data=np.zeros((2048, 2048), dtype=np.uint8)))
    with pytest.raises(MessageError) as caught:
        encode(full)
    assert caught.value.field == "<payload>"


# --- malformed payloads: each must raise MessageError naming the right field ---


def _fields_of(message) -> dict:
    """The raw msgpack map of an encoded message, arrays still as their wire maps."""
    return msgpack.unpackb(encode(message))


def _pack(fields) -> bytes:
    return msgpack.packb(fields, use_bin_type=True)


def _odom_payload(**changes) -> bytes:
    fields = _fields_of(Odometry(**_odom_fields()))
    fields.update(changes)
    return _pack(fields)


def _scan_payload_with_ranges(**array_changes) -> bytes:
    fields = _fields_of(_scan(np.ones(4, dtype=np.float32)))
    fields["ranges"].update(array_changes)
    return _pack(fields)


def _without(fields: dict, name: str) -> dict:
    return {key: value for key, value in fields.items() if key != name}


def _malformed_cases():
    odom = encode(Odometry(**_odom_fields()))
    odom_fields = _fields_of(Odometry(**_odom_fields()))
    many_lists = [[]] * (MAX_CONTAINERS + 5)  # 1 byte each on the wire, ~64 bytes in Python
    return [
        pytest.param(b"\xc1\xc1\xc1", Odometry, "<payload>", id="garbage"),
        pytest.param(b"", Odometry, "<payload>", id="empty"),
        pytest.param(odom[:-3], Odometry, "<payload>", id="truncated"),
        pytest.param(odom + b"\x00", Odometry, "<payload>", id="trailing-bytes"),
        pytest.param(_pack([1, 2, 3]), Odometry, "<payload>", id="not-a-map"),
        pytest.param(_pack(many_lists), Odometry, "<payload>", id="too-many-containers"),
        pytest.param(_pack({1: 2}), Odometry, "<payload>", id="non-string-key"),
        pytest.param(msgpack.packb(msgpack.ExtType(5, b"x")), Odometry, "<payload>", id="ext-type"),
        pytest.param(b"\x00" * (MAX_PAYLOAD_BYTES + 1), Odometry, "<payload>", id="oversized"),
        pytest.param(_pack(_without(odom_fields, "x")), Odometry, "x", id="missing-field"),
        pytest.param(_odom_payload(z=1.0), Odometry, "z", id="extra-field"),
        pytest.param(_odom_payload(x="1.0"), Odometry, "x", id="string-for-float"),
        pytest.param(_odom_payload(seq=1.0), Odometry, "seq", id="float-for-int"),
        pytest.param(_odom_payload(seq=-1), Odometry, "seq", id="negative-seq"),
        pytest.param(_odom_payload(x=math.nan), Odometry, "x", id="nan"),
        pytest.param(_odom_payload(v=math.inf), Odometry, "v", id="inf"),
        pytest.param(_odom_payload(robot_id="r/1"), Odometry, "robot_id", id="slash-robot-id"),
        pytest.param(_odom_payload(robot_id="r*"), Odometry, "robot_id", id="wildcard-robot-id"),
        pytest.param(_odom_payload(robot_id=""), Odometry, "robot_id", id="empty-robot-id"),
        pytest.param(
            _scan_payload_with_ranges(data=b"\x00" * 15),
            LaserScan,
            "ranges",
            id="array-bytes-mismatch",
        ),
        pytest.param(
            _scan_payload_with_ranges(dtype="<f8", data=b"\x00" * 32),
            LaserScan,
            "ranges",
            id="wrong-dtype",
        ),
        pytest.param(_scan_payload_with_ranges(dtype="|O"), LaserScan, "ranges", id="object-dtype"),
        pytest.param(
            _scan_payload_with_ranges(dtype=">f4"), LaserScan, "ranges", id="big-endian-dtype"
        ),
        pytest.param(
            _scan_payload_with_ranges(shape=[-4]), LaserScan, "ranges", id="negative-shape"
        ),
        pytest.param(
            _scan_payload_with_ranges(extra=1), LaserScan, "ranges", id="array-map-extra-key"
        ),
        pytest.param(
            _scan_payload_with_ranges(data="text"), LaserScan, "ranges", id="array-data-not-bin"
        ),
        pytest.param(
            _scan_payload_with_ranges(shape=[8], data=b"\x00" * 32),
            LaserScan,
            "ranges",
            id="beam-count-mismatch",
        ),
        pytest.param(
            _pack({**_fields_of(_command()), "lost_sight": 1}),
            VelocityCommand,
            "lost_sight",
            id="int-for-bool",
        ),
        pytest.param(
            _pack(
                {
                    **_fields_of(_command()),
                    "trace": [{"stage": "s", "t_in": math.nan, "t_out": 0.0}],
                }
            ),
            VelocityCommand,
            "trace.0.t_in",
            id="nan-in-trace",
        ),
        pytest.param(
            _pack({**_fields_of(_command()), "planner": 3}),
            VelocityCommand,
            "planner",
            id="int-for-string",
        ),
    ]


@pytest.mark.parametrize(("payload", "model_cls", "field"), _malformed_cases())
def test_malformed_payload_raises_message_error_naming_the_field(payload, model_cls, field):
    with pytest.raises(MessageError) as caught:
        decode(payload, model_cls)
    assert caught.value.field == field
    assert str(caught.value).startswith(f"{field}: ")
    assert caught.value.reason


def test_payload_limit_is_checked_before_unpacking():
    payload = encode(Odometry(**_odom_fields()))
    with pytest.raises(MessageError, match="limit"):
        decode(payload, Odometry, max_bytes=len(payload) - 1)
    assert decode(payload, Odometry, max_bytes=len(payload)).x == 1.0


def test_non_bytes_payload_is_refused():
    with pytest.raises(MessageError) as caught:
        decode(12, Odometry)
    assert caught.value.field == "<payload>"


@FAST
@given(
    hnp.scalar_dtypes()
    .map(lambda dtype: dtype.newbyteorder("<"))
    .filter(lambda dtype: dtype != np.float32 and dtype.kind in "biuf")
)
def test_ranges_of_any_other_dtype_are_refused(dtype):
    """Refused by the codec (not an allowed dtype) or by the model (not float32)."""
    fields = _fields_of(_scan(np.ones(4, dtype=np.float32)))
    fields["ranges"].update(dtype=dtype.str, data=np.zeros(4, dtype=dtype).tobytes())
    with pytest.raises(MessageError) as caught:
        decode(_pack(fields), LaserScan)
    assert caught.value.field == "ranges"
