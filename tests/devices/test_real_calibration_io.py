"""Which calibration a camera backend reports (resolve_calibration); the files themselves are tested in
tests/vision/test_calibration.py."""

from __future__ import annotations

import numpy as np
import pytest

from surgapp.devices.calibration_io import resolve_calibration
from surgapp.vision.calibration import CalibrationError, CameraCalibration, save_calibration


def test_resolve_without_calibration_needs_explicit_approximation(caplog):
    with pytest.raises(CalibrationError, match="approximate_intrinsics = true"):
        resolve_calibration("cam", None, False, (640, 480))
    c = resolve_calibration("cam", None, True, (640, 480))
    assert c.approximate and "APPROXIMATE" in caplog.text
    # 60 degree horizontal field: f = (640 / 2) / tan(30 deg), square pixels, centred, no distortion
    assert c.K[0, 0] == pytest.approx(320.0 / np.tan(np.radians(30.0))) == c.K[1, 1]
    assert (c.K[0, 2], c.K[1, 2]) == pytest.approx((319.5, 239.5)) and not np.any(c.dist)


def test_resolve_prefers_the_file_then_the_embedded_one(tmp_path):
    K = np.array([[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]])
    embedded = CameraCalibration(K, np.zeros(5), (640, 480), rms_px=0.3)
    path = save_calibration(tmp_path / "c.json", CameraCalibration(2 * K - np.diag([0, 0, 1.0]), np.zeros(5),
                                                                   (1280, 960), rms_px=0.2))
    from_file = resolve_calibration("cam", str(path), False, (640, 480), embedded)
    assert from_file.K[0, 0] == pytest.approx(600.0) and from_file.rms_px == pytest.approx(0.1)
    assert resolve_calibration("cam", None, False, (640, 480), embedded) is embedded
    with pytest.raises(CalibrationError, match="does not exist"):
        resolve_calibration("cam", str(tmp_path / "none.json"), True, (640, 480))
