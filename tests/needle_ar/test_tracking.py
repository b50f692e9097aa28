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


@pytest.mark.parametrize("seed,centre,tilt,axis,spin", [
    (0, (0.0, 0.0, 0.045), 40, 20, 0), (1, (0.008, -0.005, 0.04), 35, 110, 40),
    (2, (-0.01, 0.004, 0.055), 50, 250, -30), (3, (0.004, 0.006, 0.035), 30, 300, 80)])
def test_ours_centre_line_fit_is_accurate(seed, centre, tilt, axis, spin):
    T = needle_pose(np.array(centre), tilt, axis, spin)
    c_ours, n_ours, best = _errors("ours", T, seed)
    c_paper, _, _ = _errors("paper", T, seed)
    assert best < 1.5  # one candidate has the normal
    assert c_ours < 0.3 and c_ours < c_paper
