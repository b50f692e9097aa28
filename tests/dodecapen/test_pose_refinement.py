"""The core's tracker pieces in surgapp.vision.pnp: Gauss-Newton pose refinement against OpenCV's LM and the
projection's own Jacobian, and a carried point's covariance against finite differences and sampling."""

import cv2
import numpy as np
import pytest

from surgapp.vision.pnp import PnPError, point_covariance, refine_pose

K = np.array([[900.0, 0, 640.0], [0, 900.0, 360.0], [0, 0, 1]])
DIST = np.array([0.05, -0.1, 0.001, 0.0005, 0.02])


def _points(rng, n=16):
    return np.column_stack([rng.uniform(-0.03, 0.03, (n, 2)), rng.uniform(-0.01, 0.01, n)])


def test_refine_pose_matches_opencv_lm_and_returns_the_jacobian_at_its_pose():
    rng = np.random.default_rng(2)
    obj = _points(rng)
    rvec, tvec = np.array([0.4, -0.3, 0.2]), np.array([0.01, -0.02, 0.3])
    img = cv2.projectPoints(obj, rvec, tvec, K, DIST)[0].reshape(-1, 2) + rng.normal(0, 0.2, (len(obj), 2))
    start_r, start_t = rvec + 0.01, tvec + 0.002  # a prediction a few px off
    r, t, res, J = refine_pose(obj, img, K, DIST, start_r, start_t)
    r_cv, t_cv = cv2.solvePnPRefineLM(obj, img, K, DIST, start_r.reshape(3, 1).copy(), start_t.reshape(3, 1).copy(),
                                      (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 50, 1e-12))
    np.testing.assert_allclose(r, r_cv, atol=1e-7)
    np.testing.assert_allclose(t, t_cv, atol=1e-8)
    proj, J_cv = cv2.projectPoints(obj, r, t, K, DIST)
    np.testing.assert_allclose(res, proj.ravel() - img.ravel(), atol=1e-6)
    np.testing.assert_allclose(J, J_cv[:, :6], rtol=1e-4, atol=1e-3)


def test_refine_pose_out_of_steps_reports_residuals_and_jacobian_at_the_pose_it_returns():
    rng = np.random.default_rng(5)
    obj = _points(rng)
    rvec, tvec = np.array([0.2, 0.1, -0.3]), np.array([0.0, 0.01, 0.25])
    img = cv2.projectPoints(obj, rvec, tvec, K, DIST)[0].reshape(-1, 2)
    r, t, res, J = refine_pose(obj, img, K, DIST, rvec + 0.3, tvec + 0.03, iterations=2)  # far: 2 steps do not converge
    proj, J_cv = cv2.projectPoints(obj, r, t, K, DIST)
    np.testing.assert_allclose(res, proj.ravel() - img.ravel(), atol=1e-9)
    np.testing.assert_allclose(J, J_cv[:, :6], atol=1e-9)


def test_refine_pose_refuses_points_that_do_not_fix_the_pose():
    obj = np.zeros((6, 3))
    with pytest.raises(PnPError):
        refine_pose(obj, np.full((6, 2), 300.0), K, DIST, np.zeros(3), np.array([0, 0, 0.3]))


def test_point_covariance_matches_finite_differences_and_sampling():
    rng = np.random.default_rng(4)
    rvec, tvec, p = np.array([0.3, 1.2, -0.7]), np.array([0.0, 0.01, 0.3]), np.array([0.01, -0.02, 0.12])
    A = rng.normal(size=(6, 6))
    cov = A @ A.T * 1e-7

    def carried(x):
        return cv2.Rodrigues(x[:3])[0] @ p + x[3:]

    x0 = np.concatenate([rvec, tvec])
    Jn = np.column_stack([(carried(x0 + h) - carried(x0 - h)) / 2e-7 for h in np.eye(6) * 1e-7])
    C = point_covariance(rvec, p, cov)
    np.testing.assert_allclose(C, Jn @ cov @ Jn.T, rtol=1e-5, atol=1e-15)
    samples = np.array([carried(x) for x in rng.multivariate_normal(x0, cov, 4000)])
    np.testing.assert_allclose(np.cov(samples.T), C, rtol=0.1, atol=0.05 * np.abs(C).max())
