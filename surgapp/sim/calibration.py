"""A simulated ChArUco camera calibration, so the pipeline sees a realistic *estimate* of K and dist.

A real calibration never returns the true intrinsics: corner detection carries ~0.1-0.3 px of noise
and a dozen views constrain the model imperfectly.  We reproduce that error source faithfully and
cheaply: the board's inner corners are projected with the *true* model (``cv2.projectPoints``
with the true K and distortion) from random board poses, Gaussian noise is added to each corner,
and ``cv2.calibrateCameraExtended`` estimates K and dist exactly as a user's calibration would.
(Rendering and detecting each view would add nothing but time: detection noise is modelled here.)
The result is a ``surgapp.vision.calibration.CameraCalibration`` like any measured one.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from surgapp.vision.boards import BoardSpec
from surgapp.vision.calibration import CameraCalibration


def board_corners(cols: int = 10, rows: int = 7, square_m: float = 0.02) -> np.ndarray:
    """Inner corners (N, 3) of a cols x rows (squares) ChArUco board, centred on the board, z = 0 (m)."""
    pts = _board(cols, rows, square_m).object_points()
    return pts - pts.mean(axis=0)


def _board(cols: int, rows: int, square_m: float) -> BoardSpec:
    return BoardSpec(name="simulated", kind="charuco", cols=cols, rows=rows, square_length=square_m,
                     marker_length=0.7 * square_m, dictionary="DICT_6X6_250")


def simulate_calibration(K_true: np.ndarray, dist_true: np.ndarray, size: tuple[int, int], *, seed: int,
                         views: int = 15, corner_noise_px: float = 0.2, cols: int = 10, rows: int = 7,
                         square_m: float | None = None) -> CameraCalibration:
    """Calibrate from ``views`` random views of a board under the true model, with corner noise (px, per axis).

    Board size defaults to about 60% of the image width at 0.3-0.6 of its "fill" distance, tilted up to
    40 degrees; only corners inside the image count (a partial ChArUco view, as in practice).
    """
    K_true = np.asarray(K_true, dtype=np.float64)
    dist_true = np.asarray(dist_true, dtype=np.float64).ravel()
    w, h = size
    rng = np.random.default_rng(seed)
    square = square_m if square_m is not None else 0.02
    obj = board_corners(cols, rows, square)
    board_w = cols * square
    fill = K_true[0, 0] * board_w / w  # distance at which the board spans the image width
    objs, imgs = [], []
    attempts = 0
    while len(objs) < views:
        attempts += 1
        if attempts > 50 * views:
            raise RuntimeError("simulated calibration could not place enough board views in the image")
        z = fill * rng.uniform(1.2, 2.2)
        tilt = Rotation.from_rotvec(rng.normal(size=3) * np.radians(20)).as_matrix()
        R = tilt @ Rotation.from_euler("z", rng.uniform(-30, 30), degrees=True).as_matrix()
        # aim the board centre anywhere in the central 70% of the image
        u, v = rng.uniform(0.15, 0.85) * w, rng.uniform(0.15, 0.85) * h
        t = z * np.array([(u - K_true[0, 2]) / K_true[0, 0], (v - K_true[1, 2]) / K_true[1, 1], 1.0])
        cam = obj @ R.T + t
        if np.any(cam[:, 2] <= 0.05 * z):
            continue
        img = cv2.projectPoints(obj, cv2.Rodrigues(R)[0], t, K_true, dist_true)[0].reshape(-1, 2)
        inside = (img[:, 0] >= 2) & (img[:, 0] <= w - 3) & (img[:, 1] >= 2) & (img[:, 1] <= h - 3)
        if inside.sum() < 0.6 * len(obj):
            continue
        noisy = img[inside] + rng.normal(scale=corner_noise_px, size=(inside.sum(), 2))
        objs.append(obj[inside].astype(np.float32))
        imgs.append(noisy.astype(np.float32).reshape(-1, 1, 2))
    flags = cv2.CALIB_RATIONAL_MODEL if dist_true.size > 5 else 0
    rms, K, dist, _, _, std_in, _, per_view = cv2.calibrateCameraExtended(objs, imgs, (w, h), None, None,
                                                                           flags=flags)
    std = std_in.ravel()
    return CameraCalibration(
        K, dist.ravel(), (int(w), int(h)), rms_px=float(rms), per_view_rms_px=tuple(per_view.ravel().tolist()),
        std_intrinsics={"fx": float(std[0]), "fy": float(std[1]), "cx": float(std[2]), "cy": float(std[3])},
        board=_board(cols, rows, square).to_table(), source="simulated",
        meta={"views": int(views), "corner_noise_px": float(corner_noise_px), "seed": int(seed)})
