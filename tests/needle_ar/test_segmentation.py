"""HSI segmentation: the fast candidate path gives the textbook model's mask; thresholds are checked."""

import numpy as np
import pytest

from surgapp.errors import ConfigError
from surgapp_needle_ar.segmentation import Thresholds, centre_window, green_mask, hsi, hue_histogram, segment


def test_hsi_reference_values():
    bgr = np.array([[[0, 0, 255], [0, 255, 0], [255, 0, 0], [0, 255, 255], [128, 128, 128]]], np.uint8)
    h, s, i = hsi(bgr)
    assert h[0, :4] == pytest.approx([0, 120, 240, 60], abs=1e-3)  # red, green, blue, yellow
    assert s[0, 4] == pytest.approx(0, abs=1e-6) and i[0, 4] == pytest.approx(128 / 255, abs=1e-6)


@pytest.mark.parametrize("seed", [0, 1])
def test_fast_mask_equals_reference(seed):
    img = np.random.default_rng(seed).integers(0, 256, size=(120, 160, 3), dtype=np.uint8)
    th = Thresholds()
    h, s, i = hsi(img)
    ref = (h >= th.h_min) & (h <= th.h_max) & (s >= th.s_min) & (i >= th.i_min)
    assert np.array_equal(green_mask(img, th) > 0, ref)


def test_small_components_dropped_and_window():
    img = np.zeros((200, 300, 3), np.uint8)
    img[50:70, 50:70] = (60, 170, 40)  # 400 px green
    img[150:155, 200:205] = (60, 170, 40)  # 25 px: dropped
    seg = segment(img, Thresholds(min_area_px=100))
    assert seg.kept == 1 and seg.dropped == 1 and len(seg.pixels) == 400
    assert seg.pixels[:, 0].min() == 50 and seg.pixels[:, 1].max() == 69
    win = segment(img, Thresholds(), (100, 100, 300, 200))
    assert not win.found
    assert centre_window((300, 200), 100) == (100, 50, 200, 150)
    assert hue_histogram(img, (0, 0, 300, 200)).sum() == 425


@pytest.mark.parametrize("kw", [{"h_min": -1}, {"h_max": 400}, {"s_min": 1.5}, {"i_min": -0.1},
                                {"h_min": 160, "h_max": 65}])
def test_thresholds_out_of_range(kw):
    with pytest.raises(ConfigError):
        Thresholds(**kw).check()


@pytest.mark.parametrize("window", [(700, 10, 640, 100), (10, 10, 10, 10), (900, 700, 1000, 800)])
def test_an_empty_window_finds_nothing(window):
    """A window the image clips to nothing (off the frame, or of zero size) is an empty segmentation, not a crash
    inside OpenCV: a green frame, so anything found would have come from outside the window."""
    img = np.zeros((480, 640, 3), np.uint8)
    img[:, :, 1] = 200
    seg = segment(img, Thresholds(), window)
    assert not seg.found and seg.pixels.shape == (0, 2) and seg.mask.size == 0
    assert seg.window[2] >= seg.window[0] and seg.window[3] >= seg.window[1]
