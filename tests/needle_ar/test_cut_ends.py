"""A cut arc with no track whose two seen ends are the needle's tail and tip, the tissue hiding the wire between
them (needle-sim seed 47's suturing start), is posed from its ends: they lie on the circle the needle's arc apart,
which fixes the circle the short arc leaves open and decides its two-fold reading.  Against the simulator's truth:
the sim's needle (flat end caps, its gripper) held with its middle under the sim's organ surface, rendered 58 mm
away (the wire enters the textured tissue obliquely, as in the session).  Before the ends were used such a start
waited for its edge fits to decide (one case here confirmed at its third frame, the other not in four) and no pose
of it stated a covariance; a piece whose far end is where the tissue cuts the wire is not posed from its ends."""

from __future__ import annotations

import dataclasses
import math
from types import SimpleNamespace

import numpy as np
import pytest

from surgapp.sim import needle as sim_needle
from surgapp.sim.world import SimWorld, look_at
from surgapp.vision.calibration import CameraCalibration
from surgapp.vision.circle_pose import CirclePose, circle_poses, normal_angle, plane_basis
from surgapp_needle_ar import cut_arc
from surgapp_needle_ar import disambiguation as dis
from surgapp_needle_ar import tracking
from surgapp_needle_ar.band_pose import offset
from surgapp_needle_ar.ellipse import Lens, fit_centre_line
from surgapp_needle_ar.evaluation import CHI2_5_3SIGMA
from surgapp_needle_ar.segmentation import Thresholds, segment
from surgapp_needle_ar.tracking import END_MISS_PX, END_SIGMA_PX, NeedleTracker

K = np.array([[477.0, 0, 399.5], [0, 477.0, 299.5], [0, 0, 1]])
SIZE = (800, 600)
LENS = Lens(CameraCalibration(K=K, dist=np.zeros(5), size=SIZE))
NEEDLE = dis.NeedleGeometry(0.0085, 0.001, math.pi, grasp=1 / 3)
DOWN = np.column_stack([[0, 0, -1.0], [0, 1.0, 0], [1.0, 0, 0]])  # the needle's middle (+x) pointing into the organ
CASES = ((0.0075, 0.0, 45.0), (0.007, 0.0, 45.0))  # (centre height m, turn in its plane deg, view elevation deg)


@pytest.fixture(scope="module")
def world():
    table = {"renderer": "auto", "background": [0.25, 0.08, 0.07], "bodies": [
        {"name": "organ", "kind": "organ", "size": [0.12, 0.1], "relief": 0.003, "grid": 16},
        {"name": "needle", "kind": "needle", "highlights": 0}]}
    w = SimWorld.from_config(table, seed=1)
    yield w
    w.close()


