"""solve_pnp against OpenCV (the oracle) and against the known pose of synthetic projections."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from surgapp.vision.errors import pose_error
from surgapp.vision.pnp import PnPError, pose_covariance, reprojection_errors, solve_pnp, solve_pnp_both

K = np.array([[612.0, 0.0, 318.4], [0.0, 605.5, 243.9], [0.0, 0.0, 1.0]])
DIST = np.array([-0.21, 0.07, 0.0012, -0.0008, -0.01])


def _pose(rng: np.random.Generator, distance: float = 0.5) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rng.normal(size=3) * 0.35).as_matrix()
    T[:3, 3] = [rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), distance]
    return T


def _project(obj, T, K=K, dist=DIST):
    return cv2.projectPoints(obj, cv2.Rodrigues(T[:3, :3])[0], T[:3, 3], K, dist)[0].reshape(-1, 2)


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("method", ["sqpnp", "epnp", "iterative"])
def test_exact_projections_give_the_true_pose(seed, method):
    rng = np.random.default_rng(seed)
    obj = rng.uniform(-0.08, 0.08, (25, 3))
    T = _pose(rng)
    r = solve_pnp(obj, _project(obj, T), K, DIST, method=method)
    e = pose_error(r.T, T)
    assert e.translation_m < 1e-7 and e.rotation_rad < 1e-7
    assert r.rms_px < 1e-5 and len(r.inliers) == 25 and r.errors_px.shape == (25,)


@pytest.mark.parametrize("seed", range(4))
def test_noisy_planar_pose_matches_opencv(seed):
    """IPPE + LM on a noisy planar target: the same pose as cv2.solvePnP + cv2.solvePnPRefineLM."""
    rng = np.random.default_rng(seed)
    i, j = np.meshgrid(np.arange(8), np.arange(6))
    obj = np.column_stack([i.ravel() * 0.02, j.ravel() * 0.02, np.zeros(i.size)])
    T = _pose(rng, 0.4)
    img = _project(obj, T) + rng.normal(scale=0.3, size=(len(obj), 2))
    r = solve_pnp(obj, img, K, DIST, method="ippe")
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, DIST, flags=cv2.SOLVEPNP_IPPE)
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, DIST, rvec, tvec)
    T_cv = np.eye(4)
    T_cv[:3, :3], T_cv[:3, 3] = cv2.Rodrigues(rvec)[0], tvec.ravel()
    assert pose_error(r.T, T_cv).translation_m < 1e-9 and pose_error(r.T, T_cv).rotation_rad < 1e-9
    proj = cv2.projectPoints(obj, rvec, tvec, K, DIST)[0].reshape(-1, 2)
    assert r.rms_px == pytest.approx(np.sqrt(np.mean(np.sum((proj - img) ** 2, axis=1))), rel=1e-6)
    assert pose_error(r.T, T).translation_m < 2e-3


def test_ransac_rejects_outliers():
    rng = np.random.default_rng(7)
    obj = rng.uniform(-0.1, 0.1, (80, 3))
    T = _pose(rng)
    img = _project(obj, T) + rng.normal(scale=0.2, size=(80, 2))
    bad = rng.choice(80, 24, replace=False)
    img[bad] += rng.uniform(20, 80, (24, 2)) * rng.choice([-1, 1], (24, 2))
    with_outliers = solve_pnp(obj, img, K, DIST, method="sqpnp")
    r = solve_pnp(obj, img, K, DIST, method="sqpnp", ransac=True, ransac_threshold_px=2.0)
    assert set(r.inliers.tolist()) == set(range(80)) - set(bad.tolist())
    assert r.rms_px < 0.4 and np.all(r.errors_px[bad] > 10)
    assert pose_error(r.T, T).translation_m < 1e-3 < pose_error(with_outliers.T, T).translation_m


@pytest.mark.parametrize("method", ["sqpnp", "ippe", "epnp", "iterative"])
def test_ransac_on_a_planar_target(method):
    """A board (planar) with 25 % gross outliers: every true point kept whatever the final solver
    (OpenCV's RANSAC with SQPnP's or EPnP's own minimal samples keeps a handful)."""
    rng = np.random.default_rng(0)
    obj = np.column_stack([rng.uniform(-0.1, 0.1, (60, 2)), np.zeros(60)])
    T = _pose(rng, 0.4)
    img = _project(obj, T, dist=None) + rng.normal(scale=0.3, size=(60, 2))
    img[:15] += rng.uniform(20, 60, (15, 2))
    r = solve_pnp(obj, img, K, None, method=method, ransac=True, ransac_threshold_px=2.0)
    assert r.inliers.tolist() == list(range(15, 60))
    assert pose_error(r.T, T).translation_mm < 1.0 and pose_error(r.T, T).rotation_deg < 0.2


def test_fisheye_pose_from_fisheye_projections():
    """Projections by cv2.fisheye.projectPoints (the oracle model) give back the pose."""
    D = np.array([0.05, -0.02, 0.004, -0.001])
    Kf = np.array([[300.0, 0.0, 322.0], [0.0, 300.0, 238.0], [0.0, 0.0, 1.0]])
    rng = np.random.default_rng(3)
    for _ in range(3):
        obj = rng.uniform(-0.2, 0.2, (30, 3))
        T = _pose(rng, 0.35)
        rvec = cv2.Rodrigues(T[:3, :3])[0]
        img = cv2.fisheye.projectPoints(obj.reshape(-1, 1, 3), rvec, np.ascontiguousarray(T[:3, 3]).reshape(3, 1), Kf, D)[0].reshape(-1, 2)
        noisy = img + rng.normal(scale=0.2, size=img.shape)
        r = solve_pnp(obj, noisy, Kf, D, fisheye=True)
        assert pose_error(r.T, T).translation_m < 2e-3 and pose_error(r.T, T).rotation_deg < 0.3
        assert r.rms_px < 0.35
        exact = solve_pnp(obj, img, Kf, D, fisheye=True)
        assert pose_error(exact.T, T).translation_m < 1e-8
        assert np.allclose(reprojection_errors(obj, img, T, Kf, D, fisheye=True), 0, atol=1e-8)


def test_both_ippe_solutions_of_a_marker():
    L = 0.05
    obj = np.array([[-L / 2, L / 2, 0], [L / 2, L / 2, 0], [L / 2, -L / 2, 0], [-L / 2, -L / 2, 0]])
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [180 + 8, 5, 0], degrees=True).as_matrix()
    T[:3, 3] = [0.01, 0.0, 0.6]
    img = _project(obj, T, dist=None) + np.random.default_rng(0).normal(scale=0.1, size=(4, 2))
    both = solve_pnp_both(obj, img, K, None, method="ippe_square")
    assert len(both) == 2 and both[0].rms_px <= both[1].rms_px
    n, rvecs, tvecs, errs = cv2.solvePnPGeneric(obj, img, K, None, flags=cv2.SOLVEPNP_IPPE_SQUARE)
    # OpenCV's figure is the RMS over the 2N coordinates; ours (as calibrateCamera's) over the N points.
    assert sorted(r.rms_px for r in both) == pytest.approx(sorted(np.sqrt(2) * np.asarray(errs).ravel()), rel=1e-6)
    assert min(pose_error(b.T, T).rotation_deg for b in both) < 2.0


