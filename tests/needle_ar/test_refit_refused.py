"""A whole arc refused while the track is fresh: its closed-form circles refined on the wire's edges with the learned
width fixed (``NeedleTracker._refit_refused``).  Needle-sim's thin and folded arcs give ellipses whose closed forms sit
4-18 mm too deep (seed 19's free 239 / 241: 7 mm, gate costs 45-48 against a prediction one frame old and 0.1 mm
off); the width fixes the depth the ellipse left weak.  The images are drawn by OpenCV's projection
(tests/needle_ar/synthetic.py), the closed forms' depth bias stubbed on the one frame (7 mm along their lines of sight:
beyond the gate, and off the seen centre line, so refused as 'off the circle'); the truth is the drawn pose."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from surgapp.vision.circle_pose import circle_poses, normal_angle
from surgapp_needle_ar import tracking
from surgapp_needle_ar.edges import EdgeFit
from surgapp_needle_ar.segmentation import Thresholds
from surgapp_needle_ar.tracking import NeedleTracker
from tests.needle_ar.synthetic import SIZE, draw, needle_pose
from tests.needle_ar.test_border_confirm import FPS, LENS, NEEDLE

TRACKED = 6  # whole arcs posed before the biased one


@pytest.fixture(autouse=True)
def _no_width_fixed_whole_arc(monkeypatch):
    """The refit is reached: ``NeedleTracker._whole_width_fixed`` (a whole arc's closed form the width-free edge fit
    missed, refined with the width fixed before the gate; tests/needle_ar/test_whole_width_fixed.py) finds nothing
    here, as where the wire's edges lie beyond its 8 px search or the closed form's width check refuses it.  Given
    these frames, it measures the biased closed forms' circles itself (7 mm: 0.02 mm off) before any refusal."""
    def not_refined(self, pose, fit, seg):
        self._edge_rms = None
        return pose
    monkeypatch.setattr(NeedleTracker, "_whole_width_fixed", not_refined)


def _truth(k: int, jump: float = 0.0) -> np.ndarray:
    """Frame ``k``: a needle 55 mm away moving 0.6 mm and 0.5 deg a frame (``jump``: that much farther away, m)."""
    return needle_pose(np.array([-0.004 + 0.0006 * k, 0.003, 0.055 + jump]), 35.0 + 0.5 * k, 30.0)


def _deeper(dz: float):
    """``circle_poses`` whose circles lie ``dz`` deeper along their lines of sight (as the folded ellipses')."""
    def poses(*args, **kwargs):
        return tuple(dataclasses.replace(p, center=p.center * (1.0 + dz / p.center[2])) for p in circle_poses(*args,
                                                                                                              **kwargs))
    return poses


def _run(monkeypatch, dz: float, jump: float = 0.0):
    """The tracker over ``TRACKED`` frames, then the frame with the closed forms ``dz`` too deep; its result, its
    truth and the needle's prediction before it."""
    tracker = NeedleTracker("ours", LENS, SIZE, NEEDLE, Thresholds(), fps=FPS)
    for k in range(TRACKED):
        r = tracker.process(draw(_truth(k), seed=k), stamp=k / FPS)
        assert r.pose is not None and r.source == "measured", (k, r.note)
    pred = tracker.hypotheses.predict(TRACKED / FPS)
    monkeypatch.setattr(tracking, "circle_poses", _deeper(dz))
    T = _truth(TRACKED, jump)
    r = tracker.process(draw(T, seed=TRACKED), stamp=TRACKED / FPS)
    return tracker, r, T, pred


def test_a_refused_whole_arc_is_refit_on_its_edges(monkeypatch):
    """Closed forms 7 mm too deep (refused before, no pose): the circle fitted on the wire's edges is within 1 mm /
    2 deg of the drawn truth (0.02 mm), reported as leaning on the track, and the tracks are not fed (the next
    prediction's last pose is still the frame before)."""
    tracker, r, T, pred = _run(monkeypatch, 0.007)
    assert min(pred.cost(c) for c in r.candidates) > tracking.GATE  # the closed forms beyond the gate
    assert r.pose is not None, r.note
    assert r.note == "off the circle, refit on its edges" and r.source == "predicted", r.note
    assert np.linalg.norm(r.pose.center - T[:3, 3]) < 1e-3
    assert math.degrees(normal_angle(r.pose.normal, T[:3, 2])) < 2.0
    after = tracker.hypotheses.predict((TRACKED + 1) / FPS)
    assert after.age_s == pytest.approx(2.0 / FPS)  # the last pose fed is still the frame before


def test_a_refit_beyond_the_gate_is_still_refused(monkeypatch):
    """The needle jumped 8 mm away from the camera in one frame (the gate's business: 8 of the prediction's sigmas):
    the edges fit its circle, but that lies beyond the gate of the prediction too, and the arc stays refused."""
    _, r, T, pred = _run(monkeypatch, 0.007, jump=0.008)
    assert r.pose is None and r.note == "off the circle", (r.note, r.source)