def _frame(world, k: int, height: float, turn_deg: float, elevation_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """The rendered frame ``k`` (the needle drifting 0.05 mm a frame) and the truth T_cam_needle: the needle's plane
    upright, its middle ``height`` - 8.5 mm below the organ's base, turned ``turn_deg`` in its plane; the camera
    58 mm away looking down at ``elevation_deg``."""
    t = math.radians(turn_deg)
    T_wn = np.eye(4)
    T_wn[:3, :3] = DOWN @ np.array([[math.cos(t), -math.sin(t), 0], [math.sin(t), math.cos(t), 0], [0, 0, 1.0]])
    T_wn[:3, 3] = (0.0, 0.00005 * k, height)
    sim_needle.hold(world, "needle", T_wn)
    e = math.radians(elevation_deg)
    T_wc = look_at([0.058 * math.cos(e), 0.004, height + 0.058 * math.sin(e)], [0.0, 0.0, height - 0.002],
                   up=(0.0, 0.0, 1.0))
    return world.render(T_wc, K, SIZE), np.linalg.inv(T_wc) @ T_wn


def test_the_ends_decide_the_circle_and_its_reading(world):
    """``cut_arc.ends_fit`` from each closed-form circle of the two pieces' ellipse: the truth's reading within
    0.8 mm and 5 deg with its ends within 3 px of the model's; the other reading's ends 10 px or more off."""
    for case in CASES:
        img, T = _frame(world, 0, *case)
        fit = fit_centre_line(LENS, segment(img, Thresholds(), (0, 0, *SIZE)).pixels)
        fits = [cut_arc.ends_fit(p, fit.points, fit.ends, K, NEEDLE.radius, NEEDLE.arc,
                                 sigma_end_px=END_SIGMA_PX)  # the tracker's weight
                for p in circle_poses(fit.ellipse, K, NEEDLE.radius)]
        right, other = sorted(fits, key=lambda f: normal_angle(f.pose.normal, T[:3, 2]))
        assert np.linalg.norm(right.pose.center - T[:3, 3]) < 0.0008, right.pose.center - T[:3, 3]
        assert math.degrees(normal_angle(right.pose.normal, T[:3, 2])) < 5.0
        assert right.end_miss_px < 3.0 and other.end_miss_px > 10.0


def test_a_cut_arc_with_no_track_is_measured_from_its_ends(world):
    """No track, the tail and the tip seen: measured from its ends once three frames agree, the truth within the
    stated 3 sigma (squared Mahalanobis distance below the 5-dof 99.73 % bound; d2 2-11) and within 2 mm / 8 deg
    (0.8-1.6 mm, 2-7 deg); the next frame posed too (before: the first case confirmed on its edges at its third
    frame, 0.64 mm / 1.9 deg, the second not in four frames; no covariance stated)."""
    for case in CASES:
        tracker = NeedleTracker("ours", LENS, SIZE, NEEDLE, Thresholds())
        out = []
        for k in range(4):
            img, T = _frame(world, k, *case)
            out.append((tracker.process(img, stamp=k / 30), T))
        measured = [(r, T) for r, T in out if r.note == "cut arc, from its ends"]
        assert measured, [r.note for r, _ in out]
        assert out[-1][0].pose is not None, out[-1][0].note
        for r, T in measured:
            assert not r.predicted and r.source == "measured" and r.covariance is not None
            assert np.linalg.norm(r.pose.center - T[:3, 3]) < 0.002, r.pose.center - T[:3, 3]
            assert math.degrees(normal_angle(r.pose.normal, T[:3, 2])) < 8.0
            e = offset(SimpleNamespace(pose=r.pose), CirclePose(T[:3, 3], T[:3, 2], 0.0))
            assert float(e @ np.linalg.solve(r.covariance, e)) < CHI2_5_3SIGMA


def test_a_piece_whose_far_end_the_tissue_cuts_is_not_posed_from_its_ends(world):
    """The needle turned 60 deg in its plane either way: one end out of the tissue, the wire entering it ~80 deg
    along, the other end under it (one piece, one end the needle's).  Fitted with the tail and the tip at its ends,
    each reading leaves them farther than ``END_MISS_PX`` from the model's (10-18 px) or lies outside the working
    range (104-120 mm): the hypothesis holds on neither, and the tracker poses no frame from its ends."""
    for turn in (60.0, -60.0):
        tracker = NeedleTracker("ours", LENS, SIZE, NEEDLE, Thresholds())
        for k in range(3):
            img, _ = _frame(world, k, 0.0075, turn, 45.0)
            fit = fit_centre_line(LENS, segment(img, Thresholds(), (0, 0, *SIZE)).pixels)
            for p in circle_poses(fit.ellipse, K, NEEDLE.radius):
                f = cut_arc.ends_fit(p, fit.points, fit.ends, K, NEEDLE.radius, NEEDLE.arc,
                                     sigma_end_px=END_SIGMA_PX)
                if f is None:  # (no fit in front of the camera: nothing to pose from)
                    continue
                z = f.pose.center[2]
                assert f.end_miss_px > END_MISS_PX or not tracker.depth_range[0] <= z <= tracker.depth_range[1]
            r = tracker.process(img, stamp=k / 30)
            assert "from its ends" not in r.note, r.note


@pytest.mark.parametrize("arc_deg", [180.0, 135.0])
@pytest.mark.parametrize("facing", [1.0, -1.0])
def test_the_ends_fit_from_either_side_of_the_plane(arc_deg, facing):
    """Closed form: an exact cut arc of a 180 / 135 deg needle (a 3/8 circle), its seen ends the tail and tip, from a
    start whose normal faces the camera or away from it (the fit turns it back to face the camera; about the turned
    normal the needle's angles run the other way, which a 135 deg needle's ends fit must follow)."""
    arc = math.radians(arc_deg)
    c = np.array([0.003, -0.002, 0.05])
    n = np.array([0.2, 0.3, -1.0]) / np.linalg.norm([0.2, 0.3, -1.0])
    u, v = plane_basis(n)
    a = np.linspace(0.0, arc, 60)
    P = c + 0.0085 * (np.cos(a)[:, None] * u + np.sin(a)[:, None] * v)
    px = P @ K.T
    px = px[:, :2] / px[:, 2:]
    fit = cut_arc.ends_fit(CirclePose(c + 1e-4, facing * n, 0.0085), px[5:55], px[[0, -1]], K, 0.0085, arc,
                           sigma_end_px=END_SIGMA_PX)
    assert fit is not None
    assert np.linalg.norm(fit.pose.center - c) < 1e-5
    assert math.degrees(normal_angle(fit.pose.normal, n)) < 0.1
    assert fit.end_miss_px < 0.01


def _end_terms_loop(X: np.ndarray, n0: np.ndarray, ends: np.ndarray, phis: np.ndarray, radius: float,
                    sigma_end_px: float) -> np.ndarray:
    """The ends' residual rows one parameter set at a time (the oracle of ``cut_arc._residuals``' batched form):
    each model end projected with ``K`` against the seen end, px / ``sigma_end_px``."""
    from surgapp_needle_ar.refine import turned_normals
    u0, v0 = plane_basis(n0)
    rows = []
    for c, n, psi in zip(X[:, :3], turned_normals(X, n0, u0, v0), X[:, 5]):
        u = u0 - (u0 @ n) * n
        u /= np.linalg.norm(u)
        v = np.cross(n, u)
        model = c + radius * (np.cos(psi + phis)[:, None] * u + np.sin(psi + phis)[:, None] * v)
        h = model @ K.T
        rows.append(((h[:, :2] / h[:, 2:] - ends) / sigma_end_px).ravel())
    return np.array(rows)


def test_the_batched_end_terms_are_the_per_row_forms():
    """``cut_arc._residuals``' end terms, computed for all parameter sets at once, equal the per-row loop they replace
    to 1e-12 of their size (the summation order differs, so not to the bit), on seeded finite-difference batches about
    random circles 40-110 mm away; the centre line's terms are the conics' Sampson distances as before."""
    from surgapp.vision.circle_pose import circle_conics, conic_distances
    from surgapp_needle_ar.refine import turned_normals
    rng = np.random.default_rng(5)
    steps = np.array([1e-7, 1e-7, 1e-7, 1e-6, 1e-6, 1e-6])
    for _ in range(40):
        c = np.array([rng.uniform(-0.01, 0.01), rng.uniform(-0.01, 0.01), rng.uniform(0.04, 0.11)])
        n0 = rng.normal(size=3)
        n0 = n0 * -np.sign(n0 @ c) / np.linalg.norm(n0)
        u, v = plane_basis(n0)
        arc = math.radians(rng.uniform(120.0, 180.0))
        a = np.linspace(0.0, arc, 40) + rng.uniform(-math.pi, math.pi)
        P = c + 0.0085 * (np.cos(a)[:, None] * u + np.sin(a)[:, None] * v)
        px = P @ K.T
        px = px[:, :2] / px[:, 2:] + rng.normal(scale=0.3, size=(40, 2))
        phis = np.array([0.0, arc]) if rng.uniform() < 0.5 else np.array([arc, 0.0])
        sigma = 2.0
        res, psi0 = cut_arc._residuals(c, n0, px[3:37], px[[0, -1]], phis, K, 0.0085, sigma)
        x = np.concatenate([c + rng.normal(scale=3e-4, size=3), rng.normal(scale=0.05, size=2), [psi0]])
        X = np.vstack([x, x + np.diag(steps)])
        R = res(X)
        m = 34
        N = turned_normals(X, n0, u, v)
        np.testing.assert_array_equal(R[:, :m], conic_distances(circle_conics(X[:, :3], N, 0.0085, K), px[3:37]) /
                                      cut_arc.SIGMA_PX)
        old = _end_terms_loop(X, n0, px[[0, -1]], phis, 0.0085, sigma)
        np.testing.assert_allclose(R[:, m:], old, rtol=0.0, atol=1e-12 * np.abs(old).max())


def _tilted_two_piece_fits(tilt_deg: float, fits: int, rng: np.random.Generator) -> np.ndarray:
    """``fits`` ends fits of exact two-piece arcs of a 180 deg needle 58 mm away, its plane ``tilt_deg`` from face-on
    (a random azimuth and turn in its plane), 40 centre-line points with 0.1 px noise, the two ends with isotropic
    N(0, ``END_SIGMA_PX``) image noise (the noise ``END_MISS_PX`` is derived for), each started at the truth:
    their ``end_miss_px``."""
    c = np.array([0.004, -0.003, 0.058])
    th = np.concatenate([np.linspace(0.15, 1.0, 20), np.linspace(2.1, math.pi - 0.15, 20)])  # two pieces
    out = []
    for _ in range(fits):
        a, az, psi = math.radians(tilt_deg), rng.uniform(0, 2 * math.pi), rng.uniform(0, 2 * math.pi)
        n = np.array([math.sin(a) * math.cos(az), math.sin(a) * math.sin(az), -math.cos(a)])
        u, v = plane_basis(n)
        ring = np.concatenate([th, [0.0, math.pi]]) + psi
        h = (c + 0.0085 * (np.cos(ring)[:, None] * u + np.sin(ring)[:, None] * v)) @ K.T
        px = h[:, :2] / h[:, 2:]
        pts = px[:40] + rng.normal(0.0, 0.1, (40, 2))
        ends = px[40:] + rng.normal(0.0, END_SIGMA_PX, (2, 2))
        f = cut_arc.ends_fit(CirclePose(c, n, 0.0085), pts, ends, K, 0.0085, math.pi, sigma_end_px=END_SIGMA_PX)
        assert f is not None
        out.append(f.end_miss_px)
    return np.array(out)


@pytest.mark.parametrize("tilt_deg", [0.0, 60.0])
def test_the_right_ends_miss_by_their_image_error_at_any_tilt(tilt_deg):
    """``END_MISS_PX`` is the 3-sigma bound of the larger of two 2-D Gaussian image errors at ``END_SIGMA_PX``
    (0.27 % beyond it): right fits of seeded exact arcs with such end noise leave at most 1 % of 600 beyond it
    (a count above 6 has 0.1 % probability at 0.27 %, Poisson), face-on as tilted 60 deg.  Measured in the needle's
    plane (before) the miss of a d px image error was d z / (f cos alpha), the plane alpha from the ray: at 60 deg
    ~10 % of right fits lay beyond."""
    miss = _tilted_two_piece_fits(tilt_deg, 600, np.random.default_rng(int(tilt_deg) + 18))
    assert np.count_nonzero(miss > END_MISS_PX) <= 6, np.sort(miss)[-8:]


def test_ends_whose_edges_contradict_them_are_not_a_pose(world, monkeypatch):
    """The ends fit holds on one branch, but the wire's edges, fitted with that reading as prior, settle beyond the
    gate of it (stubbed: the edge fit asked with the ends' prior, a Prediction of no track and no age, lands 6 mm
    and 23 deg off it, as needle-sim seed 47's suturing piece read ~2x too deep did): the edges contradict the ends, so
    no frame is posed from its ends (before: the contradicting edge pose was measured "from its ends" once its chain
    of equally shifted frames confirmed it)."""
    real = tracking.edge_pose
    turn = np.array([[1.0, 0.0, 0.0], [0.0, math.cos(0.4), -math.sin(0.4)], [0.0, math.sin(0.4), math.cos(0.4)]])
    asked = []

    def contradicting(*args, **kwargs):
        ef = real(*args, **kwargs)
        prior = kwargs.get("prior")
        if ef is None or prior is None or prior.motion is not None or prior.age_s != 0.0:
            return ef
        asked.append(True)
        pose = CirclePose(ef.pose.center + np.array([0.006, 0.0, 0.0]), turn @ ef.pose.normal, ef.pose.radius)
        return dataclasses.replace(ef, pose=pose)

    monkeypatch.setattr(tracking, "edge_pose", contradicting)
    for case in CASES:
        tracker = NeedleTracker("ours", LENS, SIZE, NEEDLE, Thresholds())
        notes = [tracker.process(_frame(world, k, *case)[0], stamp=k / 30).note for k in range(4)]
        assert "cut arc, from its ends" not in notes, notes
    assert asked  # the ends' edge fit was asked: the case reaches the check
