"""The core's pose fit straight on marker edges (``surgapp.vision.edge_pose``): against the true pose of exactly
rendered frames from a start a pixel or so off, and its covariance against the scatter of poses fitted to
edge points drawn from its own error model (point noise, per-edge offsets) with known sizes."""

import cv2
import numpy as np

from surgapp.vision.edge_pose import EdgeSamples, fit_pose_on_edges, sample_edges
from surgapp.vision.errors import pose_error
from surgapp.geometry import rvec_tvec_from_T
from surgapp_dodecapen.pen_model import PenModel

from .synthetic import K, render, true_pen


def _model(seed=4):
    pen = true_pen(seed)
    return PenModel(pen.ids, pen.corners, 0.020, "DICT_4X4_50", pen.tip)


def _facing(model, T, max_deg=60.0):
    n = model.normals() @ T[:3, :3].T
    c = model.corners.mean(axis=1) @ T[:3, :3].T + T[:3, 3]
    return np.flatnonzero(-(n * c).sum(axis=1) >= np.cos(np.radians(max_deg)) * np.linalg.norm(c, axis=1))


def _pose(distance, seed):
    from scipy.spatial.transform import Rotation
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=seed).as_matrix()
    T[:3, 3] = [0.01, -0.005, distance]
    return T


def _T(fit):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = cv2.Rodrigues(fit.rvec)[0], fit.tvec.ravel()
    return T


def test_pose_fitted_on_edges_of_a_render_from_a_start_off_by_a_pixel():
    """Near the truth and where a fit from the true pose lands (the start does not matter), on renders whose
    nearest-neighbour marker outlines limit any edge fit to ~0.1 mm / 0.06 deg."""
    model = _model()
    rng = np.random.default_rng(0)
    for distance, seed in ((0.2, 1), (0.3, 2), (0.4, 3)):
        T = _pose(distance, seed)
        rows = _facing(model, T)
        assert len(rows) >= 2
        img = render(model, T)
        r0, t0 = rvec_tvec_from_T(T)
        start_r, start_t = r0 + rng.normal(0, 0.005, 3), t0 + rng.normal(0, 0.0003, 3)  # ~1-2 px at the corners
        fit = fit_pose_on_edges(sample_edges(img, model.corners[rows], start_r, start_t, K, None))
        at_truth = fit_pose_on_edges(sample_edges(img, model.corners[rows], r0, t0, K, None))
        assert fit.used.all() and fit.moved_px > 0.3
        e, between = pose_error(_T(fit), T), pose_error(_T(fit), _T(at_truth))
        assert e.translation_mm < 0.25 and e.rotation_deg < 0.15, e
        assert between.translation_mm < 0.08 and between.rotation_deg < 0.1, between  # other samples of aliased edges
        assert fit.rms_px < 0.5


def test_a_lost_edge_leaves_its_marker_out():
    model = _model()
    T = _pose(0.3, 2)
    rows = _facing(model, T)
    img = render(model, T)
    c = cv2.projectPoints(model.corners[rows[0]], *rvec_tvec_from_T(T), K, None)[0].reshape(4, 2)
    cv2.fillConvexPoly(img, np.round(np.vstack([c, c[::-1] + 25])).astype(np.int32), (215, 215, 215))  # wiped
    fit = fit_pose_on_edges(sample_edges(img, model.corners[rows], *rvec_tvec_from_T(T), K, None))
    assert not fit.used[0] and fit.used[1:].all()


