"""The edge-on band's image-only pose (plugins/surgapp_needle_ar/band_pose.py) against an independent ground
truth: the ray-cast 180-degree tube of tests/needle_ar/test_edge_on.py (sphere tracing, 3x3 rays a pixel),
its plane turned 86-90 degrees from facing the camera (the image a band, no ellipse to speak of).  With no
track at all the band must give the normal (the plane through the camera and the band) within a few degrees
and the centre within its stated covariance; the tracker, with no track, must report such frames as posed,
edge-on, as a band pose (``source`` "band": neither measured nor predicted), with that covariance, and feed
no track; with a track, a band pose that disagrees with it is dropped."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from surgapp.vision.circle_pose import CirclePose, normal_angle, plane_basis
from surgapp_needle_ar.band_pose import band_pose, prediction_cost
from surgapp_needle_ar.continuity import Prediction
from surgapp_needle_ar.evaluation import Evaluation
from surgapp_needle_ar.segmentation import Thresholds, segment
from surgapp_needle_ar.tracking import NeedleTracker
from tests.needle_ar.test_edge_on import LENS, NEEDLE, RHO, SIZE, _image, _truth

# (tilt deg, spin about the normal deg, centre m, noise seed): edge-on within 4 degrees, turned in its plane
CASES = [(88.0, 0.0, (0.002, 0.001, 0.045), 21), (86.0, 30.0, (-0.003, 0.002, 0.040), 22),
         (90.0, -40.0, (0.004, -0.002, 0.050), 23)]


def _errors(pose, covariance, T):
    """The pose's centre error (m, 3), its 5-vector error in the covariance's parameters and the normal's error
    (rad, as lines)."""
    n0 = pose.normal / np.linalg.norm(pose.normal)
    u, v = plane_basis(n0)
    nt = T[:3, 2] if T[:3, 2] @ n0 >= 0 else -T[:3, 2]
    w = np.cross(n0, nt)
    d = pose.center - T[:3, 3]
    return d, np.concatenate([d, [w @ u, w @ v]]), normal_angle(pose.normal, T[:3, 2])


@pytest.mark.parametrize("case", CASES)
def test_a_band_is_posed_from_the_image_alone_within_its_stated_uncertainty(case):
    """No prediction: the normal within 3 deg, the centre within 1 mm across the line of sight and 12 % of
    the distance along it (measured: 0.07-4.1 mm at 40-50 mm), the error inside the stated covariance's 99 %
    ellipsoid (5 dof: squared Mahalanobis distance < 15.1); the depth is the weakest direction stated."""
    tilt, spin, center, noise = case
    T = _truth(tilt, spin, center)
    seg = segment(_image(tilt, 3, spin, center, noise), Thresholds())
    bp = band_pose(seg.pixels, seg.box, LENS, NEEDLE, RHO)
    assert bp is not None
    d, e5, dn = _errors(bp.pose, bp.covariance, T)
    ray = bp.pose.center / np.linalg.norm(bp.pose.center)
    assert math.degrees(dn) < 3.0, math.degrees(dn)
    assert np.linalg.norm(d - (d @ ray) * ray) < 1e-3, d  # across the line of sight: the band fixes it
    assert abs(d @ ray) < 0.12 * np.linalg.norm(T[:3, 3]), d  # along it: the mask's width, weakly
    assert float(e5 @ np.linalg.solve(bp.covariance, e5)) < 15.1
    w, V = np.linalg.eigh(bp.covariance[:3, :3])
    assert abs(V[:, -1] @ ray) > 0.9


def test_a_whole_ellipse_is_no_band():
    """A needle 40 deg from facing the camera is an ellipse, not a band: no band pose."""
    seg = segment(_image(40.0, 3), Thresholds())
    assert band_pose(seg.pixels, seg.box, LENS, NEEDLE, RHO) is None


def test_the_tracker_poses_an_edge_on_band_without_a_track_as_a_band_pose_and_feeds_no_track():
    """A fresh tracker (no track) on each edge-on frame: it is posed from the band, flagged edge-on, labelled
    ``source`` "band" (neither measured nor predicted), with a 5x5 covariance; no track starts from it (the next
    frame has no prediction); ``Evaluation`` counts it tracked among the visible frames, but not without band
    poses, not measured, and reports its accuracy apart (``band``)."""
    ev = Evaluation()
    for k, (tilt, spin, center, noise) in enumerate(CASES[:2]):
        T = _truth(tilt, spin, center)
        tracker = NeedleTracker("ours", LENS, SIZE, NEEDLE, Thresholds())  # (its search window would cut the next)
        r = tracker.process(np.ascontiguousarray(_image(tilt, 3, spin, center, noise)), stamp=float(k))
        ev.add(sequence="free", frame=k, stamp=float(k), method="ours", result=r,
               truth=SimpleNamespace(T_cam_needle=T, visible_fraction=1.0))
        assert r.pose is not None and r.edge_on and r.source == "band" and not r.predicted, r.note
        assert r.covariance is not None and r.covariance.shape == (5, 5)
        assert np.linalg.norm(r.pose.center - T[:3, 3]) < 0.12 * np.linalg.norm(T[:3, 3])
        assert tracker.hypotheses.predict(k + 1 / 30) is None  # the band pose fed no track
    tk = ev.tracking("ours", "free")
    assert tk["tracked_visible_pct"] == 100.0 and tk["band_visible_pct"] == 100.0
    assert tk["tracked_visible_no_band_pct"] == 0.0 and tk["measured_visible_pct"] == 0.0
    acc = ev.accuracy("ours", "free")
    assert acc["band"]["frames"] == 2 and acc["measured"]["frames"] == 0 and acc["no_band"]["frames"] == 0


def test_a_band_pose_off_the_track_is_dropped():
    """A track from a whole arc (40 deg from facing the camera, measured), then 1/30 s later an edge-on band
    14 mm and ~50 deg away (CASES[2]): the band pose, right for its own image, disagrees with the track's
    prediction beyond the gate, so the frame is reported without a pose ("from the band, off the track"), the
    dropped band pose kept in the choice only."""
    tracker = NeedleTracker("ours", LENS, SIZE, NEEDLE, Thresholds())
    r = tracker.process(np.ascontiguousarray(_image(40.0, 3)), stamp=0.0)
    assert r.pose is not None and r.source == "measured", r.note
    tilt, spin, center, noise = CASES[2]
    r = tracker.process(np.ascontiguousarray(_image(tilt, 3, spin, center, noise)), stamp=1 / 30)
    assert r.pose is None and r.source == "" and "from the band, off the track" in r.note, r.note
    assert r.choice is not None and r.choice.reason == "band, dropped"
    T = _truth(tilt, spin, center)
    assert np.linalg.norm(r.choice.pose.center - T[:3, 3]) < 0.12 * np.linalg.norm(T[:3, 3])


def test_the_gate_adds_both_uncertainties():
    """``prediction_cost`` is the squared Mahalanobis distance with the band's covariance and the prediction's
    sigmas added: a prediction one combined sigma away along the band's weakest direction costs 1; the same
    offset costs more against a tighter prediction only through the added part (closed form)."""
    tilt, spin, center, noise = CASES[0]
    seg = segment(_image(tilt, 3, spin, center, noise), Thresholds())
    bp = band_pose(seg.pixels, seg.box, LENS, NEEDLE, RHO)
    w, V = np.linalg.eigh(bp.covariance[:3, :3])
    s_m, s_r = 0.002, math.radians(3.0)
    C = bp.covariance + np.diag([s_m ** 2] * 3 + [s_r ** 2] * 2)
    d = np.concatenate([V[:, -1], [0.0, 0.0]])
    step = 1.0 / math.sqrt(d @ np.linalg.solve(C, d))  # one combined sigma along it
    pred = Prediction(CirclePose(bp.pose.center + step * V[:, -1], bp.pose.normal, 0.0), s_m, s_r, 0.03)
    assert prediction_cost(bp, pred) == pytest.approx(1.0, rel=1e-9)
    far = Prediction(CirclePose(bp.pose.center + 3 * step * V[:, -1], bp.pose.normal, 0.0), s_m, s_r, 0.03)
    assert prediction_cost(bp, far) == pytest.approx(9.0, rel=1e-9)


def test_a_band_followed_from_the_last_frame_keeps_its_accuracy_and_its_uncertainty():
    """The next frame (the needle turned half a degree, spun 2 deg, moved 0.3 mm) from the last band pose: the
    short search (``followed`` 1) lands as near the truth as the full one and within its stated 99 % ellipsoid,
    and states at least the uncertainty the full search found (its circles' spread is kept)."""
    tilt, spin, center, noise = CASES[0]
    seg = segment(_image(tilt, 3, spin, center, noise), Thresholds())
    full = band_pose(seg.pixels, seg.box, LENS, NEEDLE, RHO)
    moved = (center[0] + 0.0003, center[1], center[2])
    T = _truth(tilt - 0.5, spin + 2.0, moved)
    seg = segment(_image(tilt - 0.5, 3, spin + 2.0, moved, noise + 10), Thresholds())
    followed = band_pose(seg.pixels, seg.box, LENS, NEEDLE, RHO, near=full)
    assert full.followed == 0 and followed is not None and followed.followed == 1
    d, e5, dn = _errors(followed.pose, followed.covariance, T)
    assert math.degrees(dn) < 3.0 and np.linalg.norm(d) < 0.12 * np.linalg.norm(T[:3, 3])
    assert float(e5 @ np.linalg.solve(followed.covariance, e5)) < 15.1
    for block in (np.s_[:3, :3], np.s_[3:, 3:]):  # the centre's (m^2) and the normal's (rad^2) apart
        assert np.trace(followed.spread[block]) >= np.trace(full.spread[block]) - 1e-15


def test_a_refused_whole_ellipse_is_not_searched_as_a_band(monkeypatch):
    """A whole arc 40 deg from facing the camera (b/a 0.77), refused by the gate (1/30 s after a track 15 mm
    nearer): not tried as a band (the band search of such an ellipse cost ~65 ms before it was refused), the
    frame discarded with the gate's note."""
    import surgapp_needle_ar.tracking as tracking
    calls = []
    monkeypatch.setattr(tracking, "band_pose", lambda *a, **k: calls.append(1))
    tracker = NeedleTracker("ours", LENS, SIZE, NEEDLE, Thresholds())
    r = tracker.process(np.ascontiguousarray(_image(40.0, 3)), stamp=0.0)
    assert r.pose is not None and r.source == "measured", r.note
    r = tracker.process(np.ascontiguousarray(_image(40.0, 3, 0.0, (0.002, 0.001, 0.060))), stamp=1 / 30)
    assert r.pose is None and r.note == "gate" and not r.edge_on, r.note
    assert not calls


@pytest.mark.parametrize("case, scale", [(CASES[0], 1.4), (CASES[1], 1.5), (CASES[2], 1.5)])
def test_a_band_thinner_than_the_learned_wire_as_a_mask_may_be_is_still_posed(case, scale):
    """The learned tube radius ``scale`` times the drawn one (a mask's width is 0.75-1.25 of the pose's predicted one,
    the threshold thinning the wire): the band's thinnest thickness 0.70-0.71 of the pose's wire, below 1 /
    ``MAX_WIDTH_RATIO`` (0.714), within ``MIN_WIDTH_RATIO`` (0.67, the tracker's wire-width check's).  Posed (before:
    refused, needle-sim seed 79's edge-on bands 0.9-5 mm off were), its normal within 3 deg, across the line of sight
    within 1.5 mm and the error inside the stated 99 % ellipsoid (measured: 0.6-2.0 deg, 0.2-1.0 mm, d2 0.2-2.8)."""
    tilt, spin, center, noise = case
    T = _truth(tilt, spin, center)
    seg = segment(_image(tilt, 3, spin, center, noise), Thresholds())
    bp = band_pose(seg.pixels, seg.box, LENS, NEEDLE, scale * RHO)
    assert bp is not None
    d, e5, dn = _errors(bp.pose, bp.covariance, T)
    ray = bp.pose.center / np.linalg.norm(bp.pose.center)
    assert math.degrees(dn) < 3.0, math.degrees(dn)
    assert np.linalg.norm(d - (d @ ray) * ray) < 1.5e-3, d
    assert float(e5 @ np.linalg.solve(bp.covariance, e5)) < 15.1
