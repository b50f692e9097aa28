"""What an edge-on band bounds of the needle's circle (plugins/surgapp_needle_ar/band_pose.py ``band_bounds``) and
the track's partial update with those bounds (continuity.py ``PoseTrack.partial``), against an independent ground
truth: the ray-cast 180-degree tube of tests/needle_ar/test_edge_on.py, its plane 84-90 degrees from facing the
camera, turned in its plane.  The truth must satisfy every bound; the bounds must say something (a normal within
a few degrees, a depth interval narrower than 2:1); a fragment of the band gives none.  A track whose prediction
has drifted out of the bounds is pulled back within them and states a posterior the truth lies within (3 sigma),
a track within them is left alone, one far off them is refused and unchanged; the tracker (``EDGE_ON_PARTIAL``)
reports such a frame as an edge-on pose leaning on the prediction, with its covariance."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.stats import truncnorm

from surgapp.vision.circle_pose import CirclePose, normal_angle, plane_basis
from surgapp_needle_ar import tracking
from surgapp_needle_ar.band_pose import HALF_ELLIPSE, band_bounds, explains
from surgapp_needle_ar.circle_params import CHI2_5_3SIGMA
from surgapp_needle_ar.continuity import PoseTrack, _truncated
from surgapp_needle_ar.evaluation import Evaluation
from surgapp_needle_ar.segmentation import Thresholds, segment
from surgapp_needle_ar.tracking import NeedleTracker
from tests.needle_ar.test_edge_on import LENS, NEEDLE, RHO, SIZE, _image, _truth

# (tilt deg, spin about the normal deg, centre m, noise seed)
CASES = [(88.0, 0.0, (0.002, 0.001, 0.045), 31), (86.0, 45.0, (-0.003, 0.002, 0.040), 32),
         (90.0, 90.0, (0.004, -0.002, 0.050), 33), (84.0, 135.0, (0.001, 0.003, 0.042), 34)]


def _seg(case):
    tilt, spin, center, noise = case
    return segment(_image(tilt, 2, spin, center, noise), Thresholds())


def _holds(bb, T, tol=1e-9) -> list[str]:
    """The bounds the truth ``T`` breaks."""
    c, n = T[:3, 3], T[:3, 2]
    out = []
    for kind, t, lo, hi in bb.bounds:
        v = float(t @ c) if kind == "centre" else abs(float(t @ n))
        if not lo - tol <= v <= hi + tol:
            out.append(f"{kind} {v:.5f} not in [{lo:.5f}, {hi:.5f}]")
    return out


def test_the_truncated_moments_are_scipys():
    """The written-out truncated normal's mean and variance are ``scipy.stats.truncnorm``'s."""
    for a, b in [(-1.0, 2.0), (0.5, 3.0), (-math.inf, 0.3), (-2.0, math.inf), (-0.1, 0.1), (3.0, 4.9)]:
        m, v = _truncated(a, b)
        M, V = truncnorm.stats(a, b, moments="mv")
        assert m == pytest.approx(float(M), abs=1e-9) and v == pytest.approx(float(V), abs=1e-9)


def test_a_half_ellipse_is_at_most_half_ellipse_times_as_open_as_its_points_spread():
    """``HALF_ELLIPSE``: for every half of ellipses with b / a 0.05-0.3, b / a <= HALF_ELLIPSE x the ratio of its
    points' singular values (the tilt bound ``band_bounds`` takes from the band's rays)."""
    for k in (0.05, 0.1, 0.2, 0.3):
        for p0 in np.linspace(0.0, math.pi, 37):
            t = np.linspace(p0, p0 + math.pi, 400)
            P = np.column_stack([np.cos(t), k * np.sin(t)])
            s = np.linalg.svd(P - P.mean(axis=0), compute_uv=False)
            assert k <= HALF_ELLIPSE * s[1] / s[0] * (1 + 1e-9)


@pytest.mark.parametrize("case", CASES)
def test_the_truth_lies_within_every_bound_and_the_bounds_say_something(case):
    """Every bound holds for the ray-cast truth; the normal is bounded within 25 deg of the band plane's (the
    geometry's worst case for the band's thinness: 13-22 deg at spins 45-135, where the legs overlap), the depth
    within an interval under 2.5 : 1 that holds the truth's distance."""
    seg = _seg(case)
    bb = band_bounds(seg.pixels, LENS, NEEDLE, RHO)
    assert bb is not None
    T = _truth(case[0], case[1], case[2])
    assert _holds(bb, T) == []
    assert bb.tilt_rad < math.radians(25.0), math.degrees(bb.tilt_rad)
    assert math.degrees(normal_angle(bb.normal, T[:3, 2])) < math.degrees(bb.tilt_rad) * math.sqrt(2)
    lo, hi = bb.depth_m
    assert lo <= np.linalg.norm(T[:3, 3]) <= hi and hi / lo < 2.5, (lo, hi)


