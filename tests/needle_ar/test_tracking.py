"""Both methods on synthetic needle images drawn by OpenCV's projection (independent of the simulator)."""

import math

import numpy as np
import pytest

from surgapp.vision.calibration import CameraCalibration
from surgapp.vision.circle_pose import normal_angle
from surgapp_needle_ar.disambiguation import NeedleGeometry
from surgapp_needle_ar.ellipse import Lens
from surgapp_needle_ar.segmentation import Thresholds
from surgapp_needle_ar.tracking import NeedleTracker
from tests.needle_ar.synthetic import DIST, K, SIZE, draw, needle_pose

NEEDLE = NeedleGeometry(0.0085, 0.001, math.pi)
LENS = Lens(CameraCalibration(K=K, dist=DIST, size=SIZE))


def _errors(method, T, image):
    tracker = NeedleTracker(method, LENS, SIZE, NEEDLE, Thresholds())
    r = tracker.process(image, window=(0, 0, *SIZE), update=False)
    assert r.pose is not None
    best = min(normal_angle(p.normal, T[:3, 2]) for p in r.candidates)
    return (1e3 * np.linalg.norm(r.pose.center - T[:3, 3]), math.degrees(normal_angle(r.pose.normal, T[:3, 2])),
            math.degrees(best))


CASES = [(0, (0.0, 0.0, 0.045), 40, 20, 0), (1, (0.008, -0.005, 0.04), 35, 110, 40),
         (2, (-0.01, 0.004, 0.055), 50, 250, -30), (3, (0.004, 0.006, 0.035), 30, 300, 80),
         (4, (0.0, 0.0, 0.06), 20, 0, 0), (5, (0.01, 0.01, 0.05), 60, 45, 10)]


def test_ours_is_accurate_and_beats_the_paper():
    """Single frames (no temporal help): ours picks the right normal and its centre is better than the paper's
    every time; the median centre error over the cases is within the issue's 0.3 mm goal (+ margin)."""
    ours = []
    for seed, centre, tilt, axis, spin in CASES:
        T = needle_pose(np.array(centre), tilt, axis, spin)
        image = draw(T, seed=seed)
        c_ours, n_ours, best = _errors("ours", T, image)
        c_paper, _, _ = _errors("paper", T, image)
        assert best < 1.5  # one candidate has the normal
        assert n_ours < 2.0 and c_ours < c_paper
        ours.append(c_ours)
    assert np.median(ours) < 0.35 and max(ours) < 0.8


def test_refinement_keeps_a_short_arc_near_the_track():
    """A 100-degree arc with 0.3 px noise: the closed form drifts; refined with the last pose as prior (1 mm,
    3 degrees off the truth) the normal comes back near the truth, and the points still fit."""
    from surgapp.vision.circle_pose import CirclePose, circle_conic, circle_poses, conic_distances, fit_ellipse
    from surgapp_needle_ar.refine import refine
    from scipy.spatial.transform import Rotation
    T = needle_pose(np.array([0.003, -0.002, 0.05]), 45, 30)
    truth = CirclePose(T[:3, 3], -T[:3, 2], 0.0085)
    rng = np.random.default_rng(4)
    P = truth.points(np.radians(np.linspace(0, 100, 40)))
    px = P @ K.T
    px = px[:, :2] / px[:, 2:] + rng.normal(scale=0.3, size=(40, 2))
    poses = circle_poses(fit_ellipse(px), K, 0.0085)
    start = min(poses, key=lambda p: normal_angle(p.normal, truth.normal))
    prior = CirclePose(truth.center + [0.001, 0.0, 0.0],
                       Rotation.from_euler("x", 3, degrees=True).apply(truth.normal), 0.0085)
    out = refine(start, px, K, prior=prior)
    assert math.degrees(normal_angle(out.normal, truth.normal)) < 4.0
    assert np.linalg.norm(out.center - truth.center) < 0.0015
    assert np.sqrt(np.mean(conic_distances(circle_conic(out, K), px) ** 2)) < 0.6
