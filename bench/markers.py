"""Benchmark the markers plugin's per-frame detection beside plain OpenCV on the same images, in the same run.

    python bench/markers.py [--repeats N]

Images: 6 ArUco markers and a 7x5 ChArUco board warped into 640x480 and 1280x720 frames.  Ours: the
plugin's ``FrameDetector`` (ArUco detection, edge-fitted corners, IPPE_SQUARE per marker with both planar
solutions, ChArUco corners + board PnP).  Anchor: OpenCV alone doing the same work with its defaults
(``detectMarkers`` with CORNER_REFINE_SUBPIX, ``solvePnP`` IPPE_SQUARE per marker, ``CharucoDetector`` +
board ``solvePnP``).  Also reported: the median pose error of each at 0.3 m on these exact images, which
is what the extra time buys.
"""

from __future__ import annotations

import argparse
import statistics
import time

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from surgapp.geometry import T_from_rvec_tvec, rotation_error_deg, translation_error
from surgapp.vision import detection
from surgapp.vision.boards import BoardSpec

L = 0.04
D = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
BOARD = BoardSpec("b", "charuco", cols=7, rows=5, marker_length=0.014, square_length=0.02)


def _warp(canvas: np.ndarray, texture: np.ndarray, width_m: float, T: np.ndarray, K: np.ndarray, n: int = 4) -> None:
    """Draw a planar texture (centre origin, x right, y up, z out) into ``canvas`` in place, rendered at n x
    the resolution and area-averaged down so edges are exact."""
    h, w = texture.shape[:2]
    s = width_m / w
    A = np.array([[s, 0, (0.5 - w / 2) * s], [0, -s, (h / 2 - 0.5) * s], [0, 0, 1.0]])
    K_hi = np.diag([n, n, 1.0]) @ K
    K_hi[:2, 2] += (n - 1) / 2
    H = K_hi @ np.column_stack([T[:3, 0], T[:3, 1], T[:3, 3]]) @ A
    size = (canvas.shape[1], canvas.shape[0])
    hi = (size[0] * n, size[1] * n)
    warped = cv2.resize(cv2.warpPerspective(texture, H, hi, flags=cv2.INTER_LINEAR), size, interpolation=cv2.INTER_AREA)
    mask = cv2.resize(cv2.warpPerspective(np.full_like(texture, 255), H, hi, flags=cv2.INTER_LINEAR), size,
                      interpolation=cv2.INTER_AREA).astype(np.float32) / 255
    canvas[:] = np.round(canvas * (1 - mask) + warped * mask).astype(np.uint8)


def scene(size: tuple[int, int], seed: int = 0):
    """A grey frame with 6 markers beside a ChArUco board at ~0.3 m, and the true marker poses."""
    w, h = size
    f = 0.9 * w
    K = np.array([[f, 0, w / 2 - 0.5], [0, f, h / 2 - 0.5], [0, 0, 1.0]])
    rng = np.random.default_rng(seed)
    canvas = np.full((h, w), 120, np.uint8)
    face = Rotation.from_euler("x", 180, degrees=True)
    board = BOARD.make(D)
    px = 50
    img = board.generateImage((BOARD.cols * px + px, BOARD.rows * px + px), marginSize=px // 2)
    T = np.eye(4)
    T[:3, :3] = (Rotation.from_rotvec(rng.normal(size=3) * 0.2) * face).as_matrix()
    T[:3, 3] = [0.0, 0.0, 0.3]
    _warp(canvas, img, img.shape[1] / px * BOARD.square_length, T, K)
    truth = {}
    for i, (x, y) in enumerate([(sx * 0.125, sy * 0.055) for sx in (-1, 1) for sy in (-1, 0, 1)]):
        mid = 20 + i
        marker = cv2.copyMakeBorder(cv2.aruco.generateImageMarker(D, mid, 200), 50, 50, 50, 50,
                                    cv2.BORDER_CONSTANT, value=255)
        T = np.eye(4)
        T[:3, :3] = (Rotation.from_rotvec(rng.normal(size=3) * 0.25) * face).as_matrix()
        T[:3, 3] = [x, y, 0.3 + rng.uniform(-0.02, 0.02)]
        _warp(canvas, marker, L * 1.5, T, K)
        truth[mid] = T
    return cv2.cvtColor(canvas, cv2.COLOR_GRAY2BGR), K, truth


def ours(detector: detection.FrameDetector, image: np.ndarray, K: np.ndarray) -> dict:
    found = detector(image, K, np.zeros(5))
    return {p.id: p.T for p in found.markers}


def anchor(cv_detector, charuco, board, image: np.ndarray, K: np.ndarray) -> dict:
    gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    corners, ids, _ = cv_detector.detectMarkers(gray)
    out = {}
    obj = detection.marker_object_points(L)
    board_ids = set(BOARD.ids.tolist())
    for c, i in zip(corners, ids.ravel() if ids is not None else []):
        if int(i) in board_ids:
            continue
        ok, rvec, tvec = cv2.solvePnP(obj, c.reshape(4, 2), K, None, flags=cv2.SOLVEPNP_IPPE_SQUARE)
        out[int(i)] = T_from_rvec_tvec(rvec, tvec)
    cc, ci, _, _ = charuco.detectBoard(gray, markerCorners=corners, markerIds=ids)
    if ci is not None and len(ci) >= 6:
        o, p = board.matchImagePoints(cc, ci)
        cv2.solvePnP(o, p, K, None, flags=cv2.SOLVEPNP_IPPE)
    return out


def median_ms(fn, repeats: int) -> float:
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - t0)
    return 1000 * statistics.median(samples)


def errors(poses: dict, truth: dict) -> tuple[float, float, int]:
    t = [1000 * translation_error(T, truth[i]) for i, T in poses.items()]
    r = [rotation_error_deg(T, truth[i]) for i, T in poses.items()]
    return float(np.median(t)), float(np.median(r)), len(poses)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=30)
    args = ap.parse_args()
    ours_detector = detection.FrameDetector(D, L, (BOARD,))
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    cv_detector = cv2.aruco.ArucoDetector(D, params)
    board = BOARD.make(D)
    charuco = cv2.aruco.CharucoDetector(board)
    print(f"{'frame':>10} {'ours ms':>9} {'anchor ms':>10} {'ours mm/deg':>14} {'anchor mm/deg':>15} markers")
    for size in ((640, 480), (1280, 720)):
        image, K, truth = scene(size)
        t_ours = median_ms(lambda: ours(ours_detector, image, K), args.repeats)
        t_anchor = median_ms(lambda: anchor(cv_detector, charuco, board, image, K), args.repeats)
        eo = errors(ours(ours_detector, image, K), truth)
        ea = errors(anchor(cv_detector, charuco, board, image, K), truth)
        print(f"{size[0]}x{size[1]:<5} {t_ours:9.2f} {t_anchor:10.2f} {eo[0]:7.2f}/{eo[1]:5.2f}  "
              f"{ea[0]:8.2f}/{ea[1]:5.2f}   {eo[2]}/{ea[2]} of {len(truth)}")


if __name__ == "__main__":
    main()
