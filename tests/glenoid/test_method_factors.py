"""Quality factors against hand-computed values on constructed point sets."""

import numpy as np
import pytest

from surgapp_glenoid.factors import FACTOR_NAMES, factors_from_inliers, line_spread


def _rotate(points, deg, shift=(0.0, 0.0)):
    a = np.radians(deg)
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    return points @ R.T + np.asarray(shift)


def test_collinear_points_have_zero_spread():
    x = np.linspace(0, 0.1, 25)
    for deg in (0, 37, 90):   # including a vertical line, where y-on-x regression fails
        pts = _rotate(np.column_stack([x, np.zeros_like(x)]), deg, (0.03, 0.05))
        assert line_spread(pts) == pytest.approx(0.0, abs=1e-12)


def test_two_parallel_rows():
    """Rows at y = +-a about the x axis: TLS line is the x axis, signed distances +-a -> sigma = a;
    unsigned distances are all a -> sigma = 0 (why f2 uses signed distances)."""
    a = 0.004
    x = np.linspace(0, 0.1, 30)
    pts = np.vstack([np.column_stack([x, np.full_like(x, a)]), np.column_stack([x, np.full_like(x, -a)])])
    pts = _rotate(pts, 63, (0.02, 0.01))
    assert line_spread(pts) == pytest.approx(a, rel=1e-9)
    assert line_spread(pts, distances="unsigned") == pytest.approx(0.0, abs=1e-12)


def test_spread_of_a_uniform_rectangle():
    """Points on a W x H grid (W > H): spread = std of the short coordinate, any rotation."""
    xs, ys = np.meshgrid(np.linspace(0, 0.12, 13), np.linspace(0, 0.04, 5))
    pts = np.column_stack([xs.ravel(), ys.ravel()])
    expected = np.std(ys.ravel())
    for deg in (0, 20, 135):
        assert line_spread(_rotate(pts, deg)) == pytest.approx(expected, rel=1e-9)


def test_factor_vector_units_and_clipping():
    pts = np.column_stack([np.linspace(0, 0.1, 10), np.r_[np.zeros(5), np.full(5, 0.01)], np.zeros(10)])
    errors = np.linspace(0.5, 1.5, 10)   # mean 1.0
    f = factors_from_inliers(pts, errors, ransac_reproj_px=6.0)
    assert f[0] == 10
    assert f[2] == pytest.approx(1.0)
    assert f[1] == pytest.approx(1000 * line_spread(pts[:, :2]))     # millimetres
    assert 0 < f[1] < 5
    clipped = factors_from_inliers(pts, errors + 10.0, ransac_reproj_px=6.0)
    assert clipped[2] == 6.0
    assert FACTOR_NAMES == ("f1_inliers", "f2_spread_mm", "f3_reproj_px")


def test_bad_inputs():
    with pytest.raises(ValueError, match="at least one"):
        factors_from_inliers(np.zeros((0, 3)), np.zeros(0), 6.0)
    with pytest.raises(ValueError, match="reprojection errors"):
        factors_from_inliers(np.zeros((3, 3)), np.zeros(2), 6.0)

