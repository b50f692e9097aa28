"""Tracking on synthetic views (pose against the true pose), single-marker flip rejection, covariance."""

import numpy as np

from surgapp.vision.errors import pose_error
from surgapp_dodecapen.pen_model import PenModel
from surgapp_dodecapen.tracking import PenTracker, TrackerSettings

from .synthetic import DIST, K, random_pose, true_pen, view


class _Image:
    """Stands in for an image: the tracker's detector is replaced by the synthetic view."""


def _tracker(pen, **kw):
    model = PenModel(pen.ids, pen.corners, 0.020, "DICT_4X4_50", pen.tip)
    return PenTracker(model, K, DIST, TrackerSettings(roi=False, **kw))


def _solve(tracker, ids, corners, prior=None):
    return tracker._pose(list(ids), list(corners), prior, None, False)


def test_pose_and_tip_against_truth():
    rng = np.random.default_rng(3)
    pen = true_pen(3)
    tracker = _tracker(pen)
    for distance in (0.15, 0.3, 0.5):
        T = random_pose(rng, distance)
        track = _solve(tracker, *view(pen, T, rng, sigma_px=0.05))
        e = pose_error(track.T, T)
        assert e.translation_mm < 0.15 * distance / 0.15 and e.rotation_deg < 0.3
        assert np.linalg.norm(track.tip - (T[:3, :3] @ pen.tip + T[:3, 3])) < 1e-3


def test_tip_covariance_matches_monte_carlo_errors():
    """With the true corner noise given, ~68 % of per-axis tip errors fall within one predicted sigma."""
    rng = np.random.default_rng(5)
    pen = true_pen(5)
    tracker = _tracker(pen, sigma_px=0.2)
    inside = []
    for _ in range(150):
        T = random_pose(rng, 0.3)
        track = _solve(tracker, *view(pen, T, rng, sigma_px=0.2))
        e = track.tip - (T[:3, :3] @ pen.tip + T[:3, 3])
        inside += list(np.abs(e) <= np.sqrt(np.diag(track.tip_covariance)))
    assert 0.6 < np.mean(inside) < 0.76, np.mean(inside)


def test_single_marker_flip_is_rejected_and_the_right_solution_kept():
    rng = np.random.default_rng(8)
    pen = true_pen(8)
    tracker = _tracker(pen)
    # one marker seen nearly head-on far away: its two IPPE solutions are close in reprojection error
    T = np.eye(4)
    T[:3, :3] = pen.T_body_marker[0][:3, :3].T @ np.diag([1.0, -1.0, -1.0])  # marker 0 faces the camera
    T[:3, 3] = [0.0, 0.0, 0.6] - T[:3, :3] @ pen.T_body_marker[0][:3, 3]
    ids, corners = view(pen, T, rng, sigma_px=0.3, max_oblique_deg=90)
    k = ids.index(0)
    track = _solve(tracker, [0], corners[[k]], prior=T)
    assert track.found and pose_error(track.T, T).rotation_deg < 10
    far = T.copy()
    far[:3, :3] = far[:3, :3] @ np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]])  # the previous pose 90 deg away
    rejected = _solve(tracker, [0], corners[[k]], prior=far)
    assert not rejected.found and "flips" in rejected.reason
