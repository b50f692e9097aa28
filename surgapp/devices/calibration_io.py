"""Which calibration a camera backend reports: its ``calibration`` file, one embedded in a recording, or
(only when the session allows it) an approximate K from the image size.

The calibration type and its files live in ``surgapp.vision.calibration``; this module only decides.
"""

from __future__ import annotations

import logging

from surgapp.vision.calibration import (CalibrationError, CameraCalibration, approximate_calibration,
                                        load_calibration)

log = logging.getLogger(__name__)


def resolve_calibration(role: str, path: str | None, approximate: bool, size: tuple[int, int],
                        embedded: CameraCalibration | None = None) -> CameraCalibration:
    """The intrinsics a camera backend should report for images of ``size``.

    Order: the ``calibration`` file when given, else one embedded in the source (a recording), else an
    approximate K only when the session explicitly allows it; otherwise a ConfigError saying how to fix it.
    """
    if path:
        return load_calibration(path).scaled_to(size)
    if embedded is not None:
        if embedded.approximate:
            log.warning("devices.%s: the recording's intrinsics are APPROXIMATE (guessed from the image size); "
                        "poses and sizes are not metric", role)
        return embedded.scaled_to(size)
    if approximate:
        calib = approximate_calibration(size)
        log.warning("devices.%s: no calibration file; using an APPROXIMATE K from the image size %dx%d "
                    "(60 deg field of view, no distortion): poses and sizes are not metric until the camera is "
                    "calibrated (`surgapp run camera-calib-webcam`, or camera_calib on photos or a video).",
                    role, *size)
        return calib
    raise CalibrationError(f"devices.{role}: no camera calibration. Set calibration = \"path/to/camera.json\" "
                           f"(JSON or OpenCV YAML with camera_matrix, distortion_coefficients, image_width, "
                           f"image_height); marker and board poses need it. For a quick look only, set "
                           f"approximate_intrinsics = true (K guessed from the image size, poses not metric).")