def test_an_arc_too_long_the_band_does_not_pose_is_refit_on_its_edges(monkeypatch):
    """An arc too long for the closed form (its centre line wrapped round the band: ``_cut`` stubbed to say so on the
    one frame) that neither the track's edge-on fit nor the band's own pose posed (both stubbed to fail; needle-sim
    seed 7's free 142, 97's 116-117: band poses 3-14 mm off stated too uncertain): with a fresh track the closed forms'
    refit on the wire's edges is the pose, within 1 mm / 2 deg of the drawn truth (before: 'arc too long, not
    posed')."""
    tracker = NeedleTracker("ours", LENS, SIZE, NEEDLE, Thresholds(), fps=FPS)
    for k in range(TRACKED):
        assert tracker.process(draw(_truth(k), seed=k), stamp=k / FPS).pose is not None
    monkeypatch.setattr(NeedleTracker, "_cut", lambda self, fit, seg: "arc too long")
    monkeypatch.setattr(tracking, "edge_on_pose", lambda *a, **k: None)
    monkeypatch.setattr(tracking, "band_pose", lambda *a, **k: None)
    T = _truth(TRACKED)
    r = tracker.process(draw(T, seed=TRACKED), stamp=TRACKED / FPS)
    assert r.pose is not None, r.note
    assert r.note == "arc too long, not posed, refit on its edges" and r.source == "predicted", r.note
    assert np.linalg.norm(r.pose.center - T[:3, 3]) < 1e-3
    assert math.degrees(normal_angle(r.pose.normal, T[:3, 2])) < 2.0


def test_a_refused_arc_whose_closed_forms_fit_nowhere_is_refit_from_the_track(monkeypatch):
    """Closed forms 25 mm too deep (a misfit ellipse's, as seed 83's free 250: 3.6 mm / 30 deg for the right circle's
    branch): no edge fit from them reaches the wire; the refit started from the fresh track's prediction does, within
    1 mm / 2 deg of the drawn truth, and its mirror's fit on the other branch is worse (before: no pose)."""
    tracker, r, T, pred = _run(monkeypatch, 0.025)
    assert r.pose is not None, r.note
    assert r.note.endswith(", refit on its edges") and r.source == "predicted", r.note
    assert np.linalg.norm(r.pose.center - T[:3, 3]) < 1e-3
    assert math.degrees(normal_angle(r.pose.normal, T[:3, 2])) < 2.0


ALIKE_PX = 0.2  # the edge RMS every refit start's fit is stubbed to: both branches fit the wire alike


def test_a_refit_the_other_branch_fits_as_well_is_refused(monkeypatch):
    """The image showing both branches alike (stubbed: every refit's edge fit counts, at the same ``ALIKE_PX`` RMS;
    the wrong branch's own closed form fit nowhere, 80 deg off): the track would only pick its own branch, so the
    refused arc stays refused, by the closed forms' refit (the other circle's fit as good) and by the refit from the
    track (its mirror's fit, on the other branch, as good).  Without those ties it is posed."""
    orig = NeedleTracker._refit_counted

    def alike(self, fit, seg, start):
        ef = orig(self, fit, seg, start)
        if ef is None:  # the start's own circle, as if its edges had fitted it
            ef = EdgeFit(pose=dataclasses.replace(start, radius=NEEDLE.radius), points=np.empty((0, 2)),
                         sides=np.empty(0), angles=np.empty(0), rms_px=ALIKE_PX, measured=0, kept=0)
        return dataclasses.replace(ef, rms_px=ALIKE_PX)

    monkeypatch.setattr(NeedleTracker, "_refit_counted", alike)
    _, r, T, pred = _run(monkeypatch, 0.007)
    assert r.pose is None and r.note == "off the circle", (r.note, r.source)


def test_a_refit_the_pairing_gives_the_other_track_is_refused(monkeypatch):
    """The other track's prediction the nearer to the refit (stubbed: during the refit the pairing,
    ``TwoHypotheses.assign``, gives the needle's track the other branch): the fit is the other track's reading, not
    the needle's, and the refused arc stays refused (both refits ask the pairing).  Without that check it is posed."""
    def swapped(method):
        def run(self, *args, **kwargs):
            hyp = self.hypotheses
            hyp.assign = lambda poses, stamp, cap=math.inf: (1, 0) if hyp.best == 0 else (0, 1)
            try:
                return method(self, *args, **kwargs)
            finally:
                del hyp.assign  # the pairing of the rest of the frame is the real one
        return run

    for name in ("_refit_refused", "_refit_from_track"):
        monkeypatch.setattr(NeedleTracker, name, swapped(getattr(NeedleTracker, name)))
    _, r, T, pred = _run(monkeypatch, 0.007)
    assert r.pose is None and r.note == "off the circle", (r.note, r.source)


@pytest.mark.parametrize("path", ["whole arc", "arc too long"])
def test_a_provisional_track_refits_nothing(monkeypatch, path):
    """A provisional track (``NeedleTracker._provisional``: started by a cut arc read from the image alone and fed
    nothing since; here its flag set on the tracker posed on the drawn frames) vouches for nothing, as for a cut arc's
    ends (``_from_ends``): a refused whole arc (the closed forms 7 mm too deep, refit within 1 mm otherwise) or an arc
    too long the band did not pose stays unposed (needle-sim seed 83's suturing 329: a provisional track 0.5 s old,
    its refit 4.6 mm / 30 deg off)."""
    tracker = NeedleTracker("ours", LENS, SIZE, NEEDLE, Thresholds(), fps=FPS)
    for k in range(TRACKED):
        assert tracker.process(draw(_truth(k), seed=k), stamp=k / FPS).pose is not None
    tracker._cut_fed = True
    if path == "whole arc":
        monkeypatch.setattr(tracking, "circle_poses", _deeper(0.007))
    else:
        monkeypatch.setattr(NeedleTracker, "_cut", lambda self, fit, seg: "arc too long")
        monkeypatch.setattr(tracking, "edge_on_pose", lambda *a, **k: None)
        monkeypatch.setattr(tracking, "band_pose", lambda *a, **k: None)
    r = tracker.process(draw(_truth(TRACKED), seed=TRACKED), stamp=TRACKED / FPS)
    assert r.pose is None and not r.note.endswith("refit on its edges"), (r.note, r.source)
