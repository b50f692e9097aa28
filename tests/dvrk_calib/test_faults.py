"""Bad input and faults: calibration files of another robot or tool, a tracker that loses the tooltip marker
during a sweep, an IK target the arm cannot reach (refused before any motion), plugin parameters."""

from __future__ import annotations

import logging
from types import SimpleNamespace

import numpy as np
import pytest

from surgapp.devices.base import ToolSample, TrackerSample
from surgapp.errors import ConfigError, MotionRefused, PluginError
from surgapp.kinematics.dh import psm_nominal_table, psm_true_offsets
from surgapp.kinematics.psm import PsmKinematics
from surgapp.plugin.context import NullProgress
from surgapp_dvrk_calib import calibration_file, step2_kinematics as s2
from surgapp_dvrk_calib.plugin import DvrkCalibPlugin
from surgapp_dvrk_calib.validation import Truth, Validator, angled_target


def test_calibration_file_round_trip_and_refusals(tmp_path):
    table = psm_nominal_table().with_offsets(psm_true_offsets("paper", seed=2))
    T1, T2 = np.eye(4), np.eye(4)
    T1[:3, 3], T2[:3, 3] = [0.01, 0.02, 0.3], [0.08, 0.05, 0.12]
    path = calibration_file.save(tmp_path / "cal.json", robot_id="PSM1-123", tool="lnd", T_Mc_C=T1, T_Mp_P=T2,
                                 table=table)
    back = calibration_file.load(path, robot_id="PSM1-123", tool="lnd", like=psm_nominal_table())
    np.testing.assert_allclose(back["T_Mc_C"], T1)
    q = np.array([0.2, -0.1, 0.15, 0.3, 0.2, -0.1])
    np.testing.assert_allclose(back["table"].fk(q), table.fk(q), atol=1e-12)
    with pytest.raises(ConfigError, match=r"made for robot 'PSM1-123', this session's robot is 'PSM2-9'"):
        calibration_file.load(path, robot_id="PSM2-9", tool="lnd")
    with pytest.raises(ConfigError, match=r"made for tool 'lnd'.*calibrate this one"):
        calibration_file.load(path, robot_id="PSM1-123", tool="prograsp")
    with pytest.raises(Exception, match="already exists"):
        calibration_file.save(path, robot_id="x", tool="y", T_Mc_C=T1, T_Mp_P=T2, table=table)
    (tmp_path / "other.json").write_text('{"format": "surgapp-frames"}')
    with pytest.raises(ConfigError, match="not a dvrk_calib calibration file"):
        calibration_file.load(tmp_path / "other.json", robot_id="PSM1-123", tool="lnd")
    with pytest.raises(ConfigError, match="no such file"):
        calibration_file.load(tmp_path / "missing.json", robot_id="PSM1-123", tool="lnd")


class _Robot:
    def __init__(self):
        self.kin, self.moves, self.q = PsmKinematics(), [], np.zeros(7)

    def move_joints(self, q, speed=0.5):
        self.moves.append(np.asarray(q))
        self.q = np.asarray(q, float)

    def joint_positions(self):
        return self.q

    def ik(self, T):
        return np.append(self.kin.ik(T), 0.0)


class _Tracker:
    def __init__(self, lose):
        self.k, self.lose = 0, lose

    def read(self):
        self.k += 1
        seen = ToolSample(None) if self.lose(self.k) else ToolSample(np.eye(4))
        return TrackerSample(self.k * 0.05, {"Mt": seen, "Mp": ToolSample(np.eye(4))})


def _ctx(robot, tracker):
    devices = {"psm": robot, "tracker": tracker}
    return SimpleNamespace(device=devices.__getitem__, progress=NullProgress(), check_cancelled=lambda: None,
                           log=logging.getLogger("test"))


def test_a_lost_marker_is_dropped_and_counted_then_the_sweep_stops_with_the_reason():
    stops = s2.plan_sweeps(np.vstack([psm_nominal_table().limits, [[-0.3, 1.4]]]), arc_points=10, random_poses=0)
    robot = _Robot()
    samples, dropped = s2.collect(_ctx(robot, _Tracker(lambda k: k % 10 == 0)), stops)
    assert dropped and sum(dropped.values()) == len(stops) // 10
    assert len(samples) == len(stops) - sum(dropped.values())
    with pytest.raises(PluginError, match=r"sweep J1 lost the tooltip marker Mt in \d+ of its 10 readings"):
        s2.collect(_ctx(_Robot(), _Tracker(lambda k: k > 3)), stops)


def test_an_unreachable_target_is_refused_before_any_motion():
    robot = _Robot()
    val = Validator(robot, robot.kin, Truth("tip", "grid"), staging=None)
    far = angled_target(np.array([0.0, 0.0, -0.45]), np.array([0.0, 0.0, 1.0]), 90.0)  # needs 0.45 m insertion
    assert not val._go(far)
    assert val.refused == 1 and robot.moves == []
    with pytest.raises(MotionRefused, match="insertion"):
        robot.ik(far)


def test_angled_target_meets_the_plane_at_the_commanded_angle():
    n = np.array([0.2, -0.1, 1.0]) / np.linalg.norm([0.2, -0.1, 1.0])
    for angle in (90.0, 60.0, 30.0):
        T = angled_target(np.array([0.02, 0.03, -0.15]), n, angle)
        assert 90.0 - np.degrees(np.arccos(-T[:3, 2] @ n)) == pytest.approx(angle, abs=1e-6)
        assert T[:3, 2] @ n < 0  # the jaws point into the board


def test_plugin_parameters_name_the_problem():
    plugin = DvrkCalibPlugin()
    with pytest.raises(ConfigError, match="params.board_marker_offset: expected a 4x4 rigid transform"):
        plugin.validate({"board_marker_offset": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]})
    with pytest.raises(ConfigError, match="not a rotation matrix"):
        plugin.validate({"tip_marker_offset": [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]})
    with pytest.raises(ConfigError, match=r"params.staging: unknown key\(s\) \['camera'\]"):
        plugin.validate({"staging": {"camera": "x"}})
    assert plugin.validate({})["staging"]["robot_body"] == "psm"
