"""camera_calib on photo-like chessboard photos (uneven light, vignetting, blur, JPEG, boards partly out of view,
boards tilted near 70 deg) against OpenCV's reference pipeline (findChessboardCorners + cornerSubPix 11x11 +
calibrateCamera) on the same files and against the camera's truth: what the issue asks of real photographs."""

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from surgapp.session.config import load_session
from surgapp.session.runner import run_session

REPO = Path(__file__).parents[2]
pytestmark = pytest.mark.slow  # ~15-25 s per case under load: 25 photos rendered, the session run, the reference


def focal_pct(K, K_ref) -> float:
    return 100 * max(abs(K[0, 0] / K_ref[0, 0] - 1), abs(K[1, 1] / K_ref[1, 1] - 1))


def pp_px(K, K_ref) -> float:
    return float(np.hypot(*(K[:2, 2] - K_ref[:2, 2])))


def calibrate_folder(folder: Path, out: Path) -> dict:
    """``surgapp run camera-calib-images`` on the folder (the shipped session, the default settings)."""
    overrides = [f"devices.camera.path={json.dumps(str(folder))}"]
    outcome = run_session(load_session(str(REPO / "sessions" / "camera-calib-images.toml"), overrides), out=out)
    assert outcome.status == "completed", outcome.error
    return json.loads((out / "results.json").read_text())["data"]


@pytest.mark.parametrize("seed", [1, 3])
def test_ours_agrees_with_opencvs_reference_on_photo_like_views(seed, tmp_path, photolike, reference):
    kinds = photolike.folder(tmp_path / "photos", seed, distance=(0.25, 0.4), max_tilt=45.0)
    ref = reference(sorted((tmp_path / "photos").glob("*.jpg")), 9, 6, 0.025)
    data = calibrate_folder(tmp_path / "photos", tmp_path / "run")
    K = np.array(data["K"])
    # the targets against the reference pipeline on the same photos
    assert focal_pct(K, ref["K"]) <= 0.5 and pp_px(K, ref["K"]) <= 2.0
    assert abs(data["rms_px"] - ref["rms_px"]) <= 0.05
    # and both against the truth (neither is the ground truth)
    assert focal_pct(K, photolike.K) <= 0.2 and pp_px(K, photolike.K) <= 1.0
    # a board partly out of view is no view for either; every view the reference calibrates from, ours uses too
    assert not any(f for f, k in zip(ref["found"], kinds) if k == "partial")
    assert data["views_used"] >= sum(ref["found"]) and data["views_rejected"] == 0


def test_boards_tilted_near_70_degrees_hold_up(tmp_path, photolike, reference):
    """Three of the 25 photos at 62-72 deg: a fixed 11x11 half window spans two foreshortened corners there (the
    reference's RMS and focal suffer); ours sizes the window to the corner spacing and stays on the truth."""
    photolike.folder(tmp_path / "photos", 2, steep=3)
    ref = reference(sorted((tmp_path / "photos").glob("*.jpg")), 9, 6, 0.025)
    data = calibrate_folder(tmp_path / "photos", tmp_path / "run")
    K = np.array(data["K"])
    steep_used = [v for v in data["views"] if v["used"] and v["tilt_deg"] > 60]
    assert steep_used, "no view near 70 deg was detected and used"
    assert focal_pct(K, photolike.K) <= 0.2 and pp_px(K, photolike.K) <= 1.0 and data["rms_px"] < 0.15
    assert data["rms_px"] < ref["rms_px"] and focal_pct(K, photolike.K) < focal_pct(ref["K"], photolike.K)


def test_camera_like_jpegs_through_the_webcam_session_end_to_end(tmp_path, photolike, reference):
    """The issue's command on a folder of 25 camera-like JPEGs: ``surgapp run camera-calib-webcam --set
    devices.camera.backend='"playback"' --set devices.camera.path='"DIR"'`` in a subprocess (exit 0, files
    written).  The photos: gamma-encoded (2.2), vignetting, uneven light, defocus, two motion-blurred, three boards
    partly out of view, JPEG q=85, four carrying an EXIF orientation tag (a phone held upright: the pixels are the
    sensor's).  Graded against OpenCV's reference pipeline on the same files (the issue's targets), against the
    truth, and view by view: every view calibrated from has the true corners in the board's order."""
    photos = tmp_path / "photos"
    shots = photolike.shoot(photos, 4, distance=(0.25, 0.4), max_tilt=45.0, gamma=2.2, quality=85, turned=4)
    ref = reference(sorted(photos.glob("*.jpg")), 9, 6, 0.025)
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "surgapp.cli", "run", "camera-calib-webcam",
           "--set", 'devices.camera.backend="playback"', "--set", f"devices.camera.path={json.dumps(str(photos))}",
           "--set", "params.board={kind='chessboard', cols=9, rows=6, square_length_m=0.025}",
           "--set", 'params.save_to=""', "--out", str(out), "--quiet"]
    p = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=900)
    assert p.returncode == 0, p.stderr[-2000:]
    data = json.loads((out / "results.json").read_text())["data"]
    K = np.array(data["K"])
    assert data["image_size"] == [640, 480] and (out / "artifacts" / "calibration.json").exists()
    assert focal_pct(K, ref["K"]) <= 0.5 and pp_px(K, ref["K"]) <= 2.0
    assert abs(data["rms_px"] - ref["rms_px"]) <= 0.05
    assert focal_pct(K, photolike.K) <= 0.2 and pp_px(K, photolike.K) <= 1.0
    assert data["views_used"] >= sum(ref["found"])
    # no wrong correspondences: each taken view's corners are the true ones (to the blur and noise), in order
    views = json.loads((out / "artifacts" / "views.json").read_text())["views"]
    assert views
    for v in views:
        _, T = shots[v["frame"]]
        rvec = cv2.Rodrigues(T[:3, :3])[0]
        true = cv2.projectPoints(np.array(v["object_points"]), rvec, T[:3, 3], photolike.K, photolike.DIST)[0]
        err = np.linalg.norm(true.reshape(-1, 2) - np.array(v["image_points"]), axis=1)
        assert err.max() < 1.0, (v["frame"], shots[v["frame"]][0], err.max())