def _drawn_samples(model, rows, T, rng, sigma_px, tau_px, T_per_edge=16):
    """Edge points on the true projected edges, moved along their normals by point noise (sigma) plus one
    offset per edge (tau): the error model the covariance assumes, with known sizes."""
    rvec, tvec = rvec_tvec_from_T(T)
    obj = model.corners[rows].reshape(-1, 3)
    P = cv2.projectPoints(obj, rvec, tvec, K, None)[0].reshape(-1, 4, 2)
    z = P[..., 0] + 1j * P[..., 1]
    d = (np.roll(z, -1, axis=1) - z).ravel()
    n = -1j * d / np.abs(d)
    s = np.linspace(0.12, 0.88, T_per_edge)
    S = len(d)
    e = rng.normal(0, sigma_px, (S, T_per_edge)) + rng.normal(0, tau_px, (S, 1))
    pts = z.ravel()[:, None] + s * d[:, None] + e * n[:, None]
    start_r, start_t = rvec + rng.normal(0, 0.002, 3), tvec + rng.normal(0, 0.0003, 3)
    x0 = np.concatenate([start_r, start_t])
    start = cv2.projectPoints(obj, start_r, start_t, K, None)[0].reshape(-1, 2)
    return EdgeSamples(x0, pts.view(np.float64).reshape(S, T_per_edge, 2).copy(), np.ones((S, T_per_edge), bool),
                       np.ones(len(rows), bool), obj, K, start)


def test_covariance_predicts_the_scatter_of_poses_fitted_to_its_own_error_model():
    """Poses fitted to many draws of edge points with known point noise and per-edge offsets: their errors'
    Mahalanobis lengths under each fit's own covariance follow chi-square with 6 dof (mean 6; 68 % within the
    1-sigma ellipsoid's 7.04), for point noise alone and with edge offsets the fit must estimate (pooled over
    the draws: two markers' eight edges leave two degrees of freedom for it in one frame)."""
    model = _model()
    T = _pose(0.3, 2)
    rows = _facing(model, T)
    r_true, t_true = rvec_tvec_from_T(T)
    for sigma, tau in ((0.08, 0.0), (0.05, 0.06)):
        rng = np.random.default_rng(7)
        m2, prior, taus = [], (0.0, 0.0), []
        for _ in range(300):
            fit = fit_pose_on_edges(_drawn_samples(model, rows, T, rng, sigma, tau))
            model_error = fit.covariance(line_prior=prior)  # tau^2 pooled over the draws, as the tracker does
            prior = (0.9 * prior[0] + model_error.excess, 0.9 * prior[1] + model_error.coefficient)
            taus.append(model_error.line_var)
            e = np.concatenate([fit.rvec.ravel() - r_true, fit.tvec.ravel() - t_true])
            m2.append(e @ np.linalg.solve(model_error.covariance, e))
        m2 = np.array(m2[20:])
        assert abs(np.sqrt(np.mean(taus[20:])) - tau) < 0.02, (tau, np.sqrt(np.mean(taus[20:])))
        assert 5.0 < m2.mean() < 7.2, (sigma, tau, m2.mean())  # measured 6.0 and 6.5
        assert 0.58 < np.mean(m2 <= 7.04) < 0.76, (sigma, tau, np.mean(m2 <= 7.04))  # 68 and 63 %


def test_intrinsics_covariance_predicts_the_poses_of_a_miscalibrated_camera():
    """Exact edge points fitted through intrinsics drawn about the true ones with known standard deviations:
    the poses' scatter against ``intrinsics_covariance`` of those deviations (depth and rotation chiefly)."""
    import dataclasses
    model = _model()
    T = _pose(0.3, 2)
    rows = _facing(model, T)
    r_true, t_true = rvec_tvec_from_T(T)
    std = np.array([1.5, 1.5, 2.0, 2.0])  # fx, fy, cx, cy (px)
    rng = np.random.default_rng(11)
    errors, predicted = [], []
    for _ in range(300):
        samples = _drawn_samples(model, rows, T, rng, 0.0, 0.0)
        Kd = K.copy()
        Kd[0, 0], Kd[1, 1], Kd[0, 2], Kd[1, 2] = K[0, 0] + rng.normal(0, std[0]), K[1, 1] + rng.normal(0, std[1]), \
            K[0, 2] + rng.normal(0, std[2]), K[1, 2] + rng.normal(0, std[3])
        fit = fit_pose_on_edges(dataclasses.replace(samples, K=Kd))
        errors.append(np.concatenate([fit.rvec.ravel() - r_true, fit.tvec.ravel() - t_true]))
        predicted.append(np.diag(fit.intrinsics_covariance(std ** 2)))
    ratio = np.var(np.array(errors), axis=0) / np.mean(predicted, axis=0)
    assert np.all((ratio > 0.75) & (ratio < 1.33)), ratio
