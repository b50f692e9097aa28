"""The refined corners' covariance that the pen's uncertainty is built on: the corner-from-line Jacobian
against finite differences of exact line intersections, and the predicted corner covariance (edge points'
scatter carried through the lines to the corners they share) against the scatter of the same marker's
corners over many noisy images (Monte Carlo: the marker's true image is fixed, only the sensor noise is
redrawn)."""

import cv2
import numpy as np

from surgapp.vision.detection import corner_line_jacobian, make_detector, refine_markers_on_edges
from tests.dodecapen.test_edge_bias import DICT, _marker_image


def _intersections(lines_p: np.ndarray, lines_u: np.ndarray) -> np.ndarray:
    """Corner k = intersection of line k - 1 and line k (points p, unit directions u; (4, 2) each)."""
    out = np.empty((4, 2))
    for k in range(4):
        p, u, q, v = lines_p[k - 1], lines_u[k - 1], lines_p[k], lines_u[k]
        t = np.linalg.solve(np.column_stack([u, -v]), q - p)[0]
        out[k] = p + t * u
    return out


def test_corner_line_jacobian_matches_finite_differences():
    rng = np.random.default_rng(3)
    for _ in range(5):
        c = np.array([[0, 0], [40, 0], [40, 40], [0, 40]], float) + rng.uniform(-6, 6, (4, 2)) + 100
        u = np.roll(c, -1, axis=0) - c
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        n = np.column_stack([-u[:, 1], u[:, 0]])
        G = corner_line_jacobian(c[None])[0]
        for k in range(4):
            h = 1e-4
            p = c.copy()
            p[k] += h * n[k]  # line k (corner k -> k + 1) moved along its normal
            numeric = (_intersections(p, u) - c).ravel() / h
            np.testing.assert_allclose(G[:, k], numeric, atol=1e-5)


def test_predicted_corner_covariance_matches_monte_carlo():
    rng = np.random.default_rng(11)
    clean, truth, mid = _marker_image(rng, 1.0)
    clean = clean.astype(np.float64)  # (its own noise is part of the fixed picture)
    detector = make_detector(DICT, "none")
    corners, _, _ = detector.detectMarkers(clean.astype(np.uint8))
    start = corners[0].reshape(1, 4, 2).astype(np.float64)
    refined, predicted = [], []
    for _ in range(300):
        img = np.clip(clean + rng.normal(0, 4.0, clean.shape), 0, 255).astype(np.uint8)
        c, cov = refine_markers_on_edges(img, start, return_covariance=True)
        refined.append(c[0].ravel())
        predicted.append(cov[0])
    empirical = np.cov(np.array(refined).T)
    predicted = np.mean(predicted, axis=0)
    ratio = np.diag(predicted) / np.diag(empirical)
    assert np.all((ratio > 0.75) & (ratio < 1.4)), ratio  # measured 1.00-1.30
    # the correlations the shared lines make (e.g. corners 0 and 1 move together along line 0's normal)
    d_e, d_p = np.sqrt(np.diag(empirical)), np.sqrt(np.diag(predicted))
    corr_e, corr_p = empirical / np.outer(d_e, d_e), predicted / np.outer(d_p, d_p)
    strong = np.abs(corr_p) > 0.3
    np.fill_diagonal(strong, False)
    assert strong.any()
    assert np.max(np.abs(corr_e - corr_p)[strong]) < 0.15, np.round(corr_e - corr_p, 2)  # measured 0.06


def test_pose_covariance_estimates_line_and_corner_errors_from_the_residuals():
    """Corners with three known error kinds (the refinement's own, reported to the tracker; a shared error per
    edge line and an independent one per corner, neither reported): the tip covariance the tracker estimates
    from the residuals holds ~68 / 95 % of the true tip errors within 1 / 2 sigma, per axis."""
    from surgapp_dodecapen.pen_model import PenModel
    from surgapp_dodecapen.tracking import PenTracker, TrackerSettings

    from .synthetic import DIST, K, random_pose, true_pen, view

    rng = np.random.default_rng(17)
    pen = true_pen(17)
    tracker = PenTracker(PenModel(pen.ids, pen.corners, 0.020, "DICT_4X4_50", pen.tip), K, DIST,
                         TrackerSettings(roi=False))
    fit_sd, line_sd, corner_sd = 0.03, 0.08, 0.05  # px
    ratios = []
    for _ in range(300):
        T = random_pose(rng, 0.3)
        ids, exact = view(pen, T, rng, sigma_px=0.0)
        G = corner_line_jacobian(exact)
        noisy = exact + (G @ rng.normal(0, line_sd, (len(ids), 4, 1))).reshape(-1, 4, 2) \
            + rng.normal(0, np.hypot(fit_sd, corner_sd), exact.shape)

        def refine(c, used):
            return noisy[[ids.index(m) for m in used]], np.tile(fit_sd ** 2 * np.eye(8), (len(used), 1, 1))

        track = tracker._pose(list(ids), list(exact), T, None, False, refine)
        e = track.tip - (T[:3, :3] @ pen.tip + T[:3, 3])
        ratios += list(np.abs(e) / np.sqrt(np.diag(track.tip_covariance)))
    ratios = np.array(ratios)
    assert 0.63 < np.mean(ratios <= 1) < 0.74 and 0.92 < np.mean(ratios <= 2) < 0.98, \
        (np.mean(ratios <= 1), np.mean(ratios <= 2))
