"""The wire's edge fit (plugins/surgapp_needle_ar/edges.py) against an independent ground truth: images of a
1 mm tube about a circle ray-cast here (sphere tracing the torus's distance function, 3x3 samples per
pixel), not drawn with the plugin's outline model.  From a start 1 mm / 3 deg off, the fit must reach the true
circle far closer than the start, and measure the tube's radius; the outline points must satisfy the
grazing condition that defines them."""

from __future__ import annotations

import functools
import math
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from surgapp.vision.calibration import CameraCalibration
from surgapp.vision.circle_pose import CirclePose, normal_angle, plane_basis
from surgapp_needle_ar.edges import WireWidth, edge_image, fit_edges, outline
from surgapp_needle_ar.ellipse import Lens
from tests.needle_ar.synthetic import pixel_rays, sphere_trace

K = np.array([[477.0, 0, 399.5], [0, 477.0, 299.5], [0, 0, 1]])
SIZE = (800, 600)
LENS = Lens(CameraCalibration(K=K, dist=np.zeros(5), size=SIZE))
RADIUS, RHO = 0.0085, 0.0005
WIRE_BGR, TISSUE_BGR = np.array([60.0, 170.0, 40.0]), np.array([45.0, 50.0, 150.0])


def _circle(seed: int) -> CirclePose:
    rng = np.random.default_rng(seed)
    centre = np.array([rng.uniform(-0.008, 0.008), rng.uniform(-0.006, 0.006), rng.uniform(0.04, 0.06)])
    axis = np.array([*rng.normal(size=2), 0.0])
    normal = Rotation.from_rotvec(math.radians(rng.uniform(15, 50)) * axis / np.linalg.norm(axis)).apply([0, 0, -1.0])
    return CirclePose(centre, normal, RADIUS)


@functools.lru_cache(maxsize=8)
def _image(seed: int) -> np.ndarray:
    """The ray-cast image of ``_circle(seed)`` (rendered once per seed; read-only)."""
    image = _raycast(_circle(seed), seed)
    image.flags.writeable = False
    return image


