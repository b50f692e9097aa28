"""CameraCalibration: file round trips (JSON, OpenCV YAML/XML incl. OpenCV's own names), lens models
against OpenCV's projections, and the checks that refuse impossible values with file and key named."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from surgapp.results.fileio import FileExistsRefused
from surgapp.vision.calibration import (CalibrationError, CameraCalibration, calibration_from_dict, load_calibration,
                                        save_calibration)

K = np.array([[612.0, 0.0, 318.4], [0.0, 605.5, 243.9], [0.0, 0.0, 1.0]])


def _full(rng: np.random.Generator, model: str = "pinhole") -> CameraCalibration:
    dist = {"pinhole": rng.normal(scale=0.05, size=5), "rational": rng.normal(scale=0.05, size=8),
            "fisheye": rng.normal(scale=0.02, size=4)}[model]
    return CameraCalibration(K, dist, (640, 480), model=model, rms_px=0.21, per_view_rms_px=(0.18, 0.25, 0.2),
                             std_intrinsics={"fx": 0.8, "fy": 0.7, "cx": 0.5, "cy": 0.4},
                             board={"kind": "charuco", "cols": 7, "rows": 5, "square_length_m": 0.03,
                                    "marker_length_m": 0.021, "dictionary": "DICT_6X6_250", "legacy": False},
                             date="2026-12-17T10:00:00Z", device="opencv:0", meta={"views": 25, "note": "x"})


@pytest.mark.parametrize("suffix", [".json", ".yaml", ".xml"])
@pytest.mark.parametrize("model", ["pinhole", "rational", "fisheye"])
def test_round_trip(tmp_path, suffix, model):
    calib = _full(np.random.default_rng(1), model)
    back = load_calibration(save_calibration(tmp_path / f"cam{suffix}", calib))
    assert np.array_equal(back.K, calib.K) and np.array_equal(back.dist, calib.dist)
    for key in ("size", "model", "rms_px", "per_view_rms_px", "std_intrinsics", "board", "date", "device", "meta"):
        assert getattr(back, key) == getattr(calib, key), key
    assert back.source == str(tmp_path / f"cam{suffix}")


def test_reads_opencv_samples_yaml(tmp_path):
    """A file as OpenCV's calibration sample writes it (FileStorage names, written by cv2.FileStorage)."""
    path = tmp_path / "out_camera_data.yml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("calibration_time", "Thu Dec 17 10:00:00 2026")
    fs.write("nr_of_frames", 25)
    fs.write("image_width", 1280)
    fs.write("image_height", 720)
    fs.write("board_width", 9)
    fs.write("board_height", 6)
    fs.write("square_size", 25.0)
    fs.write("fix_aspect_ratio", 1.0)
    fs.write("flags", 0)
    fs.write("fisheye_model", 0)
    fs.write("camera_matrix", np.array([[1000.0, 0, 640.5], [0, 1001.0, 359.2], [0, 0, 1]]))
    fs.write("distortion_coefficients", np.array([[-0.1], [0.05], [0.0], [0.0], [0.01]]))
    fs.write("avg_reprojection_error", 0.33)
    fs.write("per_view_reprojection_errors", np.array([[0.3], [0.36]], dtype=np.float32))
    fs.write("extrinsic_parameters", np.zeros((2, 6)))
    fs.release()
    c = load_calibration(path)
    assert c.size == (1280, 720) and c.K[0, 0] == 1000.0 and c.dist.tolist() == [-0.1, 0.05, 0.0, 0.0, 0.01]
    assert c.rms_px == pytest.approx(0.33) and c.per_view_rms_px == pytest.approx((0.3, 0.36))
    assert c.model == "pinhole" and c.date == "Thu Dec 17 10:00:00 2026"


def test_opencv_reads_what_we_write(tmp_path):
    calib = _full(np.random.default_rng(2))
    fs = cv2.FileStorage(str(save_calibration(tmp_path / "c.yaml", calib)), cv2.FILE_STORAGE_READ)
    assert np.array_equal(fs.getNode("camera_matrix").mat(), calib.K)
    assert np.array_equal(fs.getNode("distortion_coefficients").mat().ravel(), calib.dist)
    assert fs.getNode("avg_reprojection_error").real() == pytest.approx(0.21)
    assert int(fs.getNode("image_width").real()) == 640
    fs.release()