def test_covariance_predicts_the_scatter():
    """The 6x6 covariance from the Jacobian matches the pose scatter over noise draws (within 25 %)."""
    rng = np.random.default_rng(11)
    obj = rng.uniform(-0.08, 0.08, (40, 3))
    T = _pose(rng)
    clean = _project(obj, T)
    sigma = 0.5
    poses = []
    for _ in range(300):
        r = solve_pnp(obj, clean + rng.normal(scale=sigma, size=clean.shape), K, DIST)
        poses.append(np.concatenate([Rotation.from_matrix(r.T[:3, :3]).as_rotvec(), r.T[:3, 3]]))
    measured = np.std(poses, axis=0)
    exact = solve_pnp(obj, clean, K, DIST)
    predicted = np.sqrt(np.diag(pose_covariance(exact, obj, clean, K, DIST, sigma_px=sigma)))
    assert np.allclose(measured, predicted, rtol=0.25)
    noisy = clean + rng.normal(scale=sigma, size=clean.shape)
    from_residuals = np.sqrt(np.diag(pose_covariance(solve_pnp(obj, noisy, K, DIST), obj, noisy, K, DIST)))
    assert np.allclose(from_residuals, predicted, rtol=0.3)


def test_no_pose_is_an_error():
    with pytest.raises(PnPError, match="at least 4"):
        solve_pnp(np.zeros((3, 3)), np.zeros((3, 2)), K, None, method="epnp")
    with pytest.raises(PnPError, match="NaN"):
        solve_pnp(np.full((6, 3), np.nan), np.zeros((6, 2)), K, None)
    rng = np.random.default_rng(0)
    obj = rng.uniform(-0.1, 0.1, (20, 3))
    with pytest.raises(PnPError):
        solve_pnp(obj, rng.uniform(0, 640, (20, 2)), K, None, ransac=True, ransac_threshold_px=0.5)
