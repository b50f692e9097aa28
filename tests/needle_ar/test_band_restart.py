"""A band pose the tracker dropped is not the next band search's start (plugins/surgapp_needle_ar/tracking.py
``_band_result``; review 15, H2), against an independent ground truth: the ray-cast tube and the whole-arc track of
tests/needle_ar/test_band_track.py.  Before, every band pose, kept or not, seeded the next frame's search
(``band_pose(near=)``) and was the pose the next one had to agree with, which a search started from it passed by
construction (needle-sim seed 11's free motion, at session 15's work tree: band poses 8-9 mm off reported from a chain
dropped one frame before).  Now a dropped pose starts nothing: the next band is searched in full; a kept one is
followed."""

from __future__ import annotations

import numpy as np

import surgapp_needle_ar.tracking as tracking
from surgapp_needle_ar.evaluation import CHI2_5_3SIGMA
from tests.needle_ar.test_band_track import ASIDE, BAND, _after_track, _d2
from tests.needle_ar.test_edge_on import SIZE, _image, _truth


def _starts(monkeypatch) -> list:
    """Record the ``near`` (the start) each band search of the tracker is given."""
    seen, search = [], tracking.band_pose

    def recording(*a, **k):
        seen.append(k.get("near"))
        return search(*a, **k)
    monkeypatch.setattr(tracking, "band_pose", recording)
    return seen


def test_a_dropped_band_pose_starts_no_search(monkeypatch):
    """One frame after the whole arc 12 mm to the side the band pose is dropped (off the track); the next frame's
    band search starts from nothing (a full search), not from the dropped pose; what it reports holds its truth
    within 3 sigma."""
    seen = _starts(monkeypatch)
    tracker, r = _after_track(1 / 30, monkeypatch, ASIDE)
    assert r.pose is None and "off the track" in r.note, r.note
    tilt, spin, center, noise = BAND
    image = np.ascontiguousarray(_image(tilt, 3, spin, center, noise))
    # the whole frame searched: the window the whole arc aside left cuts this band, which no band search is told of
    r2 = tracker.process(image, stamp=2 / 30, window=(0, 0, *SIZE))
    assert len(seen) == 2 and seen[1] is None
    if r2.pose is not None:
        assert r2.source == "band" and _d2(r2.pose, r2.covariance, _truth(*BAND[:3])) < CHI2_5_3SIGMA, r2.note


def test_a_kept_band_pose_is_followed(monkeypatch):
    """0.3 s after the whole arc the band pose is kept (the track no longer vouches); the next frame's search follows
    it (its start is that pose)."""
    seen = _starts(monkeypatch)
    tracker, r = _after_track(0.3, monkeypatch)
    assert r.pose is not None and r.source == "band", r.note
    tilt, spin, center, noise = BAND
    tracker.process(np.ascontiguousarray(_image(tilt, 3, spin, center, noise)), stamp=0.3 + 1 / 30)
    assert len(seen) == 2 and seen[1] is not None and np.allclose(seen[1].pose.center, r.pose.center)
