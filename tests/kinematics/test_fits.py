"""Least-squares fits against closed-form cases: exact primitives, known noise levels, arcs, orientation
and degenerate input."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from surgapp.kinematics.fits import FitError, fit_circle_3d, fit_line_3d, fit_plane, fit_sphere


def _frame(rng):
    return Rotation.random(random_state=rng).as_matrix(), rng.uniform(-0.5, 0.5, 3)


def _circle(rng, n, radius, arc, noise=0.0):
    R, c = _frame(rng)
    t = np.linspace(0.0, arc, n)
    local = np.column_stack([radius * np.cos(t), radius * np.sin(t), np.zeros(n)])
    return local @ R.T + c + rng.normal(0, noise, (n, 3)), c, R[:, 2]


@pytest.mark.parametrize("seed", range(5))
def test_exact_circle_arc_is_recovered(seed):
    rng = np.random.default_rng(seed)
    P, c, n = _circle(rng, 25, rng.uniform(0.02, 0.3), np.radians(rng.uniform(40, 180)))
    fit = fit_circle_3d(P, ordered=True)
    np.testing.assert_allclose(fit.centre, c, atol=1e-9)
    np.testing.assert_allclose(fit.normal, n, atol=1e-9)  # counter-clockwise points: +z of the frame
    assert fit.rms < 1e-9 and fit.rms_plane < 1e-9
    reversed_fit = fit_circle_3d(P[::-1], ordered=True)
    np.testing.assert_allclose(reversed_fit.normal, -n, atol=1e-9)


def test_noisy_circle_residual_matches_the_noise_and_beats_the_algebraic_start():
    rng = np.random.default_rng(7)
    sigma = 2.5e-4
    P, c, n = _circle(rng, 400, 0.15, np.radians(120), noise=sigma)
    fit = fit_circle_3d(P, ordered=True)
    # 3D noise of sigma per axis: distance to the circle has RMS sigma * sqrt(2) (radial + normal)
    assert fit.rms == pytest.approx(sigma * np.sqrt(2), rel=0.1)
    assert np.linalg.norm(fit.centre - c) < 1e-3
    assert np.degrees(np.arccos(abs(fit.normal @ n))) < 0.2
    assert fit.arc_deg == pytest.approx(120, abs=2)


@pytest.mark.parametrize("seed", range(4))
def test_sphere_from_a_small_cap(seed):
    rng = np.random.default_rng(seed)
    c, r = rng.uniform(-0.3, 0.3, 3), 0.02
    d = Rotation.random(random_state=rng).apply(np.array([0.0, 0.0, 1.0]))
    dirs = Rotation.from_rotvec(rng.uniform(-0.8, 0.8, (200, 3)) * [1, 1, 0]).apply(np.array([0.0, 0.0, 1.0]))
    R = Rotation.align_vectors([d], [[0.0, 0.0, 1.0]])[0]
    P = c + r * R.apply(dirs)
    fit = fit_sphere(P)
    np.testing.assert_allclose(fit.centre, c, atol=1e-9)
    assert fit.radius == pytest.approx(r, abs=1e-9) and fit.rms < 1e-9
    noisy = fit_sphere(P + rng.normal(0, 1e-4, P.shape))
    assert np.linalg.norm(noisy.centre - c) < 2e-3 and noisy.rms == pytest.approx(1e-4, rel=0.2)


def test_line_and_plane_closed_form():
    rng = np.random.default_rng(3)
    p0, d = rng.normal(size=3), Rotation.random(random_state=rng).apply([1.0, 0.0, 0.0])
    s = np.linspace(-0.1, 0.1, 50)
    P = p0 + np.outer(s, d)
    line = fit_line_3d(P, ordered=True)
    np.testing.assert_allclose(line.direction, d, atol=1e-12)
    assert line.distances(p0[None])[0] < 1e-12 and line.rms < 1e-12
    assert fit_line_3d(P[::-1], ordered=True).direction @ d == pytest.approx(-1.0)
    # a known off-line offset: points at distance 1 mm on either side give RMS 1 mm
    perp = np.cross(d, [0.0, 0.0, 1.0])
    perp /= np.linalg.norm(perp)
    Q = np.vstack([P + 1e-3 * perp, P - 1e-3 * perp])
    assert fit_line_3d(Q).rms == pytest.approx(1e-3, rel=1e-9)
    R, c = _frame(rng)
    xy = rng.uniform(-0.1, 0.1, (100, 2))
    plane_pts = np.column_stack([xy, rng.choice([-5e-4, 5e-4], 100)]) @ R.T + c
    plane = fit_plane(plane_pts)
    assert abs(plane.normal @ R[:, 2]) == pytest.approx(1.0, abs=1e-4)
    assert plane.rms == pytest.approx(5e-4, rel=0.05)


def test_degenerate_input_is_named():
    with pytest.raises(FitError, match="collinear"):
        fit_circle_3d(np.outer(np.linspace(0, 1, 10), [1.0, 2.0, 3.0]))
    with pytest.raises(FitError, match="coplanar"):
        fit_sphere(np.column_stack([np.random.default_rng(0).normal(size=(20, 2)), np.zeros(20)]))
    with pytest.raises(FitError, match="at least 4 points, got 3"):
        fit_sphere(np.eye(3))
    with pytest.raises(FitError, match="NaN"):
        fit_line_3d(np.array([[0.0, 0, 0], [np.nan, 0, 0]]))
    with pytest.raises(FitError, match=r"\(N, 3\)"):
        fit_plane(np.zeros((5, 2)))
