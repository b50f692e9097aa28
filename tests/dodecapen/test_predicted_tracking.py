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


def _distort(img: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """The pinhole render as a lens with ``dist`` sees it: each output pixel looks up where its undistorted ray
    falls in the pinhole image."""
    import cv2
    h, w = img.shape[:2]
    grid = np.stack(np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64)), axis=-1)
    und = cv2.undistortPoints(grid.reshape(-1, 1, 2), K, dist, P=K).reshape(h, w, 2).astype(np.float32)
    return cv2.remap(img, und[..., 0], und[..., 1], cv2.INTER_LINEAR, borderValue=(215, 215, 215))


def test_followed_pen_through_a_distorting_lens_stays_on_the_true_pose():
    """The predicted fit undistorts its edge points through the camera's lens: with a barrel
    lens, the followed frames' poses against the truth, and against detecting every frame."""
    dist = np.array([-0.12, 0.06, 0.0008, -0.0005, 0.0])
    model = _model()
    fast = PenTracker(model, K, dist)
    detecting = PenTracker(model, K, dist, TrackerSettings(predict=False))
    predicted, errors = [], {"fast": [], "detecting": []}
    for k, T in enumerate(_poses(10, 0.25, 5)):
        T[:3, 3] += [0.07, 0.03, 0.0]  # off the axis, where the lens bends the markers' edges (~250 px out)
        img = _distort(render(model, T), dist)
        a, b = fast(img), detecting(img)
        assert a.found and b.found
        if k >= 2:
            predicted.append(a.predicted)
            errors["fast"].append(pose_error(a.T, T).translation_mm)
            errors["detecting"].append(pose_error(b.T, T).translation_mm)
    assert np.mean(predicted) >= 0.6, predicted
    assert np.median(errors["fast"]) < 0.3, errors  # the lens ignored: 5-9 mm
    assert np.mean(errors["fast"]) <= 1.3 * np.mean(errors["detecting"]) + 0.05, errors
