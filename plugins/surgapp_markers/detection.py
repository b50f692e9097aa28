"""ArUco marker and board detection and pose estimation (OpenCV 5), free of any plugin or device state.

Single markers are solved with SOLVEPNP_IPPE_SQUARE through ``solvePnPGeneric``, which returns both
solutions of the planar ambiguity with their reprojection errors: a marker seen nearly front-on at a
distance has two poses that explain the image almost equally well (the ratio of the errors near 1).
Boards are solved from all their points (``matchImagePoints`` + ``solvePnP``), which removes that ambiguity.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from surgapp.geometry import T_from_rvec_tvec

MIN_BOARD_POINTS = 6


@dataclass(frozen=True)
class MarkerPose:
    """One detected marker: its image corners (4x2, TL TR BR BL) and ``T_camera_marker``."""

    id: int
    corners: np.ndarray
    T: np.ndarray
    reprojection_px: float  # RMS over the 4 corners, best solution
    ambiguity: float  # best / second-best reprojection error, in [0, 1]; near 1 = ambiguous
    T_alternative: np.ndarray | None  # the other IPPE solution


@dataclass(frozen=True)
class BoardPose:
    """One detected board: ``T_camera_board``, its matched points and RMS reprojection error."""

    name: str
    T: np.ndarray
    object_points: np.ndarray  # (N, 3)
    image_points: np.ndarray  # (N, 2)
    reprojection_px: float
    marker_ids: np.ndarray  # ids of the board's markers seen


def make_detector(dictionary: cv2.aruco.Dictionary, refine: str = "subpix") -> cv2.aruco.ArucoDetector:
    """An ArucoDetector with corner refinement ``none`` | ``subpix`` | ``contour``."""
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = {"none": cv2.aruco.CORNER_REFINE_NONE,
                                     "subpix": cv2.aruco.CORNER_REFINE_SUBPIX,
                                     "contour": cv2.aruco.CORNER_REFINE_CONTOUR}[refine]
    return cv2.aruco.ArucoDetector(dictionary, params)


def marker_object_points(length: float) -> np.ndarray:
    """The 4 corners (TL, TR, BR, BL) of a marker of side ``length`` in its frame (centre, x right, y up, z out)."""
    h = length / 2.0
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]], dtype=np.float64)


def detect(detector: cv2.aruco.ArucoDetector, gray: np.ndarray) -> tuple[list[np.ndarray], np.ndarray, list]:
    """Marker corners (list of 4x2 float arrays), ids (N,) int, and rejected candidates."""
    corners, ids, rejected = detector.detectMarkers(gray)
    ids = np.zeros(0, dtype=np.int32) if ids is None else ids.reshape(-1).astype(np.int32)
    return [c.reshape(4, 2).astype(np.float64) for c in corners], ids, list(rejected)


def marker_pose(marker_id: int, corners: np.ndarray, length: float, K: np.ndarray,
                dist: np.ndarray) -> MarkerPose | None:
    """``T_camera_marker`` by IPPE_SQUARE with the ambiguity ratio; None when OpenCV finds no solution."""
    obj = marker_object_points(length)
    n, rvecs, tvecs, errors = cv2.solvePnPGeneric(obj, corners.reshape(4, 1, 2), K, dist,
                                                  flags=cv2.SOLVEPNP_IPPE_SQUARE)
    if n < 1:
        return None
    errors = np.asarray(errors, dtype=float).reshape(-1)
    order = np.argsort(errors)
    best = order[0]
    T = T_from_rvec_tvec(rvecs[best], tvecs[best])
    if T[2, 3] <= 0:
        return None  # behind the camera: not a physical solution
    alt = T_from_rvec_tvec(rvecs[order[1]], tvecs[order[1]]) if n > 1 else None
    ambiguity = float(errors[best] / errors[order[1]]) if n > 1 and errors[order[1]] > 0 else 0.0
    return MarkerPose(int(marker_id), corners, T, float(errors[best]), ambiguity, alt)


def board_pose(name: str, board: cv2.aruco.Board, corners: list[np.ndarray], ids: np.ndarray, K: np.ndarray,
               dist: np.ndarray, gray: np.ndarray | None = None,
               charuco: cv2.aruco.CharucoDetector | None = None) -> BoardPose | None:
    """``T_camera_board`` from the detected markers (grid) or interpolated chessboard corners (ChArUco).

    None when fewer than MIN_BOARD_POINTS points of the board are seen.
    """
    mine = np.isin(ids, np.asarray(board.getIds()).reshape(-1))
    if not mine.any():
        return None
    sel_corners = [corners[i].reshape(1, 4, 2).astype(np.float32) for i in np.flatnonzero(mine)]
    sel_ids = ids[mine].reshape(-1, 1)
    if charuco is not None:
        cc, ci, _, _ = charuco.detectBoard(gray, markerCorners=sel_corners, markerIds=sel_ids)
        if ci is None or len(ci) < MIN_BOARD_POINTS:
            return None
        obj, img = board.matchImagePoints(cc, ci)
    else:
        obj, img = board.matchImagePoints(sel_corners, sel_ids)
    if obj is None or len(obj) < MIN_BOARD_POINTS:
        return None
    obj = obj.reshape(-1, 3).astype(np.float64)
    img = img.reshape(-1, 2).astype(np.float64)
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        return None
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, dist, rvec, tvec)
    proj, _ = cv2.projectPoints(obj, rvec, tvec, K, dist)
    rms = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img) ** 2, axis=1))))
    T = T_from_rvec_tvec(rvec, tvec)
    if T[2, 3] <= 0:
        return None
    return BoardPose(name, T, obj, img, rms, ids[mine].copy())


def side_lengths_on_plane(corners: np.ndarray, T_camera_plane: np.ndarray, K: np.ndarray,
                          dist: np.ndarray) -> np.ndarray:
    """The 4 side lengths (m) of a quad's image ``corners`` back-projected onto the plane z = 0 of ``T_camera_plane``.

    Used to measure a marker's printed size against a board whose pose is known from its own geometry.
    """
    rays = cv2.undistortPoints(corners.reshape(-1, 1, 2), K, dist).reshape(-1, 2)
    d = np.column_stack([rays, np.ones(len(rays))])  # ray directions in the camera frame
    n = T_camera_plane[:3, 2]
    p0 = T_camera_plane[:3, 3]
    s = (n @ p0) / (d @ n)
    pts = d * s[:, None]
    return np.linalg.norm(pts - np.roll(pts, -1, axis=0), axis=1)


def draw(image: np.ndarray, corners: list[np.ndarray], ids: np.ndarray, K: np.ndarray, dist: np.ndarray,
         axes: list[tuple[np.ndarray, float]], rejected: list | None = None) -> np.ndarray:
    """A copy of ``image`` with the markers outlined and numbered, rejected candidates in red, and axes
    (``T_camera_x``, length m) drawn with cv2.drawFrameAxes."""
    out = image.copy()
    if rejected:
        cv2.aruco.drawDetectedMarkers(out, rejected, borderColor=(0, 0, 255))
    if len(ids):
        cv2.aruco.drawDetectedMarkers(out, [c.reshape(1, 4, 2).astype(np.float32) for c in corners],
                                      ids.reshape(-1, 1))
    for T, length in axes:
        rvec, _ = cv2.Rodrigues(T[:3, :3])
        cv2.drawFrameAxes(out, K, dist, rvec, T[:3, 3].reshape(3, 1), length, 2)
    return out
