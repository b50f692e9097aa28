"""The tracker's checks on a pose (``tracking.NeedleTracker._ours``): a whole arc whose centre line lies off its
closed form's circle is judged by the wire's edges instead of being refused (synthetic images drawn by OpenCV's
projection, independent of the tracker's own model)."""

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


def _track(frames, tilt, spin, z=0.035):
    tracker = NeedleTracker("ours", LENS, SIZE, NEEDLE, Thresholds())
    out = []
    for k in range(frames):
        T = needle_pose(np.array([0.002, 0.001 + 0.0002 * k, z]), tilt, 20.0, spin)
        out.append((tracker.process(draw(T, seed=k), stamp=k / 30), T))
    return out


def test_a_whole_arc_off_its_centre_line_is_judged_by_its_edges(monkeypatch):
    """With the centre-line check made impossible to pass (0.01 px), every whole arc's closed form fails it, as
    the thin ellipses' folded centre lines did in needle-sim; refined on the wire's edges the poses are measured
    (not predicted) within 0.5 mm / 2 deg of the truth, their edges within ``EDGE_RMS_PX``."""
    monkeypatch.setattr(tracking, "MAX_FIT_RMS_PX", 0.01)
    monkeypatch.setattr(tracking, "EDGE_LEARN", 0)  # no whole arc refined on its edges for learning the width
    monkeypatch.setattr(tracking, "EDGE_EVERY", 10 ** 6)
    for tilt, spin in ((40.0, 0.0), (70.0, 180.0)):
        for r, T in _track(5, tilt, spin):
            assert r.pose is not None and not r.predicted, r.note
            assert r.note == "", r.note
            assert 1e3 * np.linalg.norm(r.pose.center - T[:3, 3]) < 0.5
            assert math.degrees(normal_angle(r.pose.normal, T[:3, 2])) < 2.0


def test_without_edges_such_an_arc_is_still_refused(monkeypatch):
    """The same arcs with the wire's edges unmeasurable (the edge fit finds none): refused as off the circle, not
    posed from the closed form the centre line disagrees with."""
    monkeypatch.setattr(tracking, "MAX_FIT_RMS_PX", 0.01)
    monkeypatch.setattr(tracking, "EDGE_LEARN", 0)
    monkeypatch.setattr(tracking, "EDGE_EVERY", 10 ** 6)
    monkeypatch.setattr(tracking, "edge_pose", lambda *a, **k: None)
    out = _track(3, 40.0, 0.0)
    assert all(r.pose is None and r.note == "off the circle" for r, _ in out), [r.note for r, _ in out]
