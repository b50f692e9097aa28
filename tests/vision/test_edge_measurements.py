"""The edge measurements a tracker makes without detection (``surgapp.vision.detection``): ``edge_offsets``
against a blurred step edge at a known sub-pixel place, and ``measure_marker_borders`` against a marker whose
black grew by a known amount (ink spread, rendered at 16x and area-averaged): closed forms, no tracker."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from surgapp.vision.detection import edge_offsets, marker_bits, measure_marker_borders


def _step_image(edge_x: float, sigma: float = 1.2, dark: float = 40.0, bright: float = 210.0) -> np.ndarray:
    """A vertical dark-to-bright edge at x = ``edge_x`` (pixel centres at integers), blurred by a Gaussian of
    ``sigma`` px: each column's value in closed form (erf)."""
    x = np.arange(120, dtype=np.float64)
    col = dark + (bright - dark) * 0.5 * (1 + np.vectorize(math.erf)((x - edge_x) / (sigma * math.sqrt(2))))
    return np.repeat(col[None, :], 80, axis=0).astype(np.float32)


@pytest.mark.parametrize("edge_x", [50.0, 50.3, 50.75, 61.1])
def test_edge_offsets_find_a_blurred_step_at_its_sub_pixel_place(edge_x):
    """Stations within half a pixel of the edge (a tracker's prediction), windows of +-4 and +-6 px: the
    half-level crossing interpolated between samples 0.5-0.75 px apart lands within 0.03 px of the edge."""
    img = _step_image(edge_x, sigma=0.8)
    rng = np.random.default_rng(3)
    base = (edge_x + rng.uniform(-0.5, 0.5, (2, 5))) + 1j * np.linspace(20, 60, 5)[None, :]
    normal = np.ones((2, 1), dtype=np.complex128)  # towards the bright side (+x)
    off, ok = edge_offsets(img, base, normal, np.array([4.0, 6.0]))
    assert ok.all()
    np.testing.assert_allclose(base.real + off, edge_x, atol=0.03)


def test_edge_offsets_refuse_a_flat_profile_and_a_bright_inside():
    img = _step_image(50.0)
    base = np.full((1, 3), 50.0) + 1j * np.array([[20.0, 40.0, 60.0]])
    _, ok_flat = edge_offsets(np.full_like(img, 128.0), base, np.ones((1, 1), np.complex128), np.array([4.0]))
    assert not ok_flat.any()  # no contrast
    _, ok_wrong = edge_offsets(img, base, -np.ones((1, 1), np.complex128), np.array([4.0]))
    assert not ok_wrong.any()  # the normal points to the dark side: not a dark-inside edge


def _marker_image(grow_px: float, marker_id: int = 7, cell: int = 12, canvas: int = 200, up: int = 16):
    """A DICT_4X4_50 marker of ``cell`` px cells whose black grew by ``grow_px`` on every edge (negative:
    shrank), rendered at ``up`` x, area-averaged and blurred by 0.8 px; and the corners (1, 4, 2) of its
    outer square as it shows (the true square grown by ``grow_px``), in its own orientation."""
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    side = 6 * cell
    hi = np.full((canvas * up, canvas * up), 255, np.uint8)
    o = (canvas - side) // 2
    hi[o * up:(o + side) * up, o * up:(o + side) * up] = cv2.aruco.generateImageMarker(d, marker_id, side * up)
    k = round(abs(grow_px) * up)
    if k:
        kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (2 * k + 1, 2 * k + 1))
        hi = cv2.erode(hi, kernel) if grow_px > 0 else cv2.dilate(hi, kernel)
    img = cv2.GaussianBlur(cv2.resize(hi, (canvas, canvas), interpolation=cv2.INTER_AREA), (0, 0), 0.8)
    e, f = o - 0.5 - grow_px, o - 0.5 + side + grow_px
    return img, np.array([[[e, e], [f, e], [f, f], [e, f]]]), marker_bits(d, marker_id)[None]


@pytest.mark.parametrize("grow_px", [0.0, 0.25, 0.5, -0.25])
def test_marker_borders_measure_the_ink_spread_and_read_the_bits(grow_px):
    img, corners, bits = _marker_image(grow_px)
    bit_errors, shift, measured, var = measure_marker_borders(img, corners, bits)
    assert bit_errors.tolist() == [0]
    # the shift moves the shown edges back onto the true square: minus the growth
    assert measured[0] == pytest.approx(-grow_px, abs=0.06)
    assert shift[0] == measured[0] and var[0] >= 0
    wrong = marker_bits(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50), 8)[None]
    assert measure_marker_borders(img, corners, wrong)[0][0] > 0
