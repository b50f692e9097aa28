"""An edge-on band the tracker's search window cuts (plugins/surgapp_needle_ar/tracking.py ``_whole_band``), against an
independent ground truth: the ray-cast tube and the whole-arc tracks of tests/needle_ar/test_band_track.py.  The
window a whole arc 12 mm to the side leaves ends inside the next frames' band (the image shows all of it): the band
segmented in that window was posed as a whole needle's silhouette, 21.6 mm off at d2 22 (beyond its stated 3 sigma).
Now the frame is segmented again in full where the window's edge cuts the wire, and the band is posed as the whole
image shows it; a band inside the window is segmented once, as before."""

from __future__ import annotations

import numpy as np

import surgapp_needle_ar.tracking as tracking
from surgapp_needle_ar.evaluation import CHI2_5_3SIGMA
from surgapp_needle_ar.segmentation import Thresholds, segment
from tests.needle_ar.test_band_track import ASIDE, BAND, _after_track, _d2
from tests.needle_ar.test_edge_on import SIZE, _image, _truth


def _band_image() -> np.ndarray:
    tilt, spin, center, noise = BAND
    return np.ascontiguousarray(_image(tilt, 3, spin, center, noise))


def _counting(monkeypatch) -> list:
    """Record the window of each segmentation the tracker makes."""
    seen, seg = [], tracking.segment

    def counting(image, th, window=None, **k):
        seen.append(window)
        return seg(image, th, window, **k)
    monkeypatch.setattr(tracking, "segment", counting)
    return seen


def test_a_band_the_window_cuts_is_posed_as_the_image_shows_it(monkeypatch):
    """After the band pose dropped one frame after the whole arc aside, the window (unchanged by the drop) ends inside
    the band, about 40 % of it beyond; the next frame's band pose holds its truth within the stated 3 sigma, within
    2 mm (before: 21.6 mm, d2 22), and is the pose the same tracker gives with the whole frame searched."""
    tracker, r = _after_track(1 / 30, monkeypatch, ASIDE)
    assert r.pose is None and "off the track" in r.note, r.note
    image, T = _band_image(), _truth(*BAND[:3])
    whole = segment(image, Thresholds())
    cut = segment(image, Thresholds(), tracker.window.window())
    assert len(cut.pixels) < 0.8 * len(whole.pixels)  # the case: the window leaves out a good part of the band
    r2 = tracker.process(image, stamp=2 / 30)
    assert r2.pose is not None and r2.source == "band" and r2.edge_on and not r2.predicted, r2.note
    assert _d2(r2.pose, r2.covariance, T) < CHI2_5_3SIGMA, r2.note
    assert np.linalg.norm(r2.pose.center - T[:3, 3]) < 2e-3

    other, _ = _after_track(1 / 30, monkeypatch, ASIDE)
    full = other.process(image, stamp=2 / 30, window=(0, 0, *SIZE))
    assert full.pose is not None and np.allclose(full.pose.center, r2.pose.center) and \
        np.allclose(full.pose.normal, r2.pose.normal)


def test_a_band_inside_the_window_is_segmented_once(monkeypatch):
    """A band the window holds whole (the whole arc's track 12 mm deeper: its window covers the band) is segmented
    in the window only, and posed from it."""
    tracker, r = _after_track(1 / 30, monkeypatch)
    assert r.pose is not None and r.source == "band", r.note
    seen = _counting(monkeypatch)
    win = tracker.window.window()
    r2 = tracker.process(_band_image(), stamp=2 / 30)
    assert seen == [win] and r2.pose is not None and r2.source == "band", r2.note


def test_the_window_cut_band_is_segmented_again_in_full(monkeypatch):
    """The window-cut band of the first test: segmented in the window, then once in full (no window)."""
    tracker, _ = _after_track(1 / 30, monkeypatch, ASIDE)
    seen = _counting(monkeypatch)
    win = tracker.window.window()
    tracker.process(_band_image(), stamp=2 / 30)
    assert seen == [win, None]
