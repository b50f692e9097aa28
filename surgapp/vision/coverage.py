"""Which board views a live calibration keeps: the board must be still and the view must add coverage.

A good calibration set covers the whole image area (distortion lives at the edges), tilts the board in
several directions (the focal length is only observable through foreshortening) and varies the distance.
``ViewSelector.offer`` decides per frame from the board's detected corners and a rough board pose:

- **still**: the corners seen in this and the previous frame moved less than ``still_px`` (a moving board
  gives motion-blurred, rolling-shutter-skewed corners);
- **new**: the view puts corners into at least ``min_new_cells`` cells of a grid over the image that no kept
  view reached, or falls into a (board position in a 3 x 3 split of the image, tilt, tilt direction,
  distance) bin no kept view has;
- **distinct**: it differs from every kept view by ``min_rotation_deg`` or ``min_shift`` (a fraction of the
  image diagonal, of the board centre) or 15 % in distance, so a board resting at a bin boundary is not
  taken again and again.

Written here because OpenCV has no view selection; the rule is the one interactive calibration tools use
(kalibr / calib.io / OpenCV's interactive-calibration sample: stillness + coverage).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

TILT_EDGES_DEG = (12.0, 25.0, 40.0)  # bins: < 12, 12-25, 25-40, >= 40
AZIMUTH_BINS = 6  # tilt direction sectors (for tilted views)
DISTANCE_RATIO = 1.3  # distance bins grow by this factor


@dataclass(frozen=True)
class ViewDecision:
    """What ``offer`` decided and why (shown to the user while capturing)."""

    taken: bool
    still: bool
    new_cells: int
    new_bin: bool
    reason: str


@dataclass
class ViewSelector:
    """Stateful still + coverage view selection over one image size (see the module docstring)."""

    size: tuple[int, int]
    grid: tuple[int, int] = (8, 6)
    still_px: float = 1.0
    min_new_cells: int = 2
    min_rotation_deg: float = 8.0
    min_shift: float = 0.08
    covered: np.ndarray = field(init=False)
    _bins: set = field(init=False, default_factory=set)
    _kept: list = field(init=False, default_factory=list)  # (R, centre_px, distance)
    _previous: dict = field(init=False, default_factory=dict)  # id -> (x, y) of the last frame

    def __post_init__(self) -> None:
        self.covered = np.zeros((self.grid[1], self.grid[0]), dtype=np.int32)

    @property
    def coverage(self) -> float:
        """Share of the image grid cells some kept view has corners in."""
        return float(np.count_nonzero(self.covered)) / self.covered.size

    def offer(self, ids: np.ndarray, image_points: np.ndarray, T_camera_board: np.ndarray | None) -> ViewDecision:
        """Decide on one frame's detection (point ids, (N, 2) pixels, rough board pose or None)."""
        ids = np.asarray(ids).reshape(-1)
        pts = np.asarray(image_points, dtype=np.float64).reshape(-1, 2)
        still = self._still(ids, pts)
        self._previous = dict(zip(ids.tolist(), map(tuple, pts)))
        if len(pts) == 0 or T_camera_board is None:
            return ViewDecision(False, still, 0, False, "no board")
        if not still:
            return ViewDecision(False, False, 0, False, "board moving")
        cells = self.cells(pts)
        new_cells = int(np.count_nonzero(cells & (self.covered == 0)))
        key = self.pose_bin(T_camera_board, self._region(pts))
        new_bin = key not in self._bins
        if new_cells < self.min_new_cells and not new_bin:
            return ViewDecision(False, True, new_cells, False, "adds no coverage")
        if not self._distinct(T_camera_board, pts):
            return ViewDecision(False, True, new_cells, new_bin, "too close to a kept view")
        self.keep(pts, T_camera_board)
        return ViewDecision(True, True, new_cells, new_bin, "taken")

    def keep(self, image_points: np.ndarray, T_camera_board: np.ndarray) -> None:
        """Count a view as kept: its cells covered, its pose bin and pose remembered (``offer`` calls it)."""
        pts = np.asarray(image_points, dtype=np.float64).reshape(-1, 2)
        self.cover(pts)
        self._bins.add(self.pose_bin(T_camera_board, self._region(pts)))
        self._kept.append((np.asarray(T_camera_board)[:3, :3].copy(), pts.mean(axis=0),
                           float(np.linalg.norm(np.asarray(T_camera_board)[:3, 3]))))

    def cover(self, image_points: np.ndarray) -> None:
        """Count the grid cells these points reach as covered (a view kept without pose-based selection)."""
        self.covered += self.cells(image_points)

    def cells(self, image_points: np.ndarray) -> np.ndarray:
        """(rows, cols) 0/1 mask of the grid cells holding at least one of the points."""
        gx, gy = self.grid
        w, h = self.size
        pts = np.asarray(image_points, dtype=np.float64).reshape(-1, 2)
        cx = np.minimum(np.maximum((pts[:, 0] * (gx / w)).astype(int), 0), gx - 1)
        cy = np.minimum(np.maximum((pts[:, 1] * (gy / h)).astype(int), 0), gy - 1)
        mask = np.zeros((gy, gx), dtype=np.int32)
        mask[cy, cx] = 1
        return mask

    def _region(self, pts: np.ndarray) -> int:
        """Which cell of a 3 x 3 split of the image the board's centre lies in."""
        c = pts.mean(axis=0) / np.asarray(self.size, dtype=np.float64)
        i, j = np.clip((c * 3).astype(int), 0, 2)
        return int(3 * j + i)

    @staticmethod
    def pose_bin(T_camera_board: np.ndarray, region: int = 0) -> tuple[int, int, int, int]:
        """(image region, tilt bin, tilt-direction sector or -1 when nearly fronto-parallel, distance bin)."""
        T = np.asarray(T_camera_board, dtype=np.float64)
        normal = T[:3, 2] * np.sign(T[2, 2] or 1.0)  # board normal pointing away from the camera
        tilt = float(np.degrees(np.arccos(np.clip(normal[2], -1.0, 1.0))))
        tilt_bin = int(np.searchsorted(TILT_EDGES_DEG, tilt))
        azimuth = -1 if tilt_bin == 0 else int((np.arctan2(normal[1], normal[0]) % (2 * np.pi)) /
                                                (2 * np.pi) * AZIMUTH_BINS) % AZIMUTH_BINS
        distance = max(float(np.linalg.norm(T[:3, 3])), 1e-6)
        return region, tilt_bin, azimuth, int(np.floor(np.log(distance) / np.log(DISTANCE_RATIO)))

    def _still(self, ids: np.ndarray, pts: np.ndarray) -> bool:
        common = [k for k, i in enumerate(ids.tolist()) if i in self._previous]
        if len(common) < max(4, len(ids) // 2):
            return False
        before = np.array([self._previous[ids[k]] for k in common])
        return float(np.max(np.linalg.norm(pts[common] - before, axis=1))) < self.still_px

    def _distinct(self, T: np.ndarray, pts: np.ndarray) -> bool:
        R, centre, distance = np.asarray(T)[:3, :3], pts.mean(axis=0), float(np.linalg.norm(np.asarray(T)[:3, 3]))
        diagonal = float(np.hypot(*self.size))
        for R_k, centre_k, distance_k in self._kept:
            angle = np.degrees(np.arccos(np.clip((np.trace(R_k.T @ R) - 1) / 2, -1.0, 1.0)))
            shift = np.linalg.norm(centre - centre_k) / diagonal
            if angle < self.min_rotation_deg and shift < self.min_shift and abs(distance / distance_k - 1) < 0.15:
                return False
        return True
