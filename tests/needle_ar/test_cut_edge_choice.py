"""A cut arc leaning on the track is fitted on the wire's edges from two starts (``NeedleTracker._cut_on_edges``),
and the two fits are compared on the same edge points with the prior (``edges.shared_edge_costs``), not by each one's
own RMS, which is over the points that fit kept.  Truth: the synthetic needle of ``test_cut_held_start`` (58 mm,
12 deg from face-on, 60-deg pieces once cut); the held pose's fit is replaced by one that ran onto a clean, wrong
edge: a circle 1.5 mm off the truth across the line of sight and turned 6 deg, explaining exactly (RMS 0.01 px) half
as many points as the other fit kept, where the image has no wire."""

import dataclasses
import math

import numpy as np

from surgapp.vision.circle_pose import CirclePose, normal_angle, plane_basis
from surgapp_needle_ar import edges, tracking
from surgapp_needle_ar.segmentation import Thresholds
from surgapp_needle_ar.tracking import NeedleTracker
from tests.needle_ar.synthetic import K, SIZE, draw
from tests.needle_ar.test_cut_held_start import CUT, LENS, NEEDLE, WHOLE, _truth


def _wrong(T: np.ndarray) -> CirclePose:
    """The truth moved 1.5 mm across the line of sight and its normal turned 6 deg (tens of px off the wire)."""
    n, c = T[:3, 2], T[:3, 3]
    side = np.cross(c / np.linalg.norm(c), n)
    side /= np.linalg.norm(side)
    a = math.radians(6.0)
    n2 = math.cos(a) * n + math.sin(a) * np.cross(side, n)
    return CirclePose(c + 0.0015 * side, n2 if n2 @ c < 0 else -n2, NEEDLE.radius)


def _clean_wrong_fit(pose: CirclePose, like: edges.EdgeFit) -> edges.EdgeFit:
    """An edge fit of ``pose`` whose points lie on its own tube outline: half as many as ``like`` kept."""
    ref = plane_basis(pose.normal)[0]
    angles = np.linspace(like.angles.min(), like.angles.max(), max(like.kept // 4, 5))
    Q, _ = edges.outline(pose.center[None], pose.normal[None], pose.radius, like.rho, angles, ref)
    h = Q[0].reshape(-1, 3) @ K.T
    pts = h[:, :2] / h[:, 2:]
    sides = np.repeat([1, -1], len(angles))
    return dataclasses.replace(like, pose=pose, points=pts, sides=sides, angles=np.tile(angles, 2), rms_px=0.01,
                               measured=len(pts), kept=len(pts))


def test_a_cleaner_fit_on_fewer_points_does_not_win(monkeypatch):
    """Every cut frame is posed within 1.2 mm / 3 deg of the truth and nearer it than the wrong circle (1.5 mm / 6 deg
    off the truth; the poses 0.08-1.11 mm, the fifth 1.96 mm from the wrong circle: since the cut arcs' prior leans on
    the last cut arc's normal too, ``NeedleTracker._chained``, 1.11 mm off, 0.37 before, the bound 1 mm then); chosen
    by each fit's own RMS, the wrong fit won and the frames were refused or posed on it."""
    frame = {"k": 0}
    real = tracking.edge_pose

    def cut_on_edges(self, *args, **kwargs):
        frame["calls"] = []
        return original(self, *args, **kwargs)

    def edge_pose(*args, **kwargs):
        ef = real(*args, **kwargs)
        calls = frame.get("calls")
        if calls is None or kwargs.get("prior") is None:
            return ef
        calls.append(ef)
        if len(calls) == 2 and calls[0] is not None:  # the held pose's fit, the other one found: replaced
            return _clean_wrong_fit(_wrong(_truth(frame["k"])), calls[0])
        return ef

    original = NeedleTracker._cut_on_edges
    monkeypatch.setattr(NeedleTracker, "_cut_on_edges", cut_on_edges)
    monkeypatch.setattr(tracking, "edge_pose", edge_pose)
    tracker = NeedleTracker("ours", LENS, SIZE, NEEDLE, Thresholds())
    out = []
    for k in range(WHOLE + CUT):
        frame["k"], frame["calls"] = k, None
        out.append(tracker.process(draw(_truth(k), arc_deg=180.0 if k < WHOLE else 60.0, seed=k), stamp=k / 30))
    for k in range(WHOLE, WHOLE + CUT):
        r, T = out[k], _truth(k)
        assert r.pose is not None and r.note == "cut arc", (k, r.note)
        assert np.linalg.norm(r.pose.center - T[:3, 3]) < 0.0012, k
        assert np.linalg.norm(r.pose.center - T[:3, 3]) < np.linalg.norm(r.pose.center - _wrong(T).center), k
        assert math.degrees(normal_angle(r.pose.normal, T[:3, 2])) < 3.0, k