def _raycast(pose: CirclePose, seed: int, ss: int = 3) -> np.ndarray:
    """The BGR image of a tube of radius RHO about the whole circle (pinhole K), its coverage of each pixel
    from ss x ss rays, over a plain tissue colour, with one grey level of seeded noise.  Rays are cast only
    for pixels within 5 px of the wire (a band drawn along the projected circle)."""
    u, v = plane_basis(pose.normal)
    R = np.column_stack([u, v, pose.normal])  # needle frame -> camera
    ring = pose.points(np.linspace(0, 2 * np.pi, 256, endpoint=False))
    px = ring @ K.T
    px = px[:, :2] / px[:, 2:]
    band = np.zeros((SIZE[1], SIZE[0]), np.uint8)
    wire_px = K[0, 0] * 2 * RHO / pose.center[2]
    cv2.polylines(band, [np.round(px * 4).astype(np.int32)], True, 1, int(4 * (wire_px + 10)), shift=2)
    ys, xs = np.nonzero(band)
    o = -pose.center @ R  # the camera centre in the needle frame
    rays = pixel_rays(xs, ys, K, ss) @ R

    def distance(p: np.ndarray) -> np.ndarray:  # to the torus (sqrt(x^2 + y^2) - r)^2 + z^2 = rho^2
        return np.hypot(np.hypot(p[:, 0], p[:, 1]) - RADIUS, p[:, 2]) - RHO

    r0 = np.linalg.norm(pose.center)
    hit = sphere_trace(o, rays, distance, np.full(len(rays), r0 - RADIUS - 2 * RHO), r0 + RADIUS + 2 * RHO)
    cover = hit.reshape(len(xs), ss * ss).mean(axis=1)
    img = np.tile(TISSUE_BGR, (SIZE[1], SIZE[0], 1))
    img[ys, xs] = cover[:, None] * WIRE_BGR + (1 - cover[:, None]) * TISSUE_BGR
    img += np.random.default_rng(seed).normal(scale=1.0, size=img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def _start(truth: CirclePose, seed: int, mm: float = 1.0, deg: float = 3.0) -> CirclePose:
    rng = np.random.default_rng(seed + 100)
    axis = np.cross(truth.normal, rng.normal(size=3))
    turn = Rotation.from_rotvec(math.radians(deg) * axis / np.linalg.norm(axis))
    off = rng.normal(size=3)
    return CirclePose(truth.center + mm * 1e-3 * off / np.linalg.norm(off), turn.apply(truth.normal), RADIUS)


def _errors(pose: CirclePose, truth: CirclePose) -> tuple[float, float]:
    return 1e3 * float(np.linalg.norm(pose.center - truth.center)), math.degrees(normal_angle(pose.normal, truth.normal))


def test_outline_points_graze_the_tube():
    """Each outline point is rho from the circle's axis point, across its tangent, and its line of sight
    touches the tube there (the ray is perpendicular to the tube's surface normal)."""
    pose = _circle(1)
    ang = np.linspace(0, 2 * np.pi, 25)
    Q, P = outline(pose.center[None], pose.normal[None], RADIUS, RHO, ang, plane_basis(pose.normal)[0])
    u, v = plane_basis(pose.normal)
    tangent = -np.sin(ang)[:, None] * u + np.cos(ang)[:, None] * v
    for side in (0, 1):
        d = Q[0, side] - P[0]
        np.testing.assert_allclose(np.linalg.norm(d, axis=1), RHO, rtol=1e-9)
        np.testing.assert_allclose(np.sum(d * tangent, axis=1), 0.0, atol=1e-12)
        np.testing.assert_allclose(np.sum(d * Q[0, side], axis=1) / (RHO * np.linalg.norm(Q[0, side], axis=1)), 0.0,
                                   atol=1e-9)
    assert np.all(np.linalg.norm(Q[0, 0] - Q[0, 1], axis=1) > 1.9 * RHO)  # the two sides, not one point twice


@pytest.mark.parametrize("seed", [0, 3, 5])
def test_a_whole_arc_fit_to_its_edges_reaches_the_raycast_truth(seed):
    """160 degrees of a ray-cast tube: from 1 mm / 3 deg off, the fit with the width free lands within
    0.35 mm / 1 deg (seeds 0-5 measured 0.02-0.28 mm, 0.08-0.64 deg) and measures the tube's radius within
    3 %; the edges lie within 0.2 px RMS of the fitted outline."""
    truth = _circle(seed)
    image = _image(seed)
    ang = np.radians(np.linspace(10, 170, 40)) + seed
    ef = fit_edges(edge_image(image), LENS, _start(truth, seed), RHO, ang, free_width=True)
    mm, deg = _errors(ef.pose, truth)
    assert mm < 0.35 and deg < 1.0, (mm, deg)
    assert abs(ef.rho / RHO - 1) < 0.03
    assert ef.rms_px < 0.2 and ef.kept >= 70


def test_a_cut_arc_with_the_known_width_is_pulled_toward_the_truth():
    """100 degrees of the tube, the width fixed at the truth's: from 1 mm / 3 deg off the fit ends closer in
    centre and within 1.5 deg (seeds 0-5 measured 0.32-0.73 mm, 0.5-1.1 deg): the edges' separation fixes
    part of what the short arc's centre line leaves open."""
    seed = 4
    truth = _circle(seed)
    start = _start(truth, seed)
    ang = np.radians(np.linspace(10, 110, 30)) + seed
    ef = fit_edges(edge_image(_image(seed)), LENS, start, RHO, ang)
    mm, deg = _errors(ef.pose, truth)
    assert mm < 0.8 * _errors(start, truth)[0] and deg < 1.5, (mm, deg)


def test_wire_width_is_the_median_of_plausible_whole_arcs():
    w = WireWidth(0.0005, keep=3)
    assert w.value == 0.0005
    for rho in (0.00052, 0.0002, 0.00051, 0.00053, 0.00054):  # 0.0002: a failed fit, ignored
        w.add(rho)
    assert w.value == pytest.approx(0.00053)


def test_too_few_edges_is_a_value_error():
    blank = SimpleNamespace(values=np.zeros((600, 800), np.float32), x0=0, y0=0)
    with pytest.raises(ValueError, match="edge points"):
        fit_edges(blank, LENS, _circle(0), RHO, np.linspace(0, 3, 30))


@pytest.mark.parametrize("free_width", [False, True])
def test_the_levenberg_marquardt_reaches_scipys_minimum_of_the_same_offsets(free_width):
    """The edge fit's hand-written Levenberg-Marquardt against scipy's least_squares (the oracle) minimising
    the same objective -- the measured edge points' offsets along the outline's normals, the outline from
    ``outline`` (checked above against the grazing condition) and a plain pinhole projection written here --
    from the same start, on edges measured once in a ray-cast image."""
    from scipy.optimize import least_squares
    from surgapp_needle_ar.edges import _EdgeData, _lm, measure_edges

    truth = _circle(1)
    image = _image(1)
    start = _start(truth, 1, mm=0.3, deg=1.0)
    ang = np.radians(np.linspace(10, 160, 30)) + 1
    ref = plane_basis(start.normal)[0]
    edges = measure_edges(edge_image(image), LENS, start, RHO, ang, ref, search_px=6.0)
    ok = np.isfinite(edges[..., 0])
    side, k = np.nonzero(ok)
    data = _EdgeData(edges[ok], 1.0 - 2.0 * side, ang[k]).with_normals(start, RHO, ref, K)
    pose, _, rho, _, _ = _lm(start, data, K, RHO, ref, 50, None, 0.5, 1.0, free_width)

    n0 = start.normal
    u0, v0 = plane_basis(n0)

    def fun(x):
        n = Rotation.from_rotvec(x[3] * v0 - x[4] * u0).apply(n0)
        Q, _ = outline(x[None, :3], n[None], RADIUS, RHO * math.exp(x[5]) if free_width else RHO, ang, ref)
        q = Q[0][side, k] @ K.T
        return np.sum((data.E - q[:, :2] / q[:, 2:]) * data.m, axis=1)

    x0 = np.concatenate([start.center, [0.0, 0.0, 0.0] if free_width else [0.0, 0.0]])
    sol = least_squares(lambda x: fun(np.append(x, 0.0) if not free_width else x), x0, method="lm",
                        x_scale=np.array([1e-3, 1e-3, 1e-3, 1e-2, 1e-2] + ([1e-2] if free_width else [])),
                        xtol=1e-12, ftol=1e-12)
    x = np.append(sol.x, 0.0) if not free_width else sol.x
    oracle = CirclePose(x[:3], Rotation.from_rotvec(x[3] * v0 - x[4] * u0).apply(n0), RADIUS)
    mm, deg = _errors(pose, oracle)
    # the loop stops once a step's predicted gain is below 1e-4 of the cost: in this image's flat valley of
    # width against depth (width free) that leaves 5.7 um / 0.027 deg, a fifteenth of the fit's own error here
    # (~90 um / 0.65 deg from the truth); with a 1e-8 stop the same loop ends 0.2 um from scipy's minimum
    assert mm < 1e-2 and deg < 0.05, (mm, deg)
    if free_width:
        assert rho == pytest.approx(RHO * math.exp(x[5]), rel=1e-3)


def _oracle(ef, measured_at: CirclePose, rho: float, free_width: bool, prior=None, lateral: float = 1.0) -> tuple:
    """scipy's least_squares on the objective ``fit_edges`` minimises, written out here from ``outline`` and a
    plain pinhole: the kept edge points' offsets from their side's outline along its normal where they were
    measured (at ``measured_at``, the last measurement's pose) / 0.5 px, and the prior's centre (along and
    across the line of sight) and normal terms."""
    from scipy.optimize import least_squares

    n0 = measured_at.normal
    u0, v0 = plane_basis(n0)
    ref = ef.ref  # the fit's angles are measured from its start pose's in-plane direction
    side = (ef.sides < 0).astype(int)  # outline's side index: +1 -> 0, -1 -> 1
    rows = np.arange(len(side))

    def image(c, n, r):
        Q, _ = outline(c[None], n[None], RADIUS, r, ef.angles, ref)
        q = Q[0] @ K.T
        return q[..., :2] / q[..., 2:]

    q = image(measured_at.center, n0, rho)
    m = q[0] - q[1]
    m /= np.linalg.norm(m, axis=1, keepdims=True)

    def pose_of(x):
        return x[:3], Rotation.from_rotvec(x[3] * u0 + x[4] * v0).apply(n0)

    def fun(x):
        c, n = pose_of(x)
        q = image(c, n, rho * math.exp(x[5]))
        r = np.sum((ef.points - q[side, rows]) * m, axis=1) / 0.5
        if prior is None:
            return r
        p = prior.pose
        d = c - p.center
        ray = p.center / np.linalg.norm(p.center)
        along = d @ ray
        across = (d - along * ray)[:2] / lateral
        pn = p.normal if p.normal @ n >= 0 else -p.normal
        return np.concatenate([r, [along / prior.sigma_m], across / prior.sigma_m, np.cross(pn, n) / prior.sigma_rad])

    x0 = np.concatenate([measured_at.center, [0.0, 0.0, 0.0]])
    wrap = (lambda x: fun(x)) if free_width else (lambda x: fun(np.append(x, 0.0)))
    sol = least_squares(wrap, x0 if free_width else x0[:5], method="lm",
                        x_scale=np.array([1e-3] * 3 + [1e-2] * (3 if free_width else 2)), xtol=1e-14, ftol=1e-14)
    x = sol.x if free_width else np.append(sol.x, 0.0)
    c, n = pose_of(x)
    return CirclePose(c, n, RADIUS), rho * math.exp(x[5])


@pytest.mark.parametrize("case", ["whole arc, width free", "cut arc, width fixed, with a prior"])
def test_the_fast_fit_stops_at_the_oracles_minimum(case):
    """What the speed-ups could lose silently: ``fit_edges`` with the settings the tracker uses (a whole arc:
    one measurement within 2 px, width free; a cut arc: three measurements from 8 px, the learned width fixed,
    the track's prior) stops where scipy's least_squares finds the minimum of the same objective on the same
    kept edge points -- within 3 um and 0.02 deg (the fit's own accuracy is ~100 um) -- and near the truth."""
    seed = 1
    truth = _circle(seed)
    image = edge_image(_image(seed))
    whole = case.startswith("whole")
    if whole:
        ang = np.radians(np.linspace(10, 170, 50)) + seed
        start = _start(truth, seed, mm=0.1, deg=0.3)  # about a whole arc's closed form
        ef = fit_edges(image, LENS, start, RHO, ang, rounds=1, search_px=2.0, free_width=True)
        prior = None
    else:
        ang = np.radians(np.linspace(10, 110, 30)) + seed
        start = _start(truth, seed, mm=0.6, deg=2.0)
        prior = SimpleNamespace(pose=_start(truth, seed + 7, mm=0.5, deg=2.0), sigma_m=0.002,
                                sigma_rad=math.radians(8.0))
        ef = fit_edges(image, LENS, start, RHO, ang, rounds=3, search_px=8.0, prior=prior, lateral=10.0)
    assert ef.measured_at is not None and (not whole or ef.measured_at is start)
    oracle, rho = _oracle(ef, ef.measured_at, RHO, whole, prior, lateral=1.0 if whole else 10.0)
    mm, deg = _errors(ef.pose, oracle)
    assert mm < 3e-3 and deg < 0.02, (mm, deg)
    if whole:
        assert ef.rho == pytest.approx(rho, rel=2e-3)
    assert _errors(ef.pose, truth)[0] < (0.35 if whole else 0.8 * _errors(start, truth)[0])


def test_the_seen_arcs_unwrap_matches_numpys():
    """``arc_angles.unwrapped_from`` (the seen angles unwrapped at their one jump) against ``np.unwrap`` of the
    rolled angles, the oracle: the same values to the bit on random arcs of every span, wrapping across +-pi
    or not, and on scattered angles (half of the arcs wrap: leaving out the correction, or shifting the other
    side of the jump, fails it)."""
    from surgapp_needle_ar.arc_angles import unwrapped_from

    rng = np.random.default_rng(5)
    for k in range(2000):
        n = int(rng.integers(5, 120))
        if k % 5 == 0:
            a = np.sort(rng.uniform(-math.pi, math.pi, n))
        else:
            x = rng.uniform(-math.pi, math.pi) + rng.uniform(0.0, rng.uniform(0.3, 2 * math.pi - 0.05), n)
            a = np.sort(np.arctan2(np.sin(x), np.cos(x)))
        g = int(np.argmax(np.diff(np.concatenate([a, a[:1] + 2 * math.pi]))))
        assert np.array_equal(unwrapped_from(a, g), np.unwrap(np.roll(a, -(g + 1))))


def test_the_three_forms_of_the_tube_outline_agree():
    """The outline written three times for speed (``outline`` batched, ``_outline_one`` on one circle's
    scalars, ``_CircleFrame`` in the turned frame for the fit's steps) gives the same points: camera points to
    1e-15 m, pixels to 1e-9 px, at random poses and for a turned frame (centre moved, normal rotated)."""
    from surgapp_needle_ar.edges import _CircleFrame, _outline_one, outline
    rng = np.random.default_rng(11)
    K = np.array([[600.0, 0, 400], [0, 600, 300], [0, 0, 1]])
    for _ in range(20):
        n = rng.normal(size=3)
        n /= np.linalg.norm(n)
        c = np.array([rng.uniform(-0.01, 0.01), rng.uniform(-0.01, 0.01), rng.uniform(0.03, 0.07)])
        pose, ref, rho = CirclePose(c, n, 0.0085), rng.normal(size=3), rng.uniform(0.0003, 0.0007)
        angles = np.sort(rng.uniform(0, np.pi, 20))
        Q, _ = outline(c[None], n[None], pose.radius, rho, angles, ref)
        np.testing.assert_allclose(_outline_one(pose, rho, angles, ref), Q[0].reshape(-1, 3), rtol=0, atol=1e-15)
        frame = _CircleFrame(pose, ref, K)
        X = np.concatenate([c + rng.normal(0, 1e-3, 3), rng.normal(0, 0.05, 2)])[None]
        turned = frame.W @ frame.turn(X)[0]  # camera <- the turned circle frame (u, v, n)
        Q, _ = outline(X[:, :3], turned[:, 2][None], pose.radius, rho, angles, turned[:, 0])
        h = Q[0].reshape(-1, 3) @ K.T
        px = frame.pixels(X, rho, np.tile(angles, 2), np.repeat([1.0, -1.0], len(angles)))[0]
        np.testing.assert_allclose(px, h[:, :2] / h[:, 2:], rtol=0, atol=1e-9)


def test_wire_width_is_numpys_median_of_the_kept_radii_however_many():
    """The running median (kept sorted as radii come) against ``np.median`` of the last ``keep`` plausible radii, to
    the bit, bounded and unbounded (``tracking._cut_width`` keeps every long arc of a sequence)."""
    rng = np.random.default_rng(19)
    for keep in (1, 2, 15, 10 ** 9):
        w, kept = WireWidth(0.0005, keep=keep), []
        for rho in rng.normal(0.0005, 0.00012, size=400):
            w.add(rho)
            if 0.7 * 0.0005 <= rho <= 1.4 * 0.0005:
                kept = (kept + [float(rho)])[-keep:]
            assert w.value == (float(np.median(kept)) if kept else 0.0005)
