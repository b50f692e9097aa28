"""The recorded frame tints the segmentation's mask where its pixels are: the mask covers the segmentation's own
window, which is the whole frame for a band the search window cut (``tracking._whole_band``) while the result's
search window stays smaller.  Before, the mask was laid over the search window: ``surgapp run needle-sim`` stopped
with an IndexError on such a frame."""

from types import SimpleNamespace

import numpy as np

from surgapp.vision.calibration import CameraCalibration
from surgapp_needle_ar.cues import annotate
from surgapp_needle_ar.ellipse import Lens
from surgapp_needle_ar.segmentation import Segmentation

SIZE = (80, 60)
LENS = Lens(CameraCalibration(K=np.array([[60.0, 0, 39.5], [0, 60.0, 29.5], [0, 0, 1]]), dist=np.zeros(5), size=SIZE))


def test_the_mask_is_tinted_in_its_own_window():
    mask = np.zeros((SIZE[1], SIZE[0]), np.uint8)
    mask[50:53, 5:70] = 255  # a band across the frame, below the search window
    ys, xs = np.nonzero(mask)
    seg = Segmentation((0, 0, *SIZE), np.column_stack([xs, ys]), 1, 0, mask)
    result = SimpleNamespace(window=(20, 10, 60, 40), segmentation=seg, fit=None, pose=None, edge_on=False)
    image = np.full((SIZE[1], SIZE[0], 3), 40, np.uint8)
    out = annotate(image, LENS, results={"ours": result}, primary="ours")
    tinted = np.any(out != image, axis=2)
    assert tinted[mask > 0].all()
    assert not tinted[20:30, 30:50].any()  # inside the search window, off the mask: untouched
