"""A border-cut arc with no track, the confirmation's chains (session 16): a lone misfit is outnumbered, not waited
out; a lone reading whose mirror's edges are not found counts as decided in a chain; the chain's allowances grow
with the sim's stated motion bounds; with a track, a lone closed-form edge fit is checked against its mirror's (poses
from a known trajectory; images drawn by OpenCV's projection)."""

import math
from types import SimpleNamespace

import numpy as np

from surgapp.vision.circle_pose import CirclePose, normal_angle
from surgapp_needle_ar import arc_fit, tracking
from surgapp_needle_ar.edges import edge_pose
from surgapp_needle_ar.ellipse import fit_centre_line
from surgapp_needle_ar.segmentation import Thresholds, segment
from surgapp_needle_ar.tracking import (BORDER_ALONE_PX, BORDER_RATIO, CONFIRM_DEG, CONFIRM_FRAMES, CONFIRM_GAP,
                                        CONFIRM_SPEED, CONFIRM_TURN, NeedleTracker)
from tests.needle_ar.synthetic import SIZE, draw, needle_pose
from tests.needle_ar.test_border_confirm import FPS, LENS, NEEDLE, _misfit, _truth


def test_a_lone_misfit_is_outnumbered_by_the_agreeing_chain():
    """A misfit the image decided, then three decided frames agreeing with each other (needle-sim seed 3's re-entry,
    frames 292-295), or the misfit after the first of them (seed 29's 93-96): confirmed at the third (before: held
    up until the misfit was CONFIRM_GAP intervals old).  A rival chain of two decided poses still holds a chain of
    three up, and the two circles shown in turn never confirm."""
    assert CONFIRM_FRAMES == 3 and CONFIRM_GAP >= 3
    tracker = NeedleTracker("ours", LENS, SIZE, NEEDLE, Thresholds(), fps=FPS)
    frames = [_misfit(0)] + [_truth(k) for k in (1, 2, 3)]
    assert [tracker._confirmed(k / FPS, p, True) for k, p in enumerate(frames)] == [False, False, False, True]
    tracker.reset()  # the misfit between the chain's first two (seed 29's frames 93-96)
    frames = [_truth(0), _misfit(1), _truth(2), _truth(3)]
    assert [tracker._confirmed(k / FPS, p, True) for k, p in enumerate(frames)] == [False, False, False, True]
    tracker.reset()
    frames = [_misfit(0), _truth(1), _misfit(2), _truth(3), _truth(4)]
    assert not any(tracker._confirmed(k / FPS, p, True) for k, p in enumerate(frames))
    tracker.reset()
    assert not any(tracker._confirmed(k / FPS, _misfit(k) if k % 2 else _truth(k), True) for k in range(10))


def test_the_chain_allowances_grow_alike_over_undecided_frames():
    """Over a gap of undecided frames the centre may move CONFIRM_SPEED and the normal CONFIRM_TURN more a second
    (the sim's free motion's stated bounds): a needle turning 3.5 deg a frame with the first allowance spent joins
    after two undecided frames (before: only the centre's allowance grew), one turning faster than the bound does not."""
    tracker = NeedleTracker("ours", LENS, SIZE, NEEDLE, Thresholds(), fps=FPS)
    first = _truth(0)

    def turned(deg: float, frames: int) -> CirclePose:
        a = math.radians(30.0 + deg)
        c = first.center + np.array([0.0015 * frames, 0.0, 0.0])
        return CirclePose(c, np.array([math.sin(a), 0.0, -math.cos(a)]), NEEDLE.radius)
    chain = [(0.0, first, True)]
    slack_deg = CONFIRM_DEG + CONFIRM_TURN * 2 / FPS
    assert tracker._joins(turned(CONFIRM_DEG + 0.5 * (slack_deg - CONFIRM_DEG), 3), 3 / FPS, chain)
    assert not tracker._joins(turned(slack_deg + 0.5, 3), 3 / FPS, chain)
    assert not tracker._joins(turned(CONFIRM_DEG + 0.5, 1), 1 / FPS, chain)
    moved = CirclePose(first.center + np.array([0.003 + 0.9 * CONFIRM_SPEED * 2 / FPS, 0, 0]), first.normal,
                       NEEDLE.radius)
    assert tracker._joins(moved, 3 / FPS, chain)


