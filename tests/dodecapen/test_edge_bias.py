"""The core's marker-corner refinement that tracking uses: the batched edge fit equals the one-marker fit, and
the edge shift of a non-linear intensity response is measured on the marker's border and removed.

Ground truth: markers warped at 6x and area-averaged (exact coverage), then passed through a known tone curve
(gamma), with sensor noise; the true corners are the warp's."""

import cv2
import numpy as np
import pytest

from surgapp.vision.detection import (debias_marker_corners, make_detector, marker_bits, refine_corners_on_edges,
                                      refine_markers_on_edges)

DICT = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)


def _marker_image(rng, gamma: float):
    """(image, true corners (4, 2) in the marker's own order, id): one marker 30-110 px wide, rotated."""
    S, side, mid = 6, rng.uniform(30, 110), int(rng.integers(50))
    canvas = np.full((1000, 1000), 255, np.uint8)
    canvas[200:800, 200:800] = cv2.aruco.generateImageMarker(DICT, mid, 600)
    src = np.float32([[200, 200], [800, 200], [800, 800], [200, 800]]) - 0.5  # pixel edges
    a = rng.uniform(0, 2 * np.pi)
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    square = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * side / 2 * (1 + rng.uniform(-0.12, 0.12, (4, 2)))
    truth = np.array([160.0, 120.0]) + rng.uniform(-10, 10, 2) + square @ R.T
    H = cv2.getPerspectiveTransform(src, ((truth + 0.5) * S - 0.5).astype(np.float32))
    big = cv2.warpPerspective(canvas, H, (320 * S, 240 * S), flags=cv2.INTER_LINEAR, borderValue=255)
    linear = cv2.GaussianBlur(cv2.resize(big.astype(np.float32) / 255, (320, 240), interpolation=cv2.INTER_AREA),
                              (0, 0), 0.7)
    img = 255 * (0.1 + 0.8 * linear) ** (1 / gamma) + rng.normal(0, 1.5, linear.shape)
    return np.clip(img, 0, 255).astype(np.uint8), truth, mid


def _radial(corners, truth):
    """Mean corner offset away from the marker centre (px): negative = the square looks smaller."""
    out = (truth - truth.mean(axis=0)) / np.linalg.norm(truth - truth.mean(axis=0), axis=1, keepdims=True)
    return float(np.mean(np.sum((corners - truth) * out, axis=1)))


@pytest.mark.parametrize("gamma", [1.0, 1.25, 0.8])
def test_border_measures_and_removes_the_edge_shift(gamma):
    rng = np.random.default_rng(21)
    detector = make_detector(DICT, "none")
    before, after, errors = [], [], []
    for _ in range(12):
        img, truth, mid = _marker_image(rng, gamma)
        corners, ids, _ = detector.detectMarkers(img)
        assert ids is not None and int(np.ravel(ids)[0]) == mid
        c = corners[0].reshape(4, 2).astype(np.float64)
        k = int(np.argmin(np.linalg.norm(truth - c[0], axis=1)))
        truth = np.roll(truth, -k, axis=0)  # OpenCV's corner 0 is the marker's own top-left
        refined = refine_corners_on_edges(img, c)
        np.testing.assert_allclose(refine_markers_on_edges(img, c[None])[0], refined, atol=1e-9)
        fixed, delta = debias_marker_corners(img, refined[None], marker_bits(DICT, mid)[None])
        before.append(_radial(refined, truth))
        after.append(_radial(fixed[0], truth))
        errors.append(np.sqrt(np.mean(np.sum((fixed[0] - truth) ** 2, axis=1))))
    assert abs(np.mean(after)) < 0.015 and np.mean(errors) < 0.04, (np.mean(after), np.mean(errors))
    if gamma != 1.0:  # a visible bias before (about 0.13 px), towards the dark side
        assert abs(np.mean(before)) > 0.08 and np.sign(np.mean(before)) == (-1 if gamma > 1 else 1)
