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


def _errors(method, T, seed):
    tracker = NeedleTracker(method, LENS, SIZE, NEEDLE, Thresholds())
    r = tracker.process(draw(T, seed=seed), window=(0, 0, *SIZE), update=False)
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
        c_ours, n_ours, best = _errors("ours", T, seed)
        c_paper, _, _ = _errors("paper", T, seed)
        assert best < 1.5  # one candidate has the normal
        assert n_ours < 2.0 and c_ours < c_paper
        ours.append(c_ours)
    assert np.median(ours) < 0.35 and max(ours) < 0.8