def test_a_fragment_of_the_band_bounds_nothing():
    """A fifth of the band (the rest hidden): its span is not a half circle's, so no bounds (a third, seen with
    the chord across the line of sight, still passes: the check is the span's lower bound on the depth against
    the wire width's upper one, 1.5 x)."""
    seg = _seg(CASES[0])
    x = seg.pixels[:, 0]
    part = seg.pixels[x <= np.percentile(x, 20)]
    assert band_bounds(part, LENS, NEEDLE, RHO) is None


def test_the_true_circle_explains_the_band_and_a_farther_one_does_not():
    """``explains``: the truth's circle covers the band's pixels; the same circle 15 % farther along its line
    of sight (an image 15 % smaller) or tilted 15 deg out of the band plane does not."""
    seg = _seg(CASES[0])
    T = _truth(*CASES[0][:3])
    c, n = T[:3, 3], T[:3, 2]
    assert explains(seg.pixels, seg.box, LENS, CirclePose(c, n, NEEDLE.radius), RHO)
    assert not explains(seg.pixels, seg.box, LENS, CirclePose(1.15 * c, n, NEEDLE.radius), RHO)
    u, _ = plane_basis(n)
    axis = np.cross(n, c / np.linalg.norm(c))
    axis /= np.linalg.norm(axis)
    t = math.radians(15.0)
    n2 = math.cos(t) * n + math.sin(t) * np.cross(axis, n)
    assert not explains(seg.pixels, seg.box, LENS, CirclePose(c, n2, NEEDLE.radius), RHO)


def _drifted_track(T: np.ndarray, turn_deg: float, shift_m: np.ndarray) -> PoseTrack:
    """A track fed four poses 1/30 s apart that end at the truth turned ``turn_deg`` about the line of sight
    and shifted by ``shift_m``, moving toward that as it went: its prediction at 4/30 s lies beyond them."""
    track = PoseTrack()
    c, n = T[:3, 3], T[:3, 2]
    ray = c / np.linalg.norm(c)
    for k in range(4):
        f = (k + 1) / 4
        t = math.radians(turn_deg) * f
        nk = math.cos(t) * n + math.sin(t) * np.cross(ray, n)
        track.accept(CirclePose(c + f * shift_m, nk, 0.0), k / 30)
    return track


def test_a_drifted_prediction_is_pulled_back_within_the_bounds_and_states_the_truth():
    """A track whose normal drifted 12 deg (and ~15 deg by its prediction) about the line of sight and whose
    centre drifted 3 mm across the band: the partial update bounds it; the result's normal is nearer the truth
    than the prediction's by a third at least and within the bound's reach, and the truth lies within the
    posterior's 3-sigma region."""
    case = CASES[0]
    seg = _seg(case)
    bb = band_bounds(seg.pixels, LENS, NEEDLE, RHO)
    T = _truth(*case[:3])
    n_b = bb.normal
    track = _drifted_track(T, 12.0, 0.003 * n_b)
    pred = track.predict(4 / 30)
    out = track.partial(bb.bounds, 4 / 30)
    assert out is not None
    pose, C = out
    err_pred = normal_angle(pred.pose.normal, T[:3, 2])
    err = normal_angle(pose.normal, T[:3, 2])
    assert err < 2 / 3 * err_pred and err < math.sqrt(2) * bb.tilt_rad, (math.degrees(err), math.degrees(err_pred))
    n0 = pose.normal / np.linalg.norm(pose.normal)
    u, v = plane_basis(n0)
    nt = T[:3, 2] if T[:3, 2] @ n0 >= 0 else -T[:3, 2]
    w = np.cross(n0, nt)
    e = np.concatenate([T[:3, 3] - pose.center, [w @ u, w @ v]])
    assert float(e @ np.linalg.solve(C, e)) < CHI2_5_3SIGMA
    assert track.predict(5 / 30).age_s == pytest.approx(1 / 30)  # fused: the track's last pose is this one


