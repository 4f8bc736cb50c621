"""Key expressions: layout, wildcard matching (as Zenoh sees it) and robot-id parsing."""

from __future__ import annotations

import pytest
import zenoh

from common import keys
from common.keys import Topic


def test_robot_keys_follow_the_documented_layout():
    assert keys.robot_key("r1", Topic.SCAN) == "sacp/robot/r1/scan"
    assert keys.robot_key("r1", "cmd_vel") == "sacp/robot/r1/cmd_vel"
    assert (
        keys.robot_key("jackal-02", Topic.PLANNER, prefix="lab/a")
        == "lab/a/robot/jackal-02/planner"
    )
    assert keys.robot_alive_key("r1") == "sacp/alive/robot/r1"
    assert keys.service_alive_key("costmap", "edge-1") == "sacp/alive/service/costmap/edge-1"
    assert keys.service_health_key("inference", "0") == "sacp/service/inference/0/health"


@pytest.mark.parametrize("topic", list(Topic))
def test_every_topic_key_is_a_valid_zenoh_key_matched_by_its_wildcard(topic):
    key = zenoh.KeyExpr(keys.robot_key("robot_7", topic))
    assert zenoh.KeyExpr(keys.robot_wildcard(topic)).intersects(key)
    other_topics = [t for t in Topic if t != topic]
    assert not any(zenoh.KeyExpr(keys.robot_wildcard(t)).intersects(key) for t in other_topics)


def test_wildcards_match_only_their_own_kind_of_key():
    robot_alive = zenoh.KeyExpr(keys.robot_alive_wildcard())
    service_alive = zenoh.KeyExpr(keys.service_alive_wildcard())
    costmap_alive = zenoh.KeyExpr(keys.service_alive_wildcard("costmap"))
    health = zenoh.KeyExpr(keys.service_health_wildcard())

    assert robot_alive.intersects(keys.robot_alive_key("r1"))
    assert not robot_alive.intersects(keys.service_alive_key("costmap", "a"))
    assert service_alive.intersects(keys.service_alive_key("waypoint", "b"))
    assert costmap_alive.intersects(keys.service_alive_key("costmap", "a"))
    assert not costmap_alive.intersects(keys.service_alive_key("waypoint", "a"))
    assert health.intersects(keys.service_health_key("costmap", "a"))
    assert not health.intersects(keys.robot_key("r1", Topic.STATUS))
    # Another prefix is another deployment.
    assert not zenoh.KeyExpr(keys.robot_wildcard(Topic.SCAN)).intersects(
        keys.robot_key("r1", Topic.SCAN, prefix="other")
    )


def test_parse_robot_id_from_topic_and_liveliness_keys():
    assert keys.parse_robot_id("sacp/robot/r-1_a/scan") == "r-1_a"
    assert keys.parse_robot_id(zenoh.KeyExpr("sacp/alive/robot/r2")) == "r2"
    assert keys.parse_robot_id("x/y/robot/r3/odom", prefix="x/y") == "r3"


@pytest.mark.parametrize(
    ("key", "complaint"),
    [
        ("other/robot/r1/scan", "not under prefix"),
        ("sacp/robot/r1", "neither"),
        ("sacp/robot/r1/scan/extra", "neither"),
        ("sacp/robot/r1/lidar", "unknown robot topic"),
        ("sacp/robot/*/scan", "invalid robot id"),
        ("sacp/robot/r.1/scan", "invalid robot id"),
        ("sacp/service/costmap/a/health", "neither"),
    ],
)
def test_parse_robot_id_rejects_other_keys(key, complaint):
    with pytest.raises(ValueError, match=complaint):
        keys.parse_robot_id(key)


@pytest.mark.parametrize("bad_id", ["", "a/b", "a*", "$x", "a b", "x" * 65, "é"])
def test_invalid_ids_never_reach_a_key(bad_id):
    with pytest.raises(ValueError, match="invalid robot id"):
        keys.robot_key(bad_id, Topic.SCAN)
    with pytest.raises(ValueError, match="invalid service"):
        keys.service_health_key(bad_id, "0")


def test_invalid_prefix_and_topic_are_refused():
    with pytest.raises(ValueError, match="prefix"):
        keys.robot_key("r1", Topic.SCAN, prefix="sacp/")
    with pytest.raises(ValueError, match="prefix"):
        keys.robot_wildcard(Topic.SCAN, prefix="**")
    with pytest.raises(ValueError):
        keys.robot_key("r1", "lidar")
