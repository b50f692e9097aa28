"""A pose that leans on the track is marked and counted as such, and a pose at the wrong depth is caught by the
wire's width (synthetic images drawn by OpenCV's projection, independent of the simulator)."""

import dataclasses
import math
from types import SimpleNamespace

import numpy as np
from scipy.spatial.transform import Rotation

from surgapp.vision.calibration import CameraCalibration
from surgapp.vision.circle_pose import CirclePose
from surgapp_needle_ar import disambiguation as dis
from surgapp_needle_ar.ellipse import Lens, fit_centre_line
from surgapp_needle_ar.evaluation import Evaluation
from surgapp_needle_ar.segmentation import Thresholds, segment
from surgapp_needle_ar.tracking import NeedleTracker
from tests.needle_ar.synthetic import DIST, K, SIZE, draw, needle_pose

NEEDLE = dis.NeedleGeometry(0.0085, 0.001, math.pi)
LENS = Lens(CameraCalibration(K=K, dist=DIST, size=SIZE))


def test_width_scale_is_one_at_the_true_depth_and_the_depth_ratio_elsewhere():
    """The seen wire over the wire a pose predicts: ~1 for the true pose; the same circle scaled 1.6x farther
    away (it projects to the same ellipse shape, larger radius aside) predicts a wire 1.6x thinner."""
    T = needle_pose(np.array([0.004, -0.003, 0.045]), 35, 60)
    seg = segment(draw(T, seed=2), Thresholds(), (0, 0, *SIZE))
    fit = fit_centre_line(LENS, seg.pixels)
    truth = CirclePose(T[:3, 3], -T[:3, 2], NEEDLE.radius)
    far = dataclasses.replace(truth, center=truth.center * 1.6, radius=NEEDLE.radius * 1.6)
    s_true = dis.width_scale(fit, truth, LENS.K, NEEDLE, LENS.project)
    s_far = dis.width_scale(fit, far, LENS.K, NEEDLE, LENS.project)
    assert 0.8 < s_true < 1.25
    assert abs(s_far / s_true - 1.6) < 0.1


def test_a_cut_arc_after_a_track_is_marked_predicted_and_counted():
    """Whole arcs start a track (measured poses); then only 110 degrees of the wire are drawn (the rest under
    tissue): the poses lean on the track's prediction and say so, and the evaluation counts them apart."""
    T = needle_pose(np.array([0.002, 0.001, 0.045]), 30, 40)
    tracker = NeedleTracker("ours", LENS, SIZE, NEEDLE, Thresholds())
    ev = Evaluation()
    truth = SimpleNamespace(T_cam_needle=T, visible_fraction=1.0)
    results = []
    for k in range(12):
        arc = 180.0 if k < 6 else 110.0
        r = tracker.process(draw(T, arc_deg=arc, seed=k), stamp=k / 30)
        results.append(r)
        ev.add(sequence="s", frame=k, stamp=k / 30, method="ours", result=r, truth=truth)
    assert all(r.pose is not None and not r.predicted for r in results[1:6])
    cut = [r for r in results[6:] if r.pose is not None]
    assert len(cut) >= 4 and all(r.predicted for r in cut)
    tk = ev.tracking("ours", "s")
    n_pred = sum(r.predicted for r in results)
    assert math.isclose(tk["predicted_pct"], 100 * n_pred / 12)
    assert tk["measured_visible_pct"] < tk["tracked_visible_pct"]
    acc = ev.accuracy("ours")
    assert acc["predicted"]["frames"] == n_pred and acc["measured"]["frames"] + n_pred == acc["frames"]
    assert acc["predicted"]["median_center_mm"] < 1.0  # the needle holds still: the prediction is right


def test_a_pose_reported_as_the_prediction_itself_is_the_callers_own(monkeypatch):
    """A cut arc whose refinement returns the held prediction's own circle (as "prediction, not refined" does: here its
    fits are made to) is reported with arrays its receiver may write, the result's and the choice's: the prediction's
    come read-only out of the track's memo (``PoseTrack.predict``), and scipy's ``Rotation.apply`` refused them."""
    monkeypatch.setattr(NeedleTracker, "_cut_on_edges",
                        lambda self, start, fit, seg, pred, prior=None:
                        dataclasses.replace(pred.pose, radius=NEEDLE.radius))
    T = needle_pose(np.array([0.002, 0.001, 0.045]), 30, 40)
    tracker = NeedleTracker("ours", LENS, SIZE, NEEDLE, Thresholds())
    results = [tracker.process(draw(T, arc_deg=180.0 if k < 6 else 110.0, seed=k), stamp=k / 30) for k in range(9)]
    cut = [r for r in results[6:] if r.pose is not None]
    assert len(cut) == 3 and all(r.predicted for r in cut), [r.note for r in results[6:]]
    for r in cut:
        for pose in (r.pose, r.choice.pose):
            assert pose.center.flags.writeable and pose.normal.flags.writeable
        Rotation.from_rotvec([0.0, 0.0, 0.1]).apply(r.pose.normal)
