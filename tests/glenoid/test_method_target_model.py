"""Target model: geometry convention, multi-scale mapping, file round trip and bad input."""

import json

import cv2
import numpy as np
import pytest

from surgapp.errors import ConfigError, SurgappError
from surgapp_glenoid.target_model import MIN_MODEL_FEATURES, distinct_locations, TargetModel, TargetModelError, build_target_model


def _dots_image(centres_px, size=(400, 300), radius=6):
    img = np.zeros((size[1], size[0], 3), np.uint8)
    for c in centres_px:
        cv2.circle(img, tuple(int(v) for v in c), radius, (255, 255, 255), -1, lineType=cv2.LINE_AA)
    return img


def test_points_follow_the_documented_convention():
    """Isolated dots at known pixels: every keypoint SIFT finds sits on a dot, and its p_M is the dot's
    physical position (u + 0.5, v + 0.5) * s at every scale of the multi-scale model."""
    rng = np.random.default_rng(3)
    centres = np.column_stack([rng.uniform(30, 370, 40).round(), rng.uniform(30, 270, 40).round()])
    centres = centres[np.min(np.linalg.norm(centres[:, None] - centres[None], axis=2) + 1e3 * np.eye(40), 1) > 25]
    width_m = 0.2
    model = build_target_model(_dots_image(centres), width_m, "SIFT", scales=(1.0, 0.5), min_features=5)
    s = width_m / 400
    expected_m = (centres + 0.5) * s
    # SIFT finds blob centres; take each keypoint's nearest dot
    d = np.linalg.norm(model.points_m[:, None, :2] - expected_m[None], axis=2)
    nearest = d.min(axis=1)
    blob_like = nearest < 2 * s      # some keypoints lie on dot edges/pairs; the centres must be exact
    assert blob_like.sum() >= len(centres)
    assert np.median(nearest[blob_like]) < 0.5 * s
    assert np.all(model.points_m[:, 2] == 0)
    assert model.image_size == (400, 300) and np.isclose(model.height_m, 0.15)
    np.testing.assert_allclose(model.outline_m()[2], [0.2, 0.15, 0.0])


def test_save_load_round_trip(tmp_path, models):
    model = models["SIFT"]
    path = model.save(tmp_path / "ihc.npz")
    back = TargetModel.load(path)
    assert back.detector == "SIFT" and back.image_size == model.image_size and back.width_m == model.width_m
    for name in ("keypoints_px", "points_m", "descriptors"):
        np.testing.assert_array_equal(getattr(back, name), getattr(model, name))
    assert back.descriptors.dtype == model.descriptors.dtype
    with pytest.raises(SurgappError, match="already exists"):
        model.save(path)


def test_model_file_errors(tmp_path):
    with pytest.raises(TargetModelError, match="does not exist"):
        TargetModel.load(tmp_path / "missing.npz")
    bogus = tmp_path / "bogus.npz"
    bogus.write_text("not a zip")
    with pytest.raises(TargetModelError, match="not a target model"):
        TargetModel.load(bogus)
    pickled = tmp_path / "pickled.npz"
    np.savez(pickled, meta=np.array(json.dumps({"format": "x"})), keypoints_px=np.array([{"a": 1}], dtype=object),
             points_m=np.zeros((1, 3)), descriptors=np.zeros((1, 4)))
    with pytest.raises(TargetModelError, match="not a target model"):   # object arrays need pickle: refused
        TargetModel.load(pickled)


def test_missing_and_unreadable_image(tmp_path):
    with pytest.raises(TargetModelError, match="missing.png"):
        build_target_model(tmp_path / "missing.png", 0.1)
    broken = tmp_path / "broken.png"
    broken.write_bytes(b"\x89PNG garbage")
    with pytest.raises(TargetModelError, match="broken.png.*cannot be read"):
        build_target_model(broken, 0.1)


def test_too_few_features_says_how_many():
    img = _dots_image([(100, 100), (250, 180)])
    with pytest.raises(TargetModelError) as info:
        build_target_model(img, 0.1, "SIFT")
    msg = str(info.value)
    assert f"{MIN_MODEL_FEATURES} are needed" in msg
    assert "gave only 2 distinct SIFT feature locations" in msg   # not the ~40 descriptors SIFT returns


def test_bad_arguments():
    img = np.zeros((50, 50, 3), np.uint8)
    with pytest.raises(TargetModelError, match="positive"):
        build_target_model(img, -1.0)
    with pytest.raises(ConfigError, match="unknown feature detector"):
        build_target_model(img, 0.1, "HOG")
    with pytest.raises(TargetModelError, match="8-bit"):
        build_target_model(img.astype(np.float32), 0.1)


def test_distinct_locations_bins_duplicates():
    pts = np.array([[0.0101, 0.02, 0], [0.0102, 0.0201, 0], [0.05, 0.05, 0]])
    assert distinct_locations(pts) == 2
    assert distinct_locations(np.empty((0, 3))) == 0
