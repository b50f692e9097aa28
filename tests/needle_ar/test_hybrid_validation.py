"""Hybrid tracking's world pose and stale marking on a registry; the paper's temporal validation rules."""

import numpy as np
import pytest

from surgapp.frames import FrameRegistry
from surgapp.sim.world import pose_T
from surgapp_needle_ar.hybrid import HybridTracking
from surgapp_needle_ar.validation import DISCARDED, INIT, LOST, TRACKED, WindowTracker


def test_world_pose_composes_measurements_and_goes_stale():
    clock = [0.0]
    frames = FrameRegistry(clock=lambda: clock[0])
    T_world_tracker = pose_T([0.0, -1.0, 1.0], [120, 0, 0])
    frames.set("world", "polaris", T_world_tracker, static=True)
    T_tool_cam = pose_T([0.0, 0.07, -0.18], [10, 0, 0])
    hybrid = HybridTracking(frames, tracker_frame="polaris", tool="scope", camera_frame="camera",
                            T_tool_camera=T_tool_cam, max_age_s=0.1)
    T_cam_needle = pose_T([0.001, 0.002, 0.045], [20, 10, 0])
    tool = lambda t: pose_T([0.01 * t, 0.0, 1.4], [0, 0, 5 * t])
    for k in range(6):  # samples at 1/30 s
        t = k / 30
        clock[0] = t
        frames.set("polaris", "scope", tool(t), stamp=t)
    w = hybrid.update(4 / 30, T_cam_needle)
    expected = T_world_tracker @ tool(4 / 30) @ T_tool_cam @ T_cam_needle
    assert not w.stale and np.allclose(w.T_world_needle, expected, atol=1e-9)
    clock[0] = 0.4  # the tracker stops reporting: the newest sample is 0.23 s old
    w = hybrid.update(0.4, T_cam_needle)
    assert w.stale and w.age_s == pytest.approx(0.4 - 5 / 30)
    stale_expected = T_world_tracker @ tool(5 / 30) @ T_tool_cam @ T_cam_needle
    assert np.allclose(w.T_world_needle, stale_expected, atol=1e-9)  # the newest sample's pose, flagged
    assert hybrid.update(0.4, None).T_world_needle is None


def test_window_validation_rules():
    v = WindowTracker((800, 600), search_px=200, margin_px=50, max_change=0.3, reinit_after=3)
    assert v.window() == (300, 200, 500, 400)
    assert v.not_found() == INIT
    box = (380, 280, 460, 340)
    assert v.check(np.array([420, 310, 80, 50]), np.array([420, 310]), box) == INIT
    assert v.window() == (330, 230, 510, 390)
    assert v.check(np.array([430, 312, 82, 52]), np.array([430, 312]), (390, 282, 470, 342)) == TRACKED
    # the window moved with the motion (+10, +2) and grew by the margin
    assert v.window() == (350, 234, 530, 394)
    assert v.check(np.array([432, 312, 130, 52]), np.array([432, 312]), box) == DISCARDED  # a grew 59 %
    assert v.check(np.array([600, 312, 82, 52]), np.array([600, 312]), box) == DISCARDED  # centre outside
    assert v.not_found() == LOST and v.window() == (300, 184, 580, 444)  # grows while lost
    v.check(np.array([432, 312, 130, 52]), np.array([432, 312]), box)  # third discard: start again
    assert not v.initialised


def test_a_lost_track_searches_the_whole_frame_and_a_new_sequence_starts_in_the_centre():
    v = WindowTracker((800, 600), search_px=200, margin_px=50, max_change=0.3, reinit_after=3, lost_window="full")
    box = (380, 280, 460, 340)
    assert v.check(np.array([420, 310, 80, 50]), np.array([420, 310]), box) == INIT
    v.reset()  # re-initialisation after discards: the needle may be anywhere
    assert not v.initialised and v.window() == (0, 0, 800, 600)
    assert v.check(np.array([420, 310, 80, 50]), np.array([420, 310]), box) == INIT
    v.restart()  # a new sequence: the paper's start search area again
    assert not v.initialised and v.window() == (300, 200, 500, 400)


def test_hand_eye_from_a_frames_file_and_from_the_sim_mount(tmp_path):
    from surgapp.errors import ConfigError
    from surgapp_needle_ar.hybrid import hand_eye
    T = pose_T([0.0, 0.07, -0.18], [10, 5, 0])
    saved = FrameRegistry()
    saved.set("scope", "camera", T, static=True)
    path = saved.save(tmp_path / "hand_eye.json")
    got, source = hand_eye(FrameRegistry(), tool="scope", camera_frame="camera", observed=None, path=str(path))
    assert np.allclose(got, T) and "file" in source
    sim = FrameRegistry()
    sim.set("endoscope", "camera", T, static=True)
    got, source = hand_eye(sim, tool="scope", camera_frame="camera", observed="endoscope")
    assert np.allclose(got, T) and "simulation" in source
    with pytest.raises(ConfigError, match="hand_eye"):
        hand_eye(FrameRegistry(), tool="scope", camera_frame="camera", observed=None)
    with pytest.raises(ConfigError, match="not found"):
        hand_eye(FrameRegistry(), tool="scope", camera_frame="camera", observed=None, path=str(tmp_path / "x.json"))