def test_older_json_names(tmp_path):
    path = tmp_path / "old.json"
    path.write_text(json.dumps({"K": K.tolist(), "dist": [0.1, 0, 0, 0], "image_size": [640, 480], "rms": 0.4}))
    c = load_calibration(path)
    assert c.rms_px == 0.4 and c.dist.size == 4 and c.model == "pinhole"


def test_never_silently_overwritten(tmp_path):
    a, b = _full(np.random.default_rng(3)), _full(np.random.default_rng(4))
    path = save_calibration(tmp_path / "c.json", a)
    with pytest.raises(FileExistsRefused):
        save_calibration(path, b)
    save_calibration(path, b, overwrite=True)
    assert np.array_equal(load_calibration(path).dist, b.dist)
    old = calibration_from_dict(json.loads((tmp_path / "c.json.bak").read_text()), "c.json.bak")
    assert np.array_equal(old.dist, a.dist)


@pytest.mark.parametrize("seed", range(3))
def test_project_and_undistort_match_opencv(seed):
    rng = np.random.default_rng(seed)
    pts = np.column_stack([rng.uniform(-0.3, 0.3, (50, 2)), rng.uniform(0.5, 1.5, 50)])
    for model in ("pinhole", "rational", "fisheye"):
        c = _full(rng, model)
        px = c.project(pts)
        if model == "fisheye":
            ref = cv2.fisheye.projectPoints(pts.reshape(-1, 1, 3), np.zeros((3, 1)), np.zeros((3, 1)), c.K, c.dist)[0]
        else:
            ref = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), c.K, c.dist)[0]
        assert np.allclose(px, ref.reshape(-1, 2), atol=1e-9)
        assert np.allclose(c.undistort_points(px), pts[:, :2] / pts[:, 2:], atol=1e-7), model


def test_scaled_to_keeps_pixel_centres():
    c = _full(np.random.default_rng(5))
    half = c.scaled_to((320, 240))
    # A point's pixel scales about the pixel edges: (u + 0.5) / 2 - 0.5.
    pts = np.array([[0.1, -0.05, 1.0], [-0.2, 0.1, 0.8]])
    assert np.allclose(half.project(pts), (c.project(pts) + 0.5) / 2 - 0.5, atol=1e-9)
    assert half.std_intrinsics["fx"] == pytest.approx(0.4)
    with pytest.raises(CalibrationError, match="aspect ratio"):
        c.scaled_to((640, 360))


GOOD = {"camera_matrix": K.tolist(), "distortion_coefficients": [0.1, -0.05, 0, 0, 0], "image_width": 640,
        "image_height": 480}


BAD = [
    ({"distortion_coefficients": [1e308, 0, 0, 0, 0]}, "distortion_coefficients"),
    ({"distortion_coefficients": [0.1, float("nan"), 0, 0, 0]}, "distortion_coefficients"),
    ({"distortion_coefficients": [0.1, 0, 0, 0, 0, 0, 0]}, "distortion_coefficients"),
    ({"camera_matrix": [[612, 0, -5000], [0, 605, 243], [0, 0, 1]]}, "cx"),
    ({"camera_matrix": [[612, 0, 318], [0, 605, 5000], [0, 0, 1]]}, "cy"),
    ({"camera_matrix": [[-612, 0, 318], [0, 605, 243], [0, 0, 1]]}, "fx"),
    ({"camera_matrix": [[612, 0, 318], [0, 2e6, 243], [0, 0, 1]]}, "fy"),
    ({"rms_px": -1}, "rms_px"),
    ({"image_width": 640.5}, "image_width"),
    ({"image_height": 0}, "image_height"),
    ({"image_width": 10 ** 9}, "image_width"),
]
#: Values only JSON can hold (FileStorage has no booleans, and strings where numbers belong are
#: what a hand-edited JSON file gets).
BAD_JSON_ONLY = [
    ({"camera_matrix": [[612, 0, 318], [0, 605, 243]]}, "camera_matrix"),
    ({"camera_matrix": "abc"}, "camera_matrix"),
    ({"rms": "abc"}, "rms"),
    ({"rms_px": True}, "rms_px"),
    ({"per_view_rms_px": [0.2, "x"]}, "per_view_rms_px"),
    ({"model": "kannala"}, "model"),
    ({"model": "fisheye"}, "distortion_coefficients"),
    ({"std_intrinsics": {"fx": 1}}, "std_intrinsics"),
]


