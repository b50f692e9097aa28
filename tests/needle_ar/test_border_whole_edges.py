"""A border arc long enough to be posed as a whole arc (``NeedleTracker._ours``), with no track and its edge fits
undecided: its circle must lie on the wire's edges, not only on the centre line the border cuts.  Needle-sim seed
53's free motion, frame 94: no edge fit of either closed form nor of the whole arc found the wire's edges, the closed
form (21 mm / 14 deg off) was reported and started the track, which then refused the right poses after it.  The
image is drawn by OpenCV's projection (tests/needle_ar/synthetic.py) with the needle's far end just beyond the left
border; the edge fits' failure is stubbed."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from surgapp.vision.circle_pose import normal_angle
from surgapp_needle_ar import tracking
from surgapp_needle_ar.segmentation import Thresholds
from surgapp_needle_ar.tracking import NeedleTracker
from tests.needle_ar.synthetic import SIZE, draw, needle_pose
from tests.needle_ar.test_border_confirm import FPS, LENS, NEEDLE

T = needle_pose(np.array([-0.044, 0.0, 0.045]), 30.0, 0.0, 0.0)  # its arc 179 deg on the centre line, cut at x = 0


def _first_frame() -> tracking.FrameResult:
    tracker = NeedleTracker("ours", LENS, SIZE, NEEDLE, Thresholds(), fps=FPS)
    return tracker.process(draw(T), stamp=0.0)


def test_a_border_arc_on_its_edges_is_posed_as_a_whole_arc_with_no_track():
    """The edges found: measured, within 0.5 mm / 1 deg of the truth (the border touched: its note says so)."""
    r = _first_frame()
    assert r.segmentation.box[0] <= tracking.BORDER_PX and r.pose is not None and r.source == "measured", r.note
    assert r.note.startswith("cut by the border")
    assert np.linalg.norm(r.pose.center - T[:3, 3]) < 5e-4
    assert math.degrees(normal_angle(r.pose.normal, T[:3, 2])) < 1.0


def test_a_border_arc_off_its_edges_is_not_posed_from_its_closed_form_with_no_track(monkeypatch):
    """No edge fit finds the wire (stubbed: every ``edges.edge_pose`` the tracker asks fails): the border arc is not
    reported from its closed form alone (before: measured from it, the centre line the only check), and no track
    starts from it."""
    monkeypatch.setattr(tracking, "edge_pose", lambda *a, **k: None)
    tracker = NeedleTracker("ours", LENS, SIZE, NEEDLE, Thresholds(), fps=FPS)
    r = tracker.process(draw(T), stamp=0.0)
    assert r.pose is None, (r.note, r.source)
    assert r.note == "off the circle"
    assert tracker.hypotheses.predict(1.0 / FPS) is None


def test_a_border_arc_moved_by_its_edge_fit_out_of_the_working_range_is_refused(monkeypatch):
    """The working range is judged on the pose reported, after the edge fit replaced the closed form (before: on the
    closed form, so an edge fit that moved the circle out of range passed).  Stubbed: the earlier edge fits fail and
    the border check's fit (the one asked without the centre-line rise test) lands the circle at 5 mm depth."""
    real = tracking.edge_pose

    def stub(*args, **kwargs):
        if kwargs.get("max_rise_px") != math.inf:
            return None
        ef = real(*args, **kwargs)
        assert ef is not None  # the case reaches the border check with an edge fit to replace the closed form
        c = ef.pose.center * (0.005 / ef.pose.center[2])
        return dataclasses.replace(ef, pose=dataclasses.replace(ef.pose, center=c))

    monkeypatch.setattr(tracking, "edge_pose", stub)
    tracker = NeedleTracker("ours", LENS, SIZE, NEEDLE, Thresholds(), fps=FPS)
    assert not tracker.depth_range[0] <= 0.005 <= tracker.depth_range[1]
    r = tracker.process(draw(T), stamp=0.0)
    assert r.pose is None, (r.note, r.source)
    assert r.note == "outside the working range"


def test_a_border_arc_with_no_track_is_reported_as_its_edges_fit_it(monkeypatch):
    """The pose reported is the border check's edge fit, not the closed form it checked (review18 M3: the adoption was
    untested).  Stubbed: both closed-form circles moved 1 mm farther along their rays (the image's ellipse ~2 % larger
    than the wire's: still on the centre line within ``MAX_FIT_RMS_PX``), and the earlier edge fits fail, so the arc
    reaches the border check undecided; that check's fit (width fixed, no centre-line rise test) finds the wire's edges
    and moves the circle back: measured within 0.5 mm / 1 deg of the truth, the closed form it replaced >= 0.8 mm off."""
    real_poses, real_edges = tracking.circle_poses, tracking.edge_pose

    def farther(*args, **kwargs):
        return tuple(dataclasses.replace(p, center=p.center * (1.0 + 0.001 / np.linalg.norm(p.center)))
                     for p in real_poses(*args, **kwargs))

    monkeypatch.setattr(tracking, "circle_poses", farther)
    monkeypatch.setattr(tracking, "edge_pose",
                        lambda *a, **k: real_edges(*a, **k) if k.get("max_rise_px") == math.inf else None)
    r = _first_frame()
    assert r.pose is not None and r.source == "measured" and r.note.startswith("cut by the border"), r.note
    assert np.linalg.norm(r.pose.center - T[:3, 3]) < 5e-4, r.pose.center - T[:3, 3]
    assert math.degrees(normal_angle(r.pose.normal, T[:3, 2])) < 1.0
    assert min(np.linalg.norm(p.center - T[:3, 3]) for p in farther(r.fit.ellipse, LENS.K, NEEDLE.radius)) > 8e-4


@pytest.mark.xfail(strict=True, reason="a known gap (the rise test away from the border was tried in session 19 and "
                   "reverted: it refused right border poses on held-back seeds, and none wrong on the 25)")
def test_a_border_arc_whose_edge_fit_leaves_the_centre_line_away_from_the_border_is_not_posed(monkeypatch):
    """A known gap, kept as a strict xfail: the border check's edge fit is asked without the centre-line rise test
    (the border bends the centre line off the wire's axis), so a fit that ran off the wire but keeps a low edge RMS is
    reported.  Stubbed: the earlier edge fits fail and the border check's fit lands on a circle turned 8 deg about the
    image's x axis, stated at 0.2 px on the edges: reported 7.7 deg off where it should be "off the circle".  The rise
    test on the centre line away from the border (a wire width and a bin from the image's edge) passed this test but
    refused right border poses on held-back seeds (MEASUREMENTS, session 19)."""
    real = tracking.edge_pose

    def turned(*args, **kwargs):
        if kwargs.get("max_rise_px") != math.inf:
            return None
        ef = real(*args, **kwargs)
        c, s = math.cos(math.radians(8.0)), math.sin(math.radians(8.0))
        R = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
        return dataclasses.replace(ef, pose=dataclasses.replace(ef.pose, normal=R @ ef.pose.normal), rms_px=0.2)

    monkeypatch.setattr(tracking, "edge_pose", turned)
    r = _first_frame()
    assert r.pose is None, (r.note, r.source, math.degrees(normal_angle(r.pose.normal, T[:3, 2])))
    assert r.note == "off the circle"
