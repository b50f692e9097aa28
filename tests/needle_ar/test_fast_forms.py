"""The forms written for speed against the plain numpy forms they replace (written out here): the same values to
the bit where the speed-up claims it (3-vector work on Python scalars, the span's unwrap, the remembered candidate
geometry), to rounding where it does not (the ellipse's Sampson distances in its own axes)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from surgapp.vision.circle_pose import CirclePose, Ellipse, conic_distances, normal_angle, plane_basis
from surgapp_needle_ar import disambiguation as dis
from surgapp_needle_ar.arc_angles import largest_gap
from surgapp_needle_ar.ellipse import ArcFit, _residuals
from tests.rounding import assert_rounding_equal

K = np.array([[477.0, 0, 399.5], [0, 477.0, 299.5], [0, 0, 1]])


def _plane_basis_numpy(normal, ref=None):
    n = np.asarray(normal, dtype=float)
    n = n / np.linalg.norm(n)
    r = np.array([1.0, 0.0, 0.0]) if ref is None else np.asarray(ref, dtype=float)
    u = r - (r @ n) * n
    if np.linalg.norm(u) < 1e-9:
        r = np.array([0.0, 1.0, 0.0])
        u = r - (r @ n) * n
    u /= np.linalg.norm(u)
    return u, np.cross(n, u)


def _normal_angle_numpy(n1, n2):
    a, b = np.asarray(n1, dtype=float), np.asarray(n2, dtype=float)
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    return float(math.atan2(np.linalg.norm(np.cross(a, b)), abs(a @ b)))


def test_plane_basis_and_normal_angle_on_scalars_are_numpys_to_the_bit():
    rng = np.random.default_rng(3)
    for k in range(5000):
        n = rng.normal(size=3) * rng.uniform(0.01, 100.0)
        if k % 500 == 0:
            n = np.array([1.0, 1e-13, 0.0])  # u falls back to the y axis
        ref = rng.normal(size=3) if k % 2 else None
        for got, want in zip(plane_basis(n, ref), _plane_basis_numpy(n, ref)):
            assert np.array_equal(got, want)
        m = rng.normal(size=3)
        assert normal_angle(n, m) == _normal_angle_numpy(n, m)
    with np.errstate(all="ignore"):  # a zero normal: nan, as numpy's 0 / 0 gives (no exception)
        assert np.isnan(plane_basis(np.zeros(3))[0]).all() and math.isnan(normal_angle(np.zeros(3), np.ones(3)))


def test_the_ellipse_residuals_are_the_conics_sampson_distances():
    rng = np.random.default_rng(4)
    for _ in range(200):
        e = Ellipse(rng.uniform(100, 700), rng.uniform(100, 500), rng.uniform(20, 200), 0.0, rng.uniform(0, 180))
        e = Ellipse(e.cx, e.cy, e.a, e.a * rng.uniform(0.2, 1.0), e.theta_deg)
        pts = e.points(60) + rng.normal(scale=2.0, size=(60, 2))
        np.testing.assert_allclose(_residuals(e, pts), np.abs(conic_distances(e.conic(), pts)), rtol=1e-9,
                                   atol=1e-12)


def test_the_span_cost_and_the_remembered_geometry_are_the_plain_forms():
    rng = np.random.default_rng(5)
    needle = dis.NeedleGeometry(0.0085, 0.001, math.pi)
    for k in range(300):
        n = rng.normal(size=3)
        n = -np.sign(n[2]) * n / np.linalg.norm(n) if n[2] != 0 else np.array([0.0, 0.0, -1.0])
        pose = CirclePose(np.array([rng.uniform(-0.01, 0.01), rng.uniform(-0.01, 0.01), rng.uniform(0.03, 0.08)]),
                          n, 0.0085)
        ang = rng.uniform(-math.pi, math.pi) + np.sort(rng.uniform(0, rng.uniform(0.5, 2 * math.pi), 40))
        X = pose.points(ang)
        # the span the plain way: sorted from the largest gap, rolled, np.unwrap
        u, v = plane_basis(pose.normal)
        d = X - pose.center
        s = np.sort(np.arctan2(d @ v, d @ u))
        g = int(np.argmax(np.diff(np.concatenate([s, s[:1] + 2 * math.pi]))))
        assert g == largest_gap(s)
        a = np.unwrap(np.roll(s, -(g + 1)))
        span = float(a.max() - a.min())
        over = max(0.0, span - needle.arc) / math.radians(10.0)
        assert dis._span_cost(X, pose, needle) == over ** 2 + ((span - needle.arc) / math.radians(25.0)) ** 2
    # the geometry remembered for a (fit, pose) pair is the one computed afresh, and another pose is not confused
    px = X @ K.T
    px = px[:, :2] / px[:, 2:]
    fit = ArcFit(Ellipse(400, 300, 80, 60, 0), px, np.full(len(px), 7.0), px[[0, -1]], 3.0)
    other = CirclePose(pose.center * 1.1, pose.normal, pose.radius)
    first = dis.image_cost(fit, pose, K, needle)
    assert dis.width_scale(fit, pose, K, needle) == pytest.approx(
        7.0 / np.median(dis.predicted_widths(dis.backproject(px, pose, K), pose, needle, K)), rel=0, abs=0)
    assert dis.width_scale(fit, other, K, needle) == float(
        7.0 / np.median(dis.predicted_widths(dis.backproject(px, other, K), other, needle, K)))
    assert dis.image_cost(fit, pose, K, needle) == first
    for p in (pose, other, CirclePose(pose.center * 0.9, pose.normal, pose.radius)):  # remembered or not
        assert np.array_equal(dis.seen_points(fit, p, K), dis.backproject(px, p, K))
    # a pose changed in place is another key (never a stale answer), and the remembered arrays are read-only
    moved = CirclePose(pose.center.copy(), pose.normal.copy(), pose.radius)
    dis.width_scale(fit, moved, K, needle)
    moved.center[2] *= 1.2
    assert dis.width_scale(fit, moved, K, needle) == float(
        7.0 / np.median(dis.predicted_widths(dis.backproject(px, moved, K), moved, needle, K)))
    with pytest.raises(ValueError):
        dis.seen_points(fit, pose, K)[0, 0] = 0.0


def _plane_family_plain(points, widths, K, radius, rho, in_order=False):
    """``arc_fit.plane_family`` the plain way (its session-14 form): the axis rays cut each grid plane in 3-D points
    (G, M, 3), their in-plane coordinates by einsum, and the algebraic circle's normal equations by einsum, or
    (``in_order``) summed point after point in a Python loop."""
    from surgapp_needle_ar import arc_fit
    Kinv = np.linalg.inv(K)
    f = math.sqrt(K[0, 0] * K[1, 1])
    rays = np.column_stack([points, np.ones(len(points))]) @ Kinv.T
    rn = rays @ arc_fit._GRID.T
    front = np.all(rn > 1e-3, axis=0)
    N, rn = arc_fit._GRID[front], rn[:, front]
    X = rays[None, :, :] / rn.T[:, :, None]
    U = np.cross(N, np.array([0.0, 1.0, 0.0]))
    U /= np.linalg.norm(U, axis=1, keepdims=True)
    V = np.cross(N, U)
    x, y = np.einsum("gmk,gk->gm", X, U), np.einsum("gmk,gk->gm", X, V)
    A = np.stack([2 * x, 2 * y, np.ones_like(x)], axis=2)
    q = x * x + y * y
    if in_order:
        ata, atb = A[:, 0, :, None] * A[:, 0, None, :], A[:, 0, :] * q[:, 0, None]
        for m in range(1, A.shape[1]):
            ata, atb = ata + A[:, m, :, None] * A[:, m, None, :], atb + A[:, m, :] * q[:, m, None]
    else:
        ata, atb = np.einsum("gmi,gmj->gij", A, A), np.einsum("gmi,gm->gi", A, q)
    sol = np.linalg.solve(ata, atb[..., None])
    a, b, c = sol[:, 0, 0], sol[:, 1, 0], sol[:, 2, 0]
    r2 = c + a * a + b * b
    r = np.sqrt(np.maximum(r2, 1e-30))
    scale = radius / r
    z = X[:, :, 2] * scale[:, None]
    shape = (np.hypot(x - a[:, None], y - b[:, None]) - r[:, None]) * scale[:, None] * f / z / arc_fit.CENTRE_SIGMA_PX
    width = np.log(widths[None, :] * z / (2.0 * rho * f)) / arc_fit.WIDTH_SIGMA
    score = np.where(r2 > 0, np.mean(shape * shape, axis=1) + np.mean(width * width, axis=1), np.inf)
    return scale[:, None] * (a[:, None] * U + b[:, None] * V + N), -N, score


def test_the_plane_family_is_the_plain_per_plane_circle_fit_and_finds_a_drawn_arc():
    """The family's normal equations summed point by point from (M, G) arrays and its planes' axes computed once,
    against the plain form with those sums in a loop, point after point: the same planes, centres and scores to the
    bit (and to rounding against the plain form's einsums, which numpy 2.4 sums in the same order, so that the
    tracker's results did not move); and on an arc of a known circle of 80 deg or more (its axis points and wire widths
    projected exactly) one of the family's three best distinct minima (the starts ``readings`` refines) lies within
    4 deg of the true plane (the grid's normals are ~2.4 deg apart; shorter arcs leave a family of circles open)."""
    from surgapp_needle_ar import arc_fit
    rng = np.random.default_rng(15)
    for k in range(40):
        n = rng.normal(size=3)
        n[2] = -abs(n[2]) - 0.3
        n /= np.linalg.norm(n)
        pose = CirclePose(np.array([rng.uniform(-0.01, 0.01), rng.uniform(-0.01, 0.01), rng.uniform(0.03, 0.08)]),
                          n, 0.0085)
        m = int(rng.integers(10, 48))
        span = rng.uniform(0.9, 2.6)
        ang = rng.uniform(-math.pi, math.pi) + np.linspace(0, span, m)
        X = pose.points(ang)
        px = X @ K.T
        px = px[:, :2] / px[:, 2:]
        widths = 2 * 0.0005 * K[0, 0] / X[:, 2]  # the tube's apparent width at each point's depth
        if k % 2:  # measured: noise on both
            px = px + rng.normal(scale=0.2, size=px.shape)
            widths = widths * np.exp(rng.normal(scale=0.03, size=m))
        prof = arc_fit.WireProfile(px, widths)
        c0, n0, s0 = _plane_family_plain(px, widths, K, 0.0085, 0.0005, in_order=True)
        c1, n1, s1 = arc_fit.plane_family(prof, K, 0.0085, 0.0005)
        assert_rounding_equal(n1, n0)
        assert_rounding_equal(c1, c0)
        assert_rounding_equal(s1, s0)
        ce, _, se = _plane_family_plain(px, widths, K, 0.0085, 0.0005)
        fin = np.isfinite(se)
        assert np.array_equal(fin, np.isfinite(s1))
        np.testing.assert_allclose(c1, ce, rtol=0, atol=1e-9)
        np.testing.assert_allclose(s1[fin], se[fin], rtol=1e-6)
        if k % 2 == 0 and span >= math.radians(80):
            starts = []
            for g in np.argsort(s1):
                if len(starts) == arc_fit.STARTS:
                    break
                if all(normal_angle(n1[g], n1[j]) > arc_fit.DISTINCT for j in starts):
                    starts.append(g)
            assert min(math.degrees(normal_angle(n1[g], pose.normal)) for g in starts) < 4.0