def _check_refused(path, key):
    with pytest.raises(CalibrationError) as err:
        load_calibration(path)
    message = str(err.value)
    assert "\n" not in message and str(path) in message and key in message, message


@pytest.mark.parametrize("change, key", BAD + BAD_JSON_ONLY)
def test_impossible_json_values_name_file_and_key(tmp_path, change, key):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps({**GOOD, **change}))
    _check_refused(path, key)


@pytest.mark.parametrize("change, key", BAD)
def test_impossible_yaml_values_name_file_and_key(tmp_path, change, key):
    path = tmp_path / "bad.yaml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for k, v in {**GOOD, **change}.items():
        fs.write(k, np.asarray(v, dtype=np.float64) if isinstance(v, list) else v)
    fs.release()
    _check_refused(path, key)


def test_unreadable_files(tmp_path):
    (tmp_path / "a.json").write_text("{not json")
    (tmp_path / "deep.json").write_text("[" * 200000 + "]" * 200000)
    (tmp_path / "c.yaml").write_text("%YAML:1.0\n: : :\n")
    (tmp_path / "d.txt").write_text("")
    for name in ("a.json", "deep.json", "c.yaml", "d.txt", "missing.json"):
        with pytest.raises(CalibrationError, match=name):
            load_calibration(tmp_path / name)
    with pytest.raises(CalibrationError, match="image width"):
        calibration_from_dict({"camera_matrix": K.tolist(), "distortion_coefficients": [0] * 5}, "x.json")


@pytest.mark.parametrize("name, content, message", [
    ("bad.json", "{not json", "not valid JSON"),
    ("list.json", "[1, 2, 3]", "expected a JSON object"),
    ("nok.json", json.dumps({"distortion_coefficients": [0, 0, 0, 0, 0], "image_width": 640,
                             "image_height": 480}), "no camera matrix"),
    ("badk.json", json.dumps({"camera_matrix": [[1, 2], [3, 4]], "distortion_coefficients": [0] * 5,
                              "image_width": 640, "image_height": 480}), "3x3"),
    ("negf.json", json.dumps({"camera_matrix": [[-600, 0, 320], [0, 600, 240], [0, 0, 1]],
                              "distortion_coefficients": [0] * 5, "image_width": 640, "image_height": 480}),
     "fx = -600"),
    ("dist3.json", json.dumps({"camera_matrix": [[600, 0, 320], [0, 600, 240], [0, 0, 1]],
                               "distortion_coefficients": [0, 0, 0], "image_width": 640, "image_height": 480}),
     "4 or 5 coefficients"),
    ("text.json", json.dumps({"camera_matrix": "eye", "distortion_coefficients": [0] * 5, "image_width": 640,
                              "image_height": 480}), "camera_matrix"),
    ("size.json", json.dumps({"camera_matrix": [[600, 0, 320], [0, 600, 240], [0, 0, 1]],
                              "distortion_coefficients": [0] * 5, "image_width": 640.5, "image_height": 480}),
     "whole number"),
    ("garbage.yaml", "%YAML:1.0\n---\ncamera_matrix: [unclosed\n", "YAML/XML|could not be opened|no camera"),
    ("empty.yaml", "%YAML:1.0\n---\nfoo: 1\n", "no camera matrix"),
    ("cam.txt", "whatever", "unknown format"),
])
def test_bad_files_say_what_is_wrong(tmp_path, name, content, message):
    path = tmp_path / name
    path.write_text(content)
    with pytest.raises(CalibrationError, match=message):
        load_calibration(path)
