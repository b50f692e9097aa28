"""Ground-truth target pose from an ArUco grid board placed under the target (paper 001, IV-A).

The board frame is OpenCV's GridBoard frame: origin at the first marker's top-left corner, x to the
right, y down, z into the board (the same axes as the target frame, see target_model.py).
``T_board_target`` places the target on the board, so T_cam_target = T_cam_board T_board_target.
The board pose is solved with planar PnP (IPPE, surgapp.vision.pnp) on every detected marker corner,
refined with Levenberg-Marquardt; its RMS reprojection residual is returned as a quality figure.

One view's grid pose is only as good as the part of the board it sees: where the wound's edge and the
target leave a narrow strip of markers (2-3 markers along one side) it was off by 2-30 deg / 10-90 mm.
The board does not move while a dataset is collected, so :func:`register_board` fits its pose in the
world once from many views (the robot's camera poses known), minimising every sighted corner's
reprojection error at once; every position's ground truth is then that pose seen from the camera pose
the robot reports (what a lab does after registering a fixed target to the robot).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np
from scipy.optimize import least_squares

from surgapp.errors import SurgappError
from surgapp.geometry import compose, invert, make_T, T_from_rvec_tvec, validate_T
from surgapp.vision.pnp import project, reprojection_errors


class GroundTruthError(SurgappError):
    """The grid cannot give a pose for this image (not seen, too few markers)."""


@dataclass(frozen=True, eq=False)
class GridPose:
    T_cam_target: np.ndarray
    T_cam_board: np.ndarray
    n_markers: int
    residual_px: float          # RMS reprojection error of the marker corners
    ids: tuple[int, ...]


class GridGroundTruth:
    """An ArUco GridBoard of ``markers_x`` x ``markers_y`` markers of side ``marker_len_m``, ``sep_m`` apart."""

    def __init__(self, dictionary: int | str = "DICT_4X4_50", markers_x: int = 5, markers_y: int = 5,
                 marker_len_m: float = 0.03, sep_m: float = 0.01, T_board_target: np.ndarray | None = None, *,
                 min_markers: int = 2) -> None:
        if isinstance(dictionary, str):
            if not hasattr(cv2.aruco, dictionary):
                raise GroundTruthError(f"unknown ArUco dictionary {dictionary!r}; use e.g. 'DICT_4X4_50'")
            dictionary = getattr(cv2.aruco, dictionary)
        if markers_x < 1 or markers_y < 1 or not (marker_len_m > 0 and sep_m >= 0):
            raise GroundTruthError("the grid needs >= 1 marker each way, a positive marker size and sep >= 0")
        self.dictionary = cv2.aruco.getPredefinedDictionary(int(dictionary))
        self.board = cv2.aruco.GridBoard((int(markers_x), int(markers_y)), float(marker_len_m), float(sep_m),
                                         self.dictionary)
        self.markers_x, self.markers_y = int(markers_x), int(markers_y)
        self.marker_len_m, self.sep_m = float(marker_len_m), float(sep_m)
        self.T_board_target = np.eye(4) if T_board_target is None else validate_T(T_board_target, "T_board_target")
        self.min_markers = int(min_markers)
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        self._detector = cv2.aruco.ArucoDetector(self.dictionary, params)

    @property
    def size_m(self) -> tuple[float, float]:
        """(width, height) of the marker area in metres."""
        return (self.markers_x * self.marker_len_m + (self.markers_x - 1) * self.sep_m,
                self.markers_y * self.marker_len_m + (self.markers_y - 1) * self.sep_m)

    @staticmethod
    def centred_target(board_size_m: tuple[float, float], target_size_m: tuple[float, float],
                       lift_m: float = 0.0) -> np.ndarray:
        """T_board_target of a target lying centred on the board, ``lift_m`` above it (towards the camera)."""
        t = [(board_size_m[0] - target_size_m[0]) / 2, (board_size_m[1] - target_size_m[1]) / 2, -lift_m]
        return make_T(np.eye(3), t)

    def generate_image(self, px_per_m: float, margin_m: float = 0.0) -> np.ndarray:
        """Grey uint8 print of the board.  Pixel (u, v) covers board point
        ((u + 0.5) / px_per_m - margin_m, (v + 0.5) / px_per_m - margin_m, 0) at its centre, so the
        image spans [-margin_m, width + margin_m] x [-margin_m, height + margin_m] on the board."""
        w, h = self.size_m
        margin_px = int(round(margin_m * px_per_m))
        size = (int(round(w * px_per_m)) + 2 * margin_px, int(round(h * px_per_m)) + 2 * margin_px)
        if min(size) < 8 * max(self.markers_x, self.markers_y):
            raise GroundTruthError(f"{px_per_m} px/m gives a {size} px board image, too small to draw the markers")
        return self.board.generateImage(size, marginSize=margin_px, borderBits=1)

    def detect(self, image: np.ndarray) -> tuple[tuple, np.ndarray | None]:
        gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        corners, ids, _ = self._detector.detectMarkers(gray)
        return corners, ids

    def sighting(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(object points (N, 3) in the board frame, image points (N, 2), marker ids) of the grid's markers
        seen in ``image``; GroundTruthError when fewer than ``min_markers`` are seen."""
        corners, ids = self.detect(image)
        n = 0 if ids is None else len(ids)
        if n < self.min_markers:
            raise GroundTruthError(f"ArUco grid not seen: found {n} of its markers, need >= {self.min_markers}; "
                                   "check the board is in view, lit and in focus")
        obj, img = self.board.matchImagePoints(corners, ids)
        obj, img = obj.reshape(-1, 3).astype(np.float64), img.reshape(-1, 2).astype(np.float64)
        if len(obj) < 4 * self.min_markers:
            raise GroundTruthError(f"only {len(obj) // 4} detected markers belong to this grid, "
                                   f"need >= {self.min_markers}; is it the right dictionary/board?")
        return obj, img, np.asarray(ids).ravel()

    def estimate(self, image: np.ndarray, K: np.ndarray, dist: np.ndarray | None = None) -> GridPose:
        """T_cam_target from the markers seen in ``image``; GroundTruthError when too few are seen."""
        K = np.asarray(K, dtype=np.float64).reshape(3, 3)
        dist = np.zeros(5) if dist is None else np.asarray(dist, dtype=np.float64).ravel()
        obj, img, ids = self.sighting(image)
        pnp = _board_pnp(obj, img, K, dist)
        return GridPose(T_cam_target=pnp.T @ self.T_board_target, T_cam_board=pnp.T, n_markers=len(obj) // 4,
                        residual_px=pnp.rms_px, ids=tuple(int(i) for i in ids))


