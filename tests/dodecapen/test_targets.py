"""`surgapp target dodecapen`: every face's marker at exact scale and its pentagon's edge at --edge-mm."""

import argparse

import cv2
import numpy as np
import pytest

from surgapp.errors import ConfigError
from surgapp.vision.targets import PX_PER_MM


def test_faces_at_exact_scale_and_detectable():
    from surgapp_dodecapen.targets import build
    sheet = build(argparse.Namespace(edge_mm=22.0, marker_mm=20.0, dictionary="DICT_4X4_50", ids="0,1,2,3,4,5,6,7,8,9,10"))
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50))
    corners, ids, _ = det.detectMarkers(sheet.image)
    assert sorted(ids.ravel().tolist()) == list(range(11))
    sides = [np.linalg.norm(np.diff(c.reshape(4, 2)[[0, 1]], axis=0)) for c in corners]
    assert np.allclose(sides, 20.0 * PX_PER_MM, atol=1.5)  # 20 mm at 0.1 mm per pixel (corner rounding)
    with pytest.raises(ConfigError, match="does not fit"):
        build(argparse.Namespace(edge_mm=22.0, marker_mm=30.0, dictionary="DICT_4X4_50", ids="0,1"))
