"""The tracker's one-pass marker fit (``fit_markers``) against the separate core steps it folds together, and its
bit check; ground truth: area-sampled synthetic markers through a known tone curve (``test_edge_bias``)."""

import numpy as np
import pytest

from surgapp.vision.detection import (debias_marker_corners, fit_markers, make_detector, marker_bit_errors,
                                      marker_bits, refine_markers_on_edges)
from tests.dodecapen.test_edge_bias import DICT, _marker_image, _radial


def _detected(rng, gamma):
    img, truth, mid = _marker_image(rng, gamma)
    corners, ids, _ = make_detector(DICT, "none").detectMarkers(img)
    assert ids is not None and int(np.ravel(ids)[0]) == mid
    c = corners[0].reshape(1, 4, 2).astype(np.float64)
    k = int(np.argmin(np.linalg.norm(truth - c[0, 0], axis=1)))
    return img, np.roll(truth, -k, axis=0), mid, c


@pytest.mark.parametrize("gamma", [1.25, 0.8])
def test_one_pass_fit_equals_the_separate_steps_and_removes_the_shift(gamma):
    rng = np.random.default_rng(5)
    after = []
    for _ in range(5):
        img, truth, mid, c = _detected(rng, gamma)
        bits = marker_bits(DICT, mid)[None]
        refined, cov = refine_markers_on_edges(img, c, max_samples=16, return_covariance=True)
        fixed, delta, cov2 = debias_marker_corners(img, refined, bits, covariance=cov)
        fit = fit_markers(img, c, bits, max_samples=16)
        assert fit.fitted.all() and fit.bit_errors[0] == 0
        np.testing.assert_allclose(fit.corners, fixed, atol=1e-5)
        np.testing.assert_allclose(fit.delta, delta, atol=1e-5)
        # the one pass fits each edge in its own frame (least squares in the offsets), the separate steps in the
        # image (total least squares): the same lines to their slope squared, the scatter to ~1 %
        np.testing.assert_allclose(fit.covariance, cov2, rtol=0.03, atol=1e-7)
        after.append(_radial(fit.corners[0], truth))
    assert abs(np.mean(after)) < 0.015


def test_a_given_shift_skips_the_border_and_moves_the_edges_by_it():
    img, truth, mid, c = _detected(np.random.default_rng(8), 1.25)
    bits = marker_bits(DICT, mid)[None]
    measured = fit_markers(img, c, bits)
    reused = fit_markers(img, c, bits, shift=(measured.delta, measured.delta_var))
    assert reused.bit_errors is None
    np.testing.assert_allclose(reused.corners, measured.corners, atol=1e-9)
    unshifted = fit_markers(img, c, bits, shift=(np.zeros(1), np.zeros(1)))
    out = (unshifted.corners[0] - unshifted.corners[0].mean(axis=0))
    out /= np.linalg.norm(out, axis=1, keepdims=True)
    moved = np.sum((measured.corners[0] - unshifted.corners[0]) * out, axis=1)  # radially, ~sqrt(2) delta
    np.testing.assert_allclose(moved, np.sqrt(2) * measured.delta[0], rtol=0.25)


def test_bits_tell_the_marker_from_another_and_from_a_misplaced_fit():
    img, truth, mid, c = _detected(np.random.default_rng(11), 1.0)
    other = next(m for m in range(50) if np.sum(marker_bits(DICT, m) != marker_bits(DICT, mid)) >= 4)
    right, wrong = marker_bit_errors(img, c, marker_bits(DICT, mid)[None]), marker_bit_errors(
        img, c, marker_bits(DICT, other)[None])
    assert right[0] == 0 and wrong[0] >= 4
    turned = np.roll(c, 1, axis=1)  # the same square read a quarter turn off
    assert marker_bit_errors(img, turned, marker_bits(DICT, mid)[None])[0] >= 2 or \
        np.array_equal(np.rot90(marker_bits(DICT, mid)), marker_bits(DICT, mid))
    far = c + 4 * np.abs(c[0, 1] - c[0, 0]).max() / 6  # displaced by ~2/3 of the marker
    assert marker_bit_errors(img, far, marker_bits(DICT, mid)[None])[0] >= 4


def test_a_colour_frame_is_fitted_as_its_grey_image():
    """Only the samples of a BGR frame are converted (COLOR_BGR2GRAY's weights): the same corners to the grey
    image's rounding."""
    import cv2
    img, truth, mid, c = _detected(np.random.default_rng(13), 1.25)
    bgr = cv2.merge([np.clip(img.astype(int) + 6, 0, 255).astype(np.uint8), img,
                     np.clip(img.astype(int) - 6, 0, 255).astype(np.uint8)])  # a tint: grey differs from every channel
    grey = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
    bits = marker_bits(DICT, mid)[None]
    a, b = fit_markers(grey, c, bits), fit_markers(bgr, c, bits)
    assert a.bit_errors[0] == b.bit_errors[0] == 0
    np.testing.assert_allclose(b.corners, a.corners, atol=0.01)
    assert abs(_radial(b.corners[0], truth)) < 0.03