def _board_pnp(obj: np.ndarray, img: np.ndarray, K: np.ndarray, dist: np.ndarray):
    """Planar PnP (IPPE) refined with Levenberg-Marquardt on every corner; GroundTruthError when it fails."""
    from surgapp.vision.pnp import PnPError, solve_pnp
    try:
        return solve_pnp(obj, img, K, dist, method="ippe", refine=True)
    except PnPError as exc:
        raise GroundTruthError(f"PnP on the ArUco grid corners failed: {exc}") from None


@dataclass(frozen=True, eq=False)
class Sighting:
    """The grid corners one frame saw, and the camera pose (robot FK) it was taken from."""

    T_world_cam: np.ndarray
    object_points: np.ndarray    # (N, 3) board frame
    image_points: np.ndarray     # (N, 2)


@dataclass(frozen=True, eq=False)
class BoardRegistration:
    """The board's pose in the world fitted to every sighting at once (:func:`register_board`)."""

    T_world_board: np.ndarray
    n_views: int
    n_frames: int
    n_points: int
    rms_px: float               # RMS reprojection error of every corner under the fitted pose

    def T_cam_board(self, T_world_cam: np.ndarray) -> np.ndarray:
        return compose(invert(np.asarray(T_world_cam, float)), self.T_world_board)


def register_board(sightings: Sequence[Sighting], K: np.ndarray, dist: np.ndarray | None, *,
                   n_views: int = 0, outlier_px: float = 3.0) -> BoardRegistration:
    """T_world_board minimising the reprojection error of every sighted corner, with the cameras where the robot
    put them: a 6-parameter bundle with known cameras, which no OpenCV call solves (solvePnP takes one view).

    Started from the single-view pose (one per sighting) that reprojects best into all the others (a view of a
    narrow strip, a flipped planar solution or a false marker gives a poor start); corners farther than
    ``outlier_px`` from the first fit (mis-detected or mis-identified markers) are dropped before the last."""
    sightings = [s for s in sightings if len(s.object_points) >= 8]
    if not sightings:
        raise GroundTruthError("the ArUco grid was not seen (>= 2 markers) in any registration view; "
                               "check that the board sticks out around the target and is in view")
    K = np.asarray(K, float).reshape(3, 3)
    dist = np.zeros(5) if dist is None else np.asarray(dist, float).ravel()
    T_cams = [invert(s.T_world_cam) for s in sightings]

    def residuals(T: np.ndarray, keep: list[np.ndarray] | None = None) -> np.ndarray:
        out = []
        for i, (s, T_cam_world) in enumerate(zip(sightings, T_cams)):
            res = project(s.object_points, compose(T_cam_world, T), K, dist) - s.image_points
            out.append((res if keep is None else res[keep[i]]).ravel())
        return np.concatenate(out)

    starts = []
    for s in sightings:
        try:
            starts.append(compose(s.T_world_cam, _board_pnp(s.object_points, s.image_points, K, dist).T))
        except GroundTruthError:
            continue
    if not starts:
        raise GroundTruthError("PnP failed on every registration view's grid corners")
    T0 = min(starts, key=lambda T: float(np.median(np.linalg.norm(residuals(T).reshape(-1, 2), axis=1))))

    def fit(T_start: np.ndarray, keep: list[np.ndarray] | None, loss: str, scale: float) -> np.ndarray:
        sol = least_squares(lambda x: residuals(compose(T_start, T_from_rvec_tvec(x[:3], x[3:])), keep),
                            np.zeros(6), loss=loss, f_scale=scale, x_scale=np.r_[[1e-2] * 3, [1e-3] * 3])
        return compose(T_start, T_from_rvec_tvec(sol.x[:3], sol.x[3:]))

    T1 = fit(T0, None, "soft_l1", 2.0)
    keep = []
    for s, T_cam_world in zip(sightings, T_cams):
        keep.append(reprojection_errors(s.object_points, s.image_points, compose(T_cam_world, T1), K, dist)
                    < outlier_px)
    T = fit(T1, keep, "linear", 1.0)
    res = residuals(T, keep).reshape(-1, 2)
    return BoardRegistration(T, int(n_views), len(sightings), len(res), float(np.sqrt(np.mean(np.sum(res ** 2, 1)))))
