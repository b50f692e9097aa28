"""Which to believe when an edge-on band's image-only pose and a track disagree (plugins/surgapp_needle_ar/tracking.py,
``BAND_TRACK_D2``), against an independent ground truth: the ray-cast tube of tests/needle_ar/test_edge_on.py.  A
track from a whole arc 12 mm to the side of the edge-on band that follows: one frame interval later the band pose lies
beyond 3 sigma of the prediction, both stated covariances added (the band fixes the centre across the line of sight to
~1 mm), and is dropped; from three whole arcs 4.5 mm to the side it is kept (the prediction states the fed poses'
own error, not the filter's 0.4 mm).  A track from a whole arc 12 mm deeper and 16 deg turned: the band pose lies
within both stated uncertainties (the band's depth is its weak direction, stated ~5 mm) and is reported, as 0.3 s
later from either (a coasting prediction states tens of mm), as a band pose (edge-on, neither measured nor
predicted, not fed) whose truth lies within its stated 3 sigma.  Before ``BAND_TRACK_D2`` a drift table of the
predictions' errors by age dropped every band pose farther than 7.3 mm from a one-frame prediction.  The edge fit
(``edge_on``) is made to fail here (on this clean ray-cast band it poses the frame from the track itself): the band
pose is what the tracker falls back on where it fails (needle-sim: the gripper's gap, the folded legs)."""

from __future__ import annotations

import numpy as np

from surgapp.vision.circle_pose import plane_basis
from surgapp_needle_ar.circle_params import CHI2_5_3SIGMA
from surgapp_needle_ar.segmentation import Thresholds
from surgapp_needle_ar.tracking import NeedleTracker
from tests.needle_ar.test_edge_on import LENS, NEEDLE, SIZE, _image, _truth

BAND = (88.0, 0.0, (0.002, 0.001, 0.045), 21)  # edge-on: tilt deg, spin deg, centre m, noise seed
WHOLE = (72.0, 0.0, (0.002, 0.001, 0.057), 5)  # the track's whole arc: b/a 0.31, 12 mm deeper, 16 deg turned
ASIDE = (72.0, 0.0, (0.014, 0.001, 0.045), 5)  # ... or 12 mm to the side, 16 deg turned
NEAR = (72.0, 0.0, (0.0065, 0.001, 0.045), 5)  # ... or 4.5 mm to the side: the fed poses' p99 error (2.5 mm) and more


def _d2(pose, covariance, T) -> float:
    """The truth's squared Mahalanobis distance (5 dof) in the pose's stated covariance (centre, then the normal's
    small rotation about ``plane_basis(pose.normal)``'s u, v)."""
    n0 = pose.normal / np.linalg.norm(pose.normal)
    u, v = plane_basis(n0)
    nt = T[:3, 2] if T[:3, 2] @ n0 >= 0 else -T[:3, 2]
    w = np.cross(n0, nt)
    e = np.concatenate([pose.center - T[:3, 3], [w @ u, w @ v]])
    return float(e @ np.linalg.solve(covariance, e))


def _after_track(age_s: float, monkeypatch, whole: tuple = WHOLE, frames: int = 1):
    """A fresh tracker fed the ``whole`` arc in ``frames`` frames from 0 s (each with its own noise), then given the
    edge-on band ``age_s`` after the last, its edge fit failing."""
    import surgapp_needle_ar.tracking as tracking
    monkeypatch.setattr(tracking, "edge_on_pose", lambda *a, **k: None)
    tracker = NeedleTracker("ours", LENS, SIZE, NEEDLE, Thresholds())
    tilt, spin, center, noise = whole
    for k in range(frames):
        r = tracker.process(np.ascontiguousarray(_image(tilt, 3, spin, center, noise + k)), stamp=k / 30)
        assert r.pose is not None and r.source == "measured", r.note
        assert np.linalg.norm(r.pose.center - _truth(tilt, spin, center)[:3, 3]) < 1e-3
    tilt, spin, center, noise = BAND
    stamp = (frames - 1) / 30 + age_s
    return tracker, tracker.process(np.ascontiguousarray(_image(tilt, 3, spin, center, noise)), stamp=stamp)


def test_a_fresh_track_vetoes_a_band_pose_far_from_it(monkeypatch):
    """One frame interval after the whole arc 12 mm to the side the band pose is dropped."""
    _, r = _after_track(1 / 30, monkeypatch, ASIDE)
    assert r.pose is None and "from the band, off the track" in r.note, r.note


def test_a_fresh_track_within_the_band_poses_uncertainty_keeps_it(monkeypatch):
    """One frame interval after the whole arc 12 mm deeper (along the band pose's weak direction) the band pose is
    reported, within its stated 3 sigma of the truth (the track's prediction is 12 mm off)."""
    _, r = _after_track(1 / 30, monkeypatch)
    assert r.pose is not None and r.source == "band" and r.edge_on and not r.predicted, r.note
    assert _d2(r.pose, r.covariance, _truth(*BAND[:3])) < CHI2_5_3SIGMA


def test_a_track_as_uncertain_as_its_fed_poses_keeps_a_band_pose_near_it(monkeypatch):
    """An established track (three whole arcs) 4.5 mm to the side of the band: one frame interval later the band pose
    lies within 3 sigma of the prediction (d2 15.6) because the prediction states the fed poses' own error
    (``continuity.FED_FLOOR_*``: the filter's 0.4 mm alone, d2 21.1, dropped it), and it is right: within its stated
    3 sigma of the truth."""
    _, r = _after_track(1 / 30, monkeypatch, NEAR, frames=3)
    assert r.pose is not None and r.source == "band" and r.edge_on and not r.predicted, r.note
    assert _d2(r.pose, r.covariance, _truth(*BAND[:3])) < CHI2_5_3SIGMA


def test_a_coasting_track_no_longer_vetoes_a_band_pose(monkeypatch):
    """0.3 s later (no pose in between: the track coasts) the same band pose is reported: source "band", edge-on,
    not predicted, within its stated 3 sigma of the truth (the track's prediction is 12 mm off), and the track is
    not fed (its last pose stays the whole arc's)."""
    tracker, r = _after_track(0.3, monkeypatch)
    T = _truth(*BAND[:3])
    assert r.pose is not None and r.source == "band" and r.edge_on and not r.predicted, r.note
    assert _d2(r.pose, r.covariance, T) < CHI2_5_3SIGMA
    pred = tracker.hypotheses.predict(0.3 + 1 / 30)
    assert pred is not None and abs(pred.age_s - (0.3 + 1 / 30)) < 1e-9  # fed nothing since the whole arc
    assert np.linalg.norm(pred.pose.center - _truth(*WHOLE[:3])[:3, 3]) < 1e-3
