"""The shipped simulation sessions end to end, graded against the simulator's truth (slow: ~1 min each)."""

import json
from pathlib import Path

import numpy as np
import pytest

from surgapp.session.config import load_session
from surgapp.session.runner import run_session

pytestmark = pytest.mark.slow
REPO = Path(__file__).parents[2]


def _run(name, tmp_path, *overrides):
    outcome = run_session(load_session(str(REPO / "sessions" / f"{name}.toml"), overrides), out=tmp_path / "run")
    assert outcome.status == "completed", outcome.error
    return json.loads((tmp_path / "run" / "results.json").read_text())["data"], tmp_path / "run"


def test_camera_calib_sim_meets_the_truth_targets_and_its_file_loads_on_another_backend(tmp_path):
    data, run = _run("camera-calib-sim", tmp_path)
    assert data["views_used"] >= 25 and data["image_size"] == [640, 480]
    assert data["truth"]["focal_error_pct"] < 0.2 and data["truth"]["principal_point_error_px"] < 1.0
    assert data["rms_px"] < 0.2  # noise sigma 1 grey level: corners to a few hundredths of a pixel
    assert set(data["std_intrinsics"]) == {"fx", "fy", "cx", "cy"}
    # the written calibration is what a playback camera reports when given it
    from surgapp.devices.factory import DeviceEnv
    from surgapp.devices.playback import open_playback_camera
    import cv2
    (tmp_path / "frames").mkdir()
    cv2.imwrite(str(tmp_path / "frames" / "a.png"), np.zeros((480, 640, 3), np.uint8))
    cam = open_playback_camera("camera", {"path": str(tmp_path / "frames"),
                                          "calibration": str(run / "artifacts" / "calibration.json")},
                               DeviceEnv(frames=None, clock=lambda: 0.0)).open()
    assert np.allclose(cam.calibration.K, data["K"]) and np.allclose(cam.calibration.dist, data["dist"])


def test_hand_eye_sim_meets_the_mount_target_and_a_later_session_loads_it(tmp_path, probe):
    data, run = _run("hand-eye-sim", tmp_path)
    best = data["methods"][data["method"]]
    assert data["poses"] == 15 and not data["warnings"]
    assert best["error_translation_mm"] <= 0.5 and best["error_rotation_deg"] <= 0.1
    assert {"tsai", "park", "horaud", "andreff", "daniilidis", "shah", "li"} <= set(data["methods"])
    from surgapp.frames import FrameRegistry
    reg = FrameRegistry.load(run / "artifacts" / "hand_eye.json")
    assert np.allclose(reg.lookup("panda_hand", "camera"), data["T"]["T_panda_hand_camera"])
    # a later session loads the saved mount: its plugin sees the calibrated value, not the simulator's truth
    saved = json.dumps(str(run / "artifacts" / "hand_eye.json"))
    later, _ = probe.run(tmp_path / "later", probe.write_session(tmp_path, f"[registry]\nload = [{saved}]"))
    truth = np.array(data["truth"]["T_panda_hand_camera"])
    assert np.allclose(later["registry"], data["T"]["T_panda_hand_camera"]) and np.allclose(later["true"], truth)
    assert not np.allclose(later["registry"], truth, atol=1e-6)


def test_hand_eye_with_a_tracker_finds_the_marker_to_camera_mount(tmp_path):
    data, run = _run("hand-eye-tracker-sim", tmp_path)
    park = data["methods"]["park"]
    assert data["poses"] == 18 and data["truth"]["board_pose_error"]["rotation_deg_max"] < 0.3
    # bounded by the tracker's 0.25 mm / 0.29 deg noise, not by the method
    assert park["error_translation_mm"] < 2.0 and park["error_rotation_deg"] < 0.4
    assert "T_camtool_camera" in data["T"]
