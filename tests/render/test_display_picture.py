"""The AR view's picture (overlays, undistortion and resizing in one remap) matches OpenCV's undistort + resize."""

from __future__ import annotations

import cv2
import numpy as np

from surgapp.devices.base import CameraFrame
from surgapp.plugin.visuals import Overlay2D, Scene
from surgapp.render.overlay import Viewport, display_picture


def test_one_remap_equals_undistort_then_resize() -> None:
    rng = np.random.default_rng(4)
    w, h = 1280, 720
    img = cv2.GaussianBlur(rng.integers(0, 255, (h, w, 3), dtype=np.uint8), (0, 0), 6)  # smooth: resampling-robust
    K = np.array([[1100.0, 0, 645.0], [0, 1092.0, 355.0], [0, 0, 1]])
    dist = np.array([-0.12, 0.08, 0.0005, -0.0003, 0.0])
    frame = CameraFrame(img, 0.0, K, dist, "cam")
    scene = Scene({"ov": Overlay2D("ov", "cam", lines=(((100.0, 100.0), (900.0, 500.0)),), color=(0, 0, 255))}, "cam", frame)
    vp = Viewport.fit((900, 560), (w, h))
    got = display_picture(frame, scene, vp)
    assert got.shape == (vp.height, vp.width, 3)
    drawn = img.copy()
    cv2.polylines(drawn, [np.array([[[1600, 1600]], [[14400, 8000]]], np.int32)], False, (0, 0, 255),
                  max(1, round(h / 480)), cv2.LINE_AA, 4)
    expected = cv2.resize(cv2.undistort(drawn, K, dist), vp.size, interpolation=cv2.INTER_AREA)
    diff = np.abs(got.astype(int) - expected.astype(int))
    inner = diff[10:-10, 10:-10]  # the border differs by what lies outside the image
    assert np.median(inner) <= 1 and np.percentile(inner, 99) < 25
    # the overlay was drawn on the raw image, so it bends with the undistortion exactly as the pixels do
    red = (expected[..., 2].astype(int) - expected[..., :2].max(axis=2)) > 120
    assert red.sum() > 300
    assert np.mean((got[..., 2].astype(int) - got[..., :2].max(axis=2))[red] > 60) > 0.9
