"""A cut arc's pose beyond the gate of the held prediction (the needle moved on while the tissue cut its arc) is
kept when the arc's own closed form agrees with it and it lies within the prediction's stated 3 sigma; not when neither
closed-form circle agrees, nor when the stated covariance puts it out of reach.  Truth: a needle moving at constant
velocity (4 mm and 1.5 mm in depth a frame, turning 2 deg a frame), its track fed the true whole-arc poses."""

import math

import numpy as np
from scipy.spatial.transform import Rotation

from surgapp.vision.calibration import CameraCalibration
from surgapp.vision.circle_pose import CirclePose
from surgapp_needle_ar import disambiguation as dis
from surgapp_needle_ar.circle_params import CHI2_5_3SIGMA
from surgapp_needle_ar.ellipse import Lens
from surgapp_needle_ar.segmentation import Thresholds
from surgapp_needle_ar.tracking import LATERAL, PREDICTED_GATE, NeedleTracker
from tests.needle_ar.synthetic import DIST, K, SIZE

NEEDLE = dis.NeedleGeometry(0.0085, 0.001, math.pi)
LENS = Lens(CameraCalibration(K=K, dist=DIST, size=SIZE))
N0 = np.array([0.0, 0.5, -1.0]) / math.hypot(0.5, 1.0)


def _truth(k: float) -> CirclePose:
    c = np.array([-0.02 + 0.004 * k, 0.002, 0.040 + 0.0015 * k])
    n = Rotation.from_rotvec(np.radians(2.0 * k) * np.array([0.0, 1.0, 0.0])).apply(N0)
    return CirclePose(c, n, NEEDLE.radius)


def _turned(pose: CirclePose, mm: float, deg: float) -> CirclePose:
    n = Rotation.from_rotvec(np.radians(deg) * np.array([1.0, 0.0, 0.0])).apply(pose.normal)
    return CirclePose(pose.center + [0.0, mm / 1e3, 0.0], n, pose.radius)


def _tracker_after_cut(frames: int = 6):
    """A tracker whose tracks followed 10 whole arcs; ``frames`` frames of cut arcs later (nothing fed): the held
    prediction and the needle's true pose."""
    tracker = NeedleTracker("ours", LENS, SIZE, NEEDLE, Thresholds())
    hyp = tracker.hypotheses
    for k in range(10):
        t = _truth(k)
        poses = (t, _turned(t, 0.0, 40.0))
        hyp.update(poses, np.array([0.0, 5.0]), k / 30, hyp.assign(poses, k / 30))
    k = 9 + frames
    return tracker, hyp.predict(k / 30, moving=False), _truth(k), k / 30


def test_a_cut_arc_the_closed_form_agrees_with_is_kept():
    tracker, held, truth, stamp = _tracker_after_cut()
    assert held.held and held.cost(truth, LATERAL) >= PREDICTED_GATE  # the capped gate alone refuses the needle
    circles = (_turned(truth, 1.5, 4.0), _turned(truth, 3.0, 45.0))  # a 150-deg arc's closed form: 1-3 mm, 4-16 deg
    assert tracker._near(truth, held, stamp, None, False, circles)


def test_not_when_no_circle_agrees_or_beyond_the_stated_reach():
    tracker, held, truth, stamp = _tracker_after_cut()
    far_circles = (_turned(truth, 6.0, 4.0), _turned(truth, 2.0, 30.0))  # neither within 3 mm and 10 deg
    assert not tracker._near(truth, held, stamp, None, False, far_circles)
    assert not tracker._near(truth, held, stamp, None, False, None)
    wrong = _turned(truth, 40.0, 0.0)  # where the needle cannot have gone since (40 mm across its motion)
    assert held.mahalanobis(wrong) > CHI2_5_3SIGMA
    assert not tracker._near(wrong, held, stamp, None, False, (wrong, _turned(wrong, 0.0, 40.0)))
