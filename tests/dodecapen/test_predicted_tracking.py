"""Tracking without detection while the pen is followed: the model's markers fitted where the pose predicted
from the last two projects them, against the true poses of exactly rendered frames (``synthetic.render``), and
what must send it back to detection (a prediction in the wrong place, a marker that is not the model's)."""

import numpy as np
from scipy.spatial.transform import Rotation

from surgapp.vision.errors import pose_error
from surgapp_dodecapen.pen_model import PenModel
from surgapp_dodecapen.tracking import PenTracker, TrackerSettings

from .synthetic import K, render, true_pen

DIST = np.zeros(5)


def _model(seed=4):
    pen = true_pen(seed)
    return PenModel(pen.ids, pen.corners, 0.020, "DICT_4X4_50", pen.tip)


def _poses(n, distance, seed):
    """A turning, drifting pen: constant angular velocity (90 deg/s at 30 fps) plus a slow sideways drift."""
    rng = np.random.default_rng(seed)
    R0 = Rotation.random(random_state=seed)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    out = []
    for k in range(n):
        T = np.eye(4)
        T[:3, :3] = (Rotation.from_rotvec(axis * np.radians(3.0) * k) * R0).as_matrix()
        T[:3, 3] = [0.01 * np.sin(0.2 * k), 0.004 * k, distance]
        out.append(T)
    return out


def test_followed_pen_is_fitted_without_detection_as_well_as_by_detecting():
    """These renders' marker outlines are aliased (a nearest-neighbour mask): some frames fit to 0.5-1 px RMS,
    which the predicted fit refuses (``predict_max_rms_px``) and detection then takes."""
    model = _model()
    fast = PenTracker(model, K, DIST)
    detecting = PenTracker(model, K, DIST, TrackerSettings(predict=False))
    predicted, errors = [], {"fast": [], "detecting": []}
    for distance, seed in ((0.2, 1), (0.3, 2), (0.3, 6)):
        fast.reset(), detecting.reset()
        for k, T in enumerate(_poses(10, distance, seed)):
            img = render(model, T)
            a, b = fast(img), detecting(img)
            assert a.found and b.found and not b.predicted
            if k < 2:
                assert not a.predicted  # no velocity yet: detected
            else:
                predicted.append(a.predicted)
            for name, t in (("fast", a), ("detecting", b)):
                errors[name].append(pose_error(t.T, T).translation_mm)
            assert a.tip_covariance is not None and np.all(np.linalg.eigvalsh(a.tip_covariance) > 0)
    assert np.mean(predicted) >= 0.6, predicted
    assert np.mean(errors["fast"]) <= 1.3 * np.mean(errors["detecting"]) + 0.05, errors


def test_a_prediction_in_the_wrong_place_falls_back_to_detection():
    model = _model()
    tracker = PenTracker(model, K, DIST)
    poses = _poses(4, 0.3, 3)
    for T in poses[:3]:
        tracker(render(model, T))
    T = poses[3]
    n = model.normals()[0]
    turned = T.copy()  # the pen turned 72 deg about a face normal: a face of the same shape on every face
    turned[:3, :3] = T[:3, :3] @ Rotation.from_rotvec(n * np.radians(72)).as_matrix()
    track = tracker(render(model, T), prior=turned)
    assert track.found and not track.predicted
    e = pose_error(track.T, T)
    assert e.translation_mm < 0.5 and e.rotation_deg < 0.5


def test_markers_that_are_not_the_models_are_not_taken_for_it():
    """The pen's markers swapped for other ids (same layout, so the same edges where the prediction puts them):
    its bits fail, and detection finds none of the model's markers."""
    model = _model()
    other = PenModel(tuple(m + 20 for m in model.ids), model.corners, 0.020, "DICT_4X4_50", model.tip)
    poses = _poses(4, 0.3, 5)
    for given in (False, True):
        tracker = PenTracker(model, K, DIST, TrackerSettings(remeasure_every=1))
        for T in poses[:3]:
            assert tracker(render(model, T)).found
        track = tracker(render(other, poses[3]), prior=poses[3] if given else None)
        assert not track.found and not track.predicted
        assert tracker(render(model, poses[3]), prior=poses[3]).predicted  # the pen itself at that prior is