def test_a_prediction_within_the_bounds_is_left_alone_and_one_far_off_is_refused():
    """The truth's own track: within every bound, the partial update returns its prediction unchanged; a track
    40 mm off along the band is refused and left as it was; with ``commit`` False the answer comes without
    changing the track."""
    case = CASES[1]
    seg = _seg(case)
    bb = band_bounds(seg.pixels, LENS, NEEDLE, RHO)
    T = _truth(*case[:3])
    track = _drifted_track(T, 0.0, np.zeros(3))
    pred = track.predict(4 / 30)
    pose, _ = track.partial(bb.bounds, 4 / 30, commit=False)
    assert np.allclose(pose.center, pred.pose.center, atol=1e-9)
    assert track.predict(4 / 30).age_s == pytest.approx(1 / 30)  # not committed
    far = _drifted_track(T, 0.0, 0.04 * np.cross(bb.normal, T[:3, 3] / np.linalg.norm(T[:3, 3])))
    before = far.predict(4 / 30)
    assert far.partial(bb.bounds, 4 / 30) is None
    after = far.predict(4 / 30)
    assert np.allclose(before.pose.center, after.pose.center) and before.age_s == after.age_s


def test_the_tracker_reports_a_band_it_could_not_fit_from_the_bands_bounds(monkeypatch):
    """``EDGE_ON_PARTIAL`` "fuse": a track from four whole arcs (68-80 deg, measured), then the needle edge-on (84,
    88 deg) where the edge fit fails (stubbed to fail: the folded needle's case): each such frame is posed from
    the band's bounds, edge-on, ``predicted``, source "edge-on partial", with a 5x5 covariance the truth lies
    within (3 sigma); counted tracked among the visible frames, not measured, graded apart (``Evaluation``'s
    "edge_on_partial", none beyond 3 sigma).  Off (""), the same frames fall back on the band's own pose."""
    monkeypatch.setattr(tracking, "edge_on_pose", lambda *a, **k: None)
    center = (0.002, 0.001, 0.045)
    for mode in ("fuse", ""):
        monkeypatch.setattr(tracking, "EDGE_ON_PARTIAL", mode)
        tracker = NeedleTracker("ours", LENS, SIZE, NEEDLE, Thresholds())
        ev = Evaluation()
        for k, tilt in enumerate((68.0, 72.0, 76.0, 80.0, 84.0, 88.0)):
            T = _truth(tilt, 0.0, center)
            r = tracker.process(np.ascontiguousarray(_image(tilt, 2, 0.0, center, 40 + k)), stamp=k / 30)
            if k < 4:
                assert r.source == "measured", r.note
                continue
            ev.add(sequence="free", frame=k, stamp=k / 30, method="ours", result=r,
                   truth=SimpleNamespace(T_cam_needle=T, visible_fraction=1.0))
            if not mode:
                assert r.source != "edge-on partial", r.note
                continue
            assert r.pose is not None and r.source == "edge-on partial" and r.predicted and r.edge_on, r.note
            n0 = r.pose.normal / np.linalg.norm(r.pose.normal)
            u, v = plane_basis(n0)
            nt = T[:3, 2] if T[:3, 2] @ n0 >= 0 else -T[:3, 2]
            w = np.cross(n0, nt)
            e = np.concatenate([T[:3, 3] - r.pose.center, [w @ u, w @ v]])
            assert r.covariance.shape == (5, 5) and float(e @ np.linalg.solve(r.covariance, e)) < CHI2_5_3SIGMA
        if mode:
            tk = ev.tracking("ours", "free")
            assert tk["tracked_visible_pct"] == 100.0 and tk["measured_visible_pct"] == 0.0
            acc = ev.accuracy("ours", "free")["edge_on_partial"]  # graded apart, against its stated covariance
            assert acc["frames"] == 2 and acc["with_covariance"] == 2 and acc["beyond_3sigma_pct"] == 0.0
