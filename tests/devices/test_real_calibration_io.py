"""Camera calibration files: JSON / OpenCV YAML / XML round trips, OpenCV's own files, bad files, no overwrite."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from surgapp.devices.calibration_io import (CalibrationError, CameraCalibration, load_calibration,
                                            resolve_calibration, save_calibration)
from surgapp.results.fileio import FileExistsRefused


@pytest.fixture
def calib():
    rng = np.random.default_rng(42)
    K = np.array([[612.3 + rng.normal(), 0.0, 318.7], [0.0, 609.9, 241.2], [0.0, 0.0, 1.0]])
    return CameraCalibration(K, rng.normal(scale=0.05, size=5), (640, 480), rms=0.21)


@pytest.mark.parametrize("suffix", [".json", ".yaml", ".yml", ".xml"])
def test_round_trip(tmp_path, calib, suffix):
    path = save_calibration(tmp_path / f"cam{suffix}", calib)
    back = load_calibration(path)
    np.testing.assert_array_equal(back.K, calib.K)  # exact: no precision lost in the text
    np.testing.assert_array_equal(back.dist, calib.dist)
    assert back.size == (640, 480) and back.rms == pytest.approx(0.21)


def test_reads_a_file_written_by_opencv_itself(tmp_path):
    """The layout of OpenCV's calibration sample (camera_matrix, distortion_coefficients, image_width...)."""
    path = tmp_path / "opencv.yml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    K = np.array([[800.0, 0, 639.5], [0, 801.0, 359.5], [0, 0, 1]])
    dist = np.array([[0.1], [-0.05], [0.0], [0.001], [0.02]])
    fs.write("image_width", 1280)
    fs.write("image_height", 720)
    fs.write("camera_matrix", K)
    fs.write("distortion_coefficients", dist)
    fs.write("avg_reprojection_error", 0.33)
    fs.release()
    c = load_calibration(path)
    np.testing.assert_array_equal(c.K, K)
    np.testing.assert_array_equal(c.dist, dist.ravel())
    assert c.size == (1280, 720) and c.rms == pytest.approx(0.33)


def test_never_overwrites_silently(tmp_path, calib):
    path = save_calibration(tmp_path / "cam.json", calib)
    with pytest.raises(FileExistsRefused):
        save_calibration(path, calib)
    save_calibration(path, calib, overwrite=True)
    assert (tmp_path / "cam.json.bak").is_file()


@pytest.mark.parametrize("name, content, message", [
    ("bad.json", "{not json", "not valid JSON"),
    ("list.json", "[1, 2, 3]", "expected a JSON object"),
    ("nok.json", json.dumps({"distortion_coefficients": [0, 0, 0, 0, 0], "image_width": 640,
                             "image_height": 480}), "no camera matrix"),
    ("badk.json", json.dumps({"camera_matrix": [[1, 2], [3, 4]], "distortion_coefficients": [0] * 5,
                              "image_width": 640, "image_height": 480}), "3x3"),
    ("negf.json", json.dumps({"camera_matrix": [[-600, 0, 320], [0, 600, 240], [0, 0, 1]],
                              "distortion_coefficients": [0] * 5, "image_width": 640, "image_height": 480}),
     "fx, fy > 0"),
    ("dist3.json", json.dumps({"camera_matrix": [[600, 0, 320], [0, 600, 240], [0, 0, 1]],
                               "distortion_coefficients": [0, 0, 0], "image_width": 640, "image_height": 480}),
     "4, 5, 8, 12 or 14"),
    ("text.json", json.dumps({"camera_matrix": "eye", "distortion_coefficients": [0] * 5, "image_width": 640,
                              "image_height": 480}), "not numeric|3x3"),
    ("size.json", json.dumps({"camera_matrix": [[600, 0, 320], [0, 600, 240], [0, 0, 1]],
                              "distortion_coefficients": [0] * 5, "image_width": 640.5, "image_height": 480}),
     "whole numbers"),
    ("garbage.yaml", "%YAML:1.0\n---\ncamera_matrix: [unclosed\n", "YAML/XML|could not be opened|no camera"),
    ("empty.yaml", "%YAML:1.0\n---\nfoo: 1\n", "no camera matrix"),
    ("cam.txt", "whatever", "unknown format"),
])
def test_bad_files_say_what_is_wrong(tmp_path, name, content, message):
    path = tmp_path / name
    path.write_text(content)
    with pytest.raises(CalibrationError, match=message):
        load_calibration(path)


def test_missing_file(tmp_path):
    with pytest.raises(CalibrationError, match="does not exist"):
        load_calibration(tmp_path / "nope.yaml")


def test_scaling_to_another_resolution(calib):
    """Half resolution: pixel centres move as x' + 0.5 = (x + 0.5) / 2; a point projects to half its pixel."""
    half = calib.scaled_to((320, 240))
    X = np.array([[0.03, -0.02, 0.4]])
    full_px = cv2.projectPoints(X, np.zeros(3), np.zeros(3), calib.K, None)[0].ravel()
    half_px = cv2.projectPoints(X, np.zeros(3), np.zeros(3), half.K, None)[0].ravel()
    np.testing.assert_allclose(half_px + 0.5, (full_px + 0.5) / 2, atol=1e-9)
    with pytest.raises(CalibrationError, match="different aspect ratio"):
        calib.scaled_to((640, 360))


def test_resolve_without_calibration_needs_explicit_approximation(caplog):
    with pytest.raises(CalibrationError, match="approximate_intrinsics = true"):
        resolve_calibration("cam", None, False, (640, 480))
    c = resolve_calibration("cam", None, True, (640, 480))
    assert c.approximate and "APPROXIMATE" in caplog.text
    # 60 degree horizontal field: f = (640 / 2) / tan(30 deg), square pixels, centred, no distortion
    assert c.K[0, 0] == pytest.approx(320.0 / np.tan(np.radians(30.0))) == c.K[1, 1]
    assert (c.K[0, 2], c.K[1, 2]) == pytest.approx((319.5, 239.5)) and not np.any(c.dist)
