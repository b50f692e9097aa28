"""The closed-form circle pose against projected circles (truth by construction) and OpenCV's ellipse fit."""

import numpy as np
import pytest

from surgapp.vision.circle_pose import CirclePose, Ellipse, circle_poses, cross3, fit_ellipse, normal_angle
from tests.rounding import assert_rounding_equal

K = np.array([[477.0, 0, 399.5], [0, 477.0, 299.5], [0, 0, 1]])


def _project(P):
    x = P @ K.T
    return x[:, :2] / x[:, 2:]


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4, 5])
def test_one_solution_is_the_circle(seed):
    rng = np.random.default_rng(seed)
    n = rng.normal(size=3)
    n /= np.linalg.norm(n)
    n = -n if n[2] > 0 else n
    if abs(n[2]) < 0.3:  # keep the plane away from edge-on
        n[2] -= 0.5
        n /= np.linalg.norm(n)
    C = np.array([rng.uniform(-0.01, 0.01), rng.uniform(-0.01, 0.01), rng.uniform(0.03, 0.07)])
    truth = CirclePose(C, n, 0.0085)
    e = fit_ellipse(_project(truth.points(np.linspace(0, 2 * np.pi, 360, endpoint=False))))
    a, b = circle_poses(e, K, 0.0085)
    errs = [(np.linalg.norm(p.center - C), normal_angle(p.normal, n)) for p in (a, b)]
    best = min(errs)
    assert best[0] < 1e-6 and best[1] < 1e-5
    for p in (a, b):  # both solutions project onto the same ellipse and face the camera
        assert p.center[2] > 0 and p.normal @ p.center < 0
        pts = _project(p.points(np.linspace(0, 2 * np.pi, 50)))
        assert np.abs(np.linalg.norm(_conic_residual(e, pts))) < 1e-3


def _conic_residual(e: Ellipse, pts):
    h = np.column_stack([pts, np.ones(len(pts))])
    C = e.conic() / abs(e.conic()[2, 2])
    return np.einsum("ij,jk,ik->i", h, C, h) * e.a * e.b / 1e4


def test_from_cv_normalises_axes_and_angle():
    e1 = Ellipse.from_cv(((10.0, 20.0), (40.0, 100.0), 30.0))
    assert e1.a == 50 and e1.b == 20 and e1.theta_deg == pytest.approx(120.0)
    pts = e1.points(100)
    e2 = fit_ellipse(pts)
    assert (e2.a, e2.b) == pytest.approx((50, 20), abs=1e-3)
    assert e2.theta_deg % 180 == pytest.approx(120.0, abs=1e-3)


def test_bad_input():
    with pytest.raises(ValueError):
        circle_poses(Ellipse(400, 300, 50, 20, 0), K, 0.0)
    with pytest.raises(ValueError):  # a conic with all eigenvalues of one sign (no real ellipse)
        circle_poses(np.eye(3), K, 0.0085)
    with pytest.raises(ValueError):
        fit_ellipse(np.zeros((3, 2)))


def test_circle_conic_and_distances():
    from surgapp.vision.circle_pose import circle_conic, conic_distances
    pose = CirclePose(np.array([0.002, -0.001, 0.05]), np.array([0.2, -0.3, -0.93]) / np.linalg.norm([0.2, -0.3, -0.93]),
                      0.0085)
    on = _project(pose.points(np.linspace(0, 2 * np.pi, 40)))
    C = circle_conic(pose, K)
    assert np.abs(conic_distances(C, on)).max() < 1e-6
    e = fit_ellipse(on)
    off = on + 0.5 * (on - e.center) / np.linalg.norm(on - e.center, axis=1, keepdims=True)  # 0.5 px outward
    assert np.abs(conic_distances(C, off)) == pytest.approx(0.5, abs=0.02)


def test_cross_products_by_take_are_the_fancy_index_forms():
    """``circle_pose.cross3`` on rows (``take`` along the last axis) against the fancy-index form it replaced, to the
    bit: (B, 3) x (B, 3), one side a single vector broadcast, stacked (B, M, 3) rows, a strided view."""
    nxt, prv = np.array([1, 2, 0]), np.array([2, 0, 1])
    rng = np.random.default_rng(27)
    for shape_a, shape_b in (((56, 3), (56, 3)), ((3,), (56, 3)), ((40, 3), (3,)), ((7, 80, 3), (7, 80, 3)),
                             ((7, 1, 3), (7, 80, 3))):
        for _ in range(50):
            a, b = rng.normal(size=shape_a) * 10.0 ** rng.uniform(-4, 2), rng.normal(size=shape_b)
            want = a[..., nxt] * b[..., prv] - a[..., prv] * b[..., nxt]
            assert_rounding_equal(cross3(a, b), want)
    view = rng.normal(size=(30, 6))[:, ::2]  # a strided (30, 3) view
    assert cross3(view, view[::-1]).tobytes() == (view[..., nxt] * view[::-1][..., prv] -
                                                  view[..., prv] * view[::-1][..., nxt]).tobytes()
