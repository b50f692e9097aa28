"""A whole arc whose closed form is too deep (or too near) for the width-free edge fit's 2 px search to find the wire's
edges (``NeedleTracker._whole_width_fixed``): refined on them with the learned width fixed over three rounds (8, 4,
2 px), as a border arc's closed forms are.  Needle-sim's free motion has such whole arcs (161-209 deg seen) with
closed forms 0.1-21 mm off in depth (seed 71's free 152: 12.7 mm off, posed on its centre line and fed to the track,
which then gated the right arcs of the next two frames).  The images are drawn by OpenCV's
projection (tests/needle_ar/synthetic.py), the closed forms' depth bias stubbed on the one frame (along their lines of
sight, off the seen centre line: refused as 'off the circle' before); the truth is the drawn pose."""

from __future__ import annotations

import math

import numpy as np
import pytest

from surgapp.vision.circle_pose import normal_angle
from surgapp_needle_ar import tracking
from surgapp_needle_ar.segmentation import Thresholds
from surgapp_needle_ar.tracking import NeedleTracker
from tests.needle_ar.synthetic import SIZE, draw
from tests.needle_ar.test_border_confirm import FPS, LENS, NEEDLE
from tests.needle_ar.test_refit_refused import TRACKED, _deeper, _truth

LATER = 20  # frames after the last pose: the track is stale (``STALE_S``), the arc is posed from the image alone


@pytest.mark.parametrize("dz", [0.003, -0.004, 0.008])
def test_a_whole_arc_whose_closed_form_is_off_in_depth_is_posed_on_its_edges(monkeypatch, dz):
    """``TRACKED`` whole arcs learn the wire's width; the needle seen again ``LATER`` frames on (a stale track: no
    refit from it), its closed forms 3-8 mm too deep or too near (before: 'off the circle', no pose): posed on the
    wire's edges with the learned width fixed, within 0.5 mm / 1 deg of the drawn truth (0.01-0.02 mm), measured,
    judged by its edges."""
    tracker = NeedleTracker("ours", LENS, SIZE, NEEDLE, Thresholds(), fps=FPS)
    for k in range(TRACKED):
        assert tracker.process(draw(_truth(k), seed=k), stamp=k / FPS).pose is not None
    monkeypatch.setattr(tracking, "circle_poses", _deeper(dz))
    T = _truth(TRACKED)
    r = tracker.process(draw(T, seed=TRACKED), stamp=(TRACKED + LATER) / FPS)
    assert r.pose is not None, r.note
    assert r.source == "measured" and r.note == "", (r.note, r.source)
    assert np.linalg.norm(r.pose.center - T[:3, 3]) < 0.5e-3
    assert math.degrees(normal_angle(r.pose.normal, T[:3, 2])) < 1.0
    assert tracker._edge_rms is not None and tracker._edge_rms <= tracking.BORDER_RMS_PX


def _stale_frame(monkeypatch, dz: float, stub=None, **kwargs):
    """The frame of the test above with closed forms ``dz`` off (and ``stub(monkeypatch)`` applied on it), the tracker
    built with ``kwargs``: its result."""
    tracker = NeedleTracker("ours", LENS, SIZE, NEEDLE, Thresholds(), fps=FPS, **kwargs)
    for k in range(TRACKED):
        assert tracker.process(draw(_truth(k), seed=k), stamp=k / FPS).pose is not None
    monkeypatch.setattr(tracking, "circle_poses", _deeper(dz))
    if stub is not None:
        stub(monkeypatch)
    return tracker.process(draw(_truth(TRACKED), seed=TRACKED), stamp=(TRACKED + LATER) / FPS)


def test_a_closed_form_outside_the_working_range_is_not_refined(monkeypatch):
    """The working range ending at 60 mm, the closed forms 8 mm too deep (63 mm; the drawn needle at 55 mm): not
    refined (such closed forms, 90-110 mm off in needle-sim, fitted 60-73 mm off), the arc refused as before."""
    r = _stale_frame(monkeypatch, 0.008, depth_range=(0.015, 0.060))
    assert r.pose is None and r.note in ("outside the working range", "off the circle"), r.note


def test_a_closed_form_its_width_check_refuses_is_not_refined(monkeypatch):
    """The closed forms 4 mm too deep, and the wire's seen width stubbed to refuse them (``dis.width_scale`` 2.0 for a
    pose over 2 mm from the drawn truth, 1.0 within): not refined (a fit with the width fixed is not checked by the
    width any more; seed 83's suturing 329 so fitted 33 deg off), the arc refused as before."""
    T = _truth(TRACKED)

    def refusing(mp) -> None:
        mp.setattr(tracking.dis, "width_scale",
                   lambda fit, pose, *a, **k: 2.0 if np.linalg.norm(pose.center - T[:3, 3]) > 2e-3 else 1.0)
    r = _stale_frame(monkeypatch, 0.004, refusing)
    assert r.pose is None, (r.note, r.source)
