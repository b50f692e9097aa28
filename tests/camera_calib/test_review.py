"""Dropping views after a run (review.recalibrate): the calibration repeated without them equals OpenCV's on the
remaining views; files, cumulative drops and bad requests."""

import json

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from surgapp.errors import ConfigError
from surgapp.vision.calibration import load_calibration
from surgapp_camera_calib.capture import View
from surgapp_camera_calib.review import recalibrate, write_views

K_TRUE = np.array([[605.0, 0, 321.0], [0, 603.5, 238.4], [0, 0, 1]])
DIST = np.array([-0.1, 0.05, 0, 0, 0])
SIZE = (640, 480)
BOARD = {"kind": "chessboard", "cols": 9, "rows": 6, "square_length_m": 0.025}
CONFIG = {"model": "pinhole", "reject_factor": 3.0, "min_views": 6}


def synthetic_views(n: int, seed: int, bad: int | None = None) -> list[View]:
    """Views of a 9 x 6 board through K_TRUE; view ``bad`` has 1.5 px of corner noise (a blurred frame)."""
    rng = np.random.default_rng(seed)
    i, j = np.meshgrid(np.arange(9), np.arange(6))
    obj = np.stack([i.ravel() * 0.025, j.ravel() * 0.025, np.zeros(54)], axis=1)
    out = []
    while len(out) < n:
        R = Rotation.from_euler("xyz", [*rng.uniform(-35, 35, 2), rng.uniform(-20, 20)], degrees=True).as_matrix()
        t = np.array([rng.uniform(-0.08, 0.08), rng.uniform(-0.06, 0.06), rng.uniform(0.35, 0.55)]) - R @ obj.mean(0)
        img = cv2.projectPoints(obj, cv2.Rodrigues(R)[0], t, K_TRUE, DIST)[0].reshape(-1, 2)
        img += rng.normal(scale=1.5 if len(out) == bad else 0.1, size=img.shape)
        if ((img > 0) & (img < np.array(SIZE) - 1)).all():
            out.append(View(10 * len(out), len(out) / 30, obj, img, np.arange(54)))
    return out


@pytest.fixture
def views_file(tmp_path):
    views = synthetic_views(12, seed=5, bad=4)
    return write_views(tmp_path, views, SIZE, BOARD, "test", CONFIG, {"frames": 120, "frames_with_board": 12,
                                                                       "coverage_pct": 70.0}), views


def test_dropping_a_view_repeats_the_calibration_without_it(views_file, tmp_path):
    path, views = views_file
    data = recalibrate(path, [2])
    assert data["views_dropped"] == [2] and data["views_used"] + data["views_rejected"] == 11
    assert data["views"][2]["dropped"] and not data["views"][2]["used"] and data["views"][2]["frame"] == 20
    assert data["frames"] == 120 and data["coverage_pct"] == 70.0
    # the oracle: OpenCV on the views left after the drop and the rejection
    used = [k for k, v in enumerate(data["views"]) if v["used"]]
    assert 2 not in used and 4 not in used  # the noisy view 4 is still rejected as an outlier
    rms, K, dist, *_ = cv2.calibrateCamera([views[k].object_points.astype(np.float32) for k in used],
                                           [views[k].image_points.astype(np.float32) for k in used], SIZE, None, None)
    assert np.allclose(data["K"], K, atol=1e-3) and abs(data["rms_px"] - rms) < 1e-4
    edited = load_calibration(tmp_path / "calibration-edited.json")
    assert np.allclose(edited.K, data["K"]) and edited.meta["dropped_frames"] == [20]
    assert load_calibration(tmp_path / "calibration-edited.yaml").size == SIZE
    # drops accumulate through the caller; an earlier edit is kept as .bak
    again = recalibrate(path, [2, 7])
    assert again["views_dropped"] == [2, 7] and not again["views"][7]["used"]
    assert json.loads((tmp_path / "calibration-edited.json.bak").read_text())["meta"]["dropped_frames"] == [20]
    # dropping nothing gives the run's own calibration again
    assert recalibrate(path, [])["views_dropped"] == []


def test_bad_drops_are_refused_with_one_line(views_file):
    path, _ = views_file
    with pytest.raises(ConfigError, match="view 12 does not exist; the run has views 0 to 11"):
        recalibrate(path, [12])
    with pytest.raises(ConfigError, match="leaves 5; at least 6 are needed"):
        recalibrate(path, range(7))
    path.write_text("{}")
    with pytest.raises(ConfigError, match="cannot read the calibration views"):
        recalibrate(path, [1])
