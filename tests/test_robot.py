"""The one robot model: every layer reads the footprint, limits and LiDAR from it."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pydantic import ValidationError

from common.robot import DEFAULT_ROBOT, LidarParams, RobotModel, ScanGeometry
from services.edge import EdgeSettings
from services.inference.policy import NetworkConfig
from services.inference.registry import make_planner


def test_a_robot_loads_from_yaml_and_keeps_the_defaults_it_does_not_name(tmp_path):
    path = tmp_path / "robot.yaml"
    path.write_text("footprint: {length: 0.6, width: 0.5}\nlimits: {v_max: 0.8}\n")
    robot = RobotModel.load(path)
    assert (robot.footprint.length, robot.footprint.width) == (0.6, 0.5)
    assert robot.limits.v_max == 0.8 and robot.limits.w_max == DEFAULT_ROBOT.limits.w_max
    assert robot.lidar == DEFAULT_ROBOT.lidar


def test_a_robot_file_with_a_bad_value_names_the_field(tmp_path):
    path = tmp_path / "robot.yaml"
    path.write_text("footprint: {length: -1}\n")
    with pytest.raises(ValidationError, match="footprint.length"):
        RobotModel.load(path)
    path.write_text("- 1\n- 2\n")
    with pytest.raises(ValueError, match="mapping"):
        RobotModel.load(path)


def test_the_edge_costmap_and_dwa_use_the_robots_footprint():
    settings = EdgeSettings(robot={"footprint": {"length": 0.8, "width": 0.6}})
    assert settings.costmap.footprint == settings.robot.footprint
    assert settings.costmap.inscribed_radius == pytest.approx(0.3)
    dwa = make_planner("dwa", robot=settings.robot)
    assert (dwa.params.footprint_length, dwa.params.footprint_width) == (0.8, 0.6)


def test_a_costmap_footprint_that_contradicts_the_robot_is_refused():
    with pytest.raises(ValidationError, match="robot.footprint"):
        EdgeSettings(costmap={"footprint_length": 0.9})


def test_the_policy_action_bounds_are_the_drive_limits():
    cfg = NetworkConfig()
    assert cfg.action_low == (DEFAULT_ROBOT.limits.v_min, -DEFAULT_ROBOT.limits.w_max)
    assert cfg.action_high == (DEFAULT_ROBOT.limits.v_max, DEFAULT_ROBOT.limits.w_max)


@pytest.mark.parametrize("fov", [2 * math.pi, math.radians(270)])
def test_a_lidar_scan_goes_through_the_wire_message_and_back(fov):
    lidar = LidarParams(beams=90, fov=fov)
    ranges = np.linspace(0.5, 3.0, 90, dtype=np.float32)
    scan = lidar.to_laserscan("r1", 7, 1.5, ranges)
    assert (scan.robot_id, scan.seq, scan.stamp) == ("r1", 7, 1.5)
    assert ScanGeometry.of(scan) == lidar.geometry
    angles = scan.angle_min + scan.angle_increment * np.arange(90)
    assert angles[-1] == pytest.approx(scan.angle_max)
    assert angles[-1] - angles[0] <= fov + 1e-9


def test_a_geometry_refuses_ranges_that_do_not_match_its_beams():
    with pytest.raises(ValidationError, match="beams"):
        LidarParams(beams=90).to_laserscan("r1", 0, 0.0, np.ones(45, np.float32))