def test_lone_readings_whose_mirror_is_not_found_confirm_a_border_arc(monkeypatch):
    """A third of the needle beyond the top border; the closed forms' edge fits and every mirror's fail (stubbed), the
    readings give one circle: the wire's edge fit from the true pose on the drawn image (independent of the
    tracker's readings).  With no track such a lone reading counts as decided in the chain: the third frame is
    measured within 1 mm / 10 deg of the truth (before: never, the chain had no decided pose)."""
    truths = [needle_pose(np.array([0.0, -0.028 + 0.0002 * k, 0.033]), 35.0, 0.0, 270.0) for k in range(3)]
    current = {}

    def lone_reading(green, fit, lens, needle, rho, mask_width, **_):
        T = current["T"]
        n = T[:3, 2] if T[:3, 2] @ T[:3, 3] < 0 else -T[:3, 2]
        ef = edge_pose(green, fit, CirclePose(T[:3, 3], n, needle.radius), lens, needle, rho=rho)
        assert ef is not None and ef.rms_px <= BORDER_ALONE_PX
        return [arc_fit.ArcReading(ef.pose, float(ef.rms_px), math.nan)]
    monkeypatch.setattr(tracking, "edge_pose", lambda *a, **k: None)  # the closed forms' and the mirror's fits
    monkeypatch.setattr(arc_fit, "readings", lone_reading)
    tracker = NeedleTracker("ours", LENS, SIZE, NEEDLE, Thresholds(), fps=FPS)
    out = []
    for k, T in enumerate(truths):
        current["T"] = T
        out.append(tracker.process(draw(T, seed=k), stamp=k / FPS))
    assert all(r.pose is None for r in out[:CONFIRM_FRAMES - 1]), [r.note for r in out]
    r, T = out[CONFIRM_FRAMES - 1], truths[CONFIRM_FRAMES - 1]
    assert r.pose is not None and not r.predicted and "on its edges" in r.note, r.note
    assert 1e3 * np.linalg.norm(r.pose.center - T[:3, 3]) < 1.0
    assert math.degrees(normal_angle(r.pose.normal, T[:3, 2])) < 10.0


def test_a_lone_closed_form_fit_is_checked_against_its_mirror_with_a_track(monkeypatch):
    """A border-cut arc with a track, its closed forms' edge fits: one converges on the wrong circle (the mirror of
    the truth, 64 deg off, at 0.30 px: needle-sim seed 29's free 52-54 decided such a fit alone at 0.20-0.34 px),
    the other does not converge (stubbed, as the far closed form there).  The lone fit's own mirror is fitted on the
    drawn wire's edges (the real edge fit): it lands within 1 mm / 5 deg of the truth and clearly better, so the
    truth is decided (before: the wrong circle, alone within BORDER_ALONE_PX)."""
    T = needle_pose(np.array([0.0, -0.027, 0.036]), 50.0, 90.0, 270.0)  # a third of it beyond the top border
    image = draw(T, seed=1)
    tracker = NeedleTracker("ours", LENS, SIZE, NEEDLE, Thresholds(), fps=FPS)
    seg = segment(image, Thresholds(), (0, 0, *SIZE))
    fit = fit_centre_line(LENS, seg.pixels)
    tracker.image = image
    assert tracker._cut(fit, seg) == "cut by the border"
    n = T[:3, 2] if T[:3, 2] @ T[:3, 3] < 0 else -T[:3, 2]
    truth = CirclePose(T[:3, 3], n, NEEDLE.radius)
    wrong = tracker._mirror(truth)
    far = CirclePose(3.0 * wrong.center, wrong.normal, NEEDLE.radius)
    assert math.degrees(normal_angle(wrong.normal, truth.normal)) > 60.0

    def closed_form_fits(green, fit_, pose, *a, **k):
        if np.allclose(pose.center, far.center):
            return None
        if np.allclose(pose.center, wrong.center) and np.allclose(pose.normal, wrong.normal):
            return SimpleNamespace(pose=wrong, rms_px=0.30)
        return edge_pose(green, fit_, pose, *a, **k)
    monkeypatch.setattr(tracking, "edge_pose", closed_form_fits)
    found = tracker._border_poses(fit, seg, (wrong, far), 0.0, confirm=False, pred=None, read=True)
    assert found is not None
    (best, _), _, (rms_best, rms_other), by_track = found
    assert not by_track and rms_other == 0.30 and rms_best <= BORDER_RATIO * rms_other
    assert 1e3 * np.linalg.norm(best.center - truth.center) < 1.0
    assert math.degrees(normal_angle(best.normal, truth.normal)) < 5.0
