"""A thin whole arc (b/a < ``tracking.THIN_RATIO``) whose closed form the fresh track does not vouch for: posed on
the wire's edges with the learned width fixed, from the closed form and from the prediction (synthetic images
drawn by OpenCV's projection, independent of the tracker's model).  In needle-sim (seed 23, b/a 0.15-0.28) the
centre line's bins where the band folds lay 2-5 px off the wire's axis and the closed forms were 4-8 mm off in depth,
within the gate of a 1 mm prediction, and the folded centre line lay on its biased ellipse within the centre-line
check; here that bias is put into the closed form (its centres 10 % deeper on thin ellipses) and the centre-line
check relaxed to match, the image itself is unbiased."""

import dataclasses
import math

import numpy as np

from surgapp.vision.calibration import CameraCalibration
from surgapp.vision.circle_pose import normal_angle
from surgapp_needle_ar import disambiguation as dis
from surgapp_needle_ar import tracking
from surgapp_needle_ar.ellipse import Lens
from surgapp_needle_ar.segmentation import Thresholds
from surgapp_needle_ar.tracking import NeedleTracker
from tests.needle_ar.synthetic import DIST, K, SIZE, draw, needle_pose

NEEDLE = dis.NeedleGeometry(0.0085, 0.001, math.pi)
LENS = Lens(CameraCalibration(K=K, dist=DIST, size=SIZE))


def _deeper_when_thin(monkeypatch):
    closed_form = tracking.circle_poses

    def biased(ellipse, K, radius):
        poses = closed_form(ellipse, K, radius)
        if ellipse.b >= 0.3 * ellipse.a:
            return poses
        return tuple(dataclasses.replace(p, center=1.10 * p.center) for p in poses)
    monkeypatch.setattr(tracking, "circle_poses", biased)
    monkeypatch.setattr(tracking, "MAX_FIT_RMS_PX", 50.0)


def _track(frames):
    tracker = NeedleTracker("ours", LENS, SIZE, NEEDLE, Thresholds())
    out = []
    for k in range(frames):  # the plane tilting from 60 to 79 deg (b/a 0.50 -> 0.2) at 37 mm
        T = needle_pose(np.array([0.004, 0.002, 0.037]), 60.0 + 1.5 * k, 20.0, 0.0)
        r = tracker.process(draw(T, seed=k), stamp=k / 30)
        out.append((r, T))
    return out


def test_a_thin_arc_whose_closed_form_is_biased_is_posed_on_its_edges_with_the_width_fixed(monkeypatch):
    """Every thin arc is posed within 0.6 mm / 2 deg of the truth (the biased closed form lies within the gate: before,
    it was accepted as measured, 5.3 mm off), measured or, when the prediction's start fitted the edges better,
    reported as leaning on the track."""
    _deeper_when_thin(monkeypatch)
    thin = 0
    for k, (r, T) in enumerate(_track(14)):
        e = r.fit.ellipse
        if e.b >= 0.3 * e.a:
            continue
        thin += 1
        assert r.pose is not None, r.note
        assert 1e3 * np.linalg.norm(r.pose.center - T[:3, 3]) < 0.6, (k, e.b / e.a, r.note)
        assert math.degrees(normal_angle(r.pose.normal, T[:3, 2])) < 2.0, (k, e.b / e.a, r.note)
        assert r.predicted == (r.note == "thin arc, fitted from the track"), r.note
    assert thin >= 3
