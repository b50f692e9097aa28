"""Board views from a camera stream: detect the board per frame and keep the views worth calibrating from.

Live (``selection = "live"``): a view is kept when the board is still and adds coverage
(``surgapp.vision.coverage.ViewSelector``); the per-frame decision runs on OpenCV's unrefined corners, on a
half-size copy of large frames (the board's corners are re-detected at full size, with ``refine``, only for
the frames kept), which is what keeps a 1280x720 stream near frame rate; the rough board pose the selector needs
comes from a 60-degree approximate K, so no earlier calibration decides what is taken.  Batch (``"all"``):
every frame with a usable board is a view (no pose needed; the coverage of the image area is still counted).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Iterable

import cv2
import numpy as np

from surgapp.errors import ConfigError
from surgapp.vision.boards import BoardSpec
from surgapp.vision.calibrate import usable_view
from surgapp.vision.calibration import approximate_calibration
from surgapp.vision.coverage import ViewDecision, ViewSelector
from surgapp.vision.detection import BoardObservation, detect_board
from surgapp.vision.pnp import PnPError, solve_pnp

#: Frames wider than this are pre-screened at half size in live selection.
PREVIEW_MAX_WIDTH = 960


@dataclass(frozen=True)
class View:
    """One kept board view: the frame it came from and the board's points in it."""

    frame_index: int
    stamp: float
    object_points: np.ndarray  # (N, 3) m, board frame
    image_points: np.ndarray  # (N, 2) px
    ids: np.ndarray  # (N,) point ids


@dataclass
class CaptureStats:
    """What the capture saw, for the results and for a clear error when it found nothing."""

    frames: int = 0
    frames_with_board: int = 0
    markers_seen: int = 0  # ArUco markers of the board's dictionary seen (ChArUco: tells a wrong cols/rows apart)
    size: tuple[int, int] | None = None


class Capture:
    """Feed frames with ``add``; ``views`` holds what was kept, ``selector`` the coverage."""

    def __init__(self, spec: BoardSpec, selection: str, *, still_px: float = 1.0, min_new_cells: int = 2,
                 on_view: Any = None, refine: str = "none") -> None:
        self.spec, self.selection, self.refine = spec, selection, refine
        self.still_px, self.min_new_cells = still_px, min_new_cells
        self.on_view = on_view
        self.views: list[View] = []
        self.stats = CaptureStats()
        self.selector: ViewSelector | None = None
        self._rough: Any = None

    def add(self, frame: Any) -> ViewDecision | None:
        """Consider one CameraFrame; returns the live decision (None in batch mode)."""
        gray = cv2.cvtColor(frame.image, cv2.COLOR_BGR2GRAY) if frame.image.ndim == 3 else frame.image
        size = (gray.shape[1], gray.shape[0])
        self._check_size(size, frame.index)
        self.stats.frames += 1
        if self.selection == "all":
            obs = detect_board(gray, self.spec, refine=self.refine)
            self._count(obs)
            if self._usable(obs):  # batch takes every usable view: only the covered image area is counted
                self.selector.cover(obs.image_points)
                self._append(frame, obs)
            return None
        scale = 0.5 if size[0] > PREVIEW_MAX_WIDTH else 1.0
        small = gray if scale == 1.0 else cv2.resize(gray, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        obs = detect_board(small, self.spec, refine="none")  # OpenCV's corners are enough to decide
        self._count(obs)
        T = self._pose(obs, scale) if self._usable(obs) else None
        pts = obs.image_points / scale
        decision = self.selector.offer(obs.ids, pts, T) if T is not None else \
            self.selector.offer(np.zeros(0), np.zeros((0, 2)), None)
        if decision.taken:
            full = detect_board(gray, self.spec, refine=self.refine)  # full size
            if self._usable(full):
                self._append(frame, full)
        return decision

    def _check_size(self, size: tuple[int, int], index: int) -> None:
        if self.stats.size is None:
            self.stats.size = size
            self.selector = ViewSelector(size, still_px=self.still_px, min_new_cells=self.min_new_cells)
            self._rough = approximate_calibration(size)
        elif size != self.stats.size:
            raise ConfigError(f"frame {index} is {size[0]}x{size[1]} but the first was {self.stats.size[0]}x"
                              f"{self.stats.size[1]}: images of different sizes cannot share one calibration; "
                              f"calibrate each resolution separately")

    def _count(self, obs: BoardObservation) -> None:
        self.stats.frames_with_board += bool(obs.found)
        self.stats.markers_seen += len(obs.marker_ids)

    @staticmethod
    def _usable(obs: BoardObservation) -> bool:
        return obs.found and usable_view(obs.object_points)

    def _pose(self, obs: BoardObservation, scale: float) -> np.ndarray | None:
        K = self._rough.K.copy()
        if scale != 1.0:
            K[:2] *= scale
        try:
            return solve_pnp(obs.object_points, obs.image_points, K, None, method="ippe", refine=False).T
        except PnPError:
            return None

    def _append(self, frame: Any, obs: BoardObservation) -> None:
        view = View(int(frame.index), float(frame.stamp), obs.object_points.copy(), obs.image_points.copy(),
                    obs.ids.copy())
        self.views.append(view)
        if self.on_view is not None:
            self.on_view(len(self.views) - 1, view, frame)


def nothing_found_message(spec: BoardSpec, stats: CaptureStats) -> str:
    """The one line telling the user why no view had the board, and what to check."""
    seen = f"{stats.frames} frame{'s' if stats.frames != 1 else ''}"
    if spec.kind == "chessboard":
        return (f"params.board: no {spec.cols} x {spec.rows} chessboard in any of the {seen}; check cols x rows: "
                f"they count INNER corners (a 10 x 7-square chessboard has 9 x 6 inner corners)")
    if spec.kind == "charuco":
        if stats.markers_seen:
            return (f"params.board: ArUco markers of {spec.dictionary} were seen but no ChArUco corners in {seen}; "
                    f"check cols x rows (they count squares: {spec.cols} x {spec.rows}), square/marker lengths, and "
                    f"legacy = true for boards printed by OpenCV < 4.6 or calib.io with an even number of rows")
        return (f"params.board: no marker of {spec.dictionary} in any of the {seen}; check the board's dictionary "
                f"and that it is in view and lit")
    return f"params.board: no {spec.kind} board in any of the {seen}; check its kind, cols, rows and dictionary"


def frames_until(frames: Iterable[Any], capture: Capture, max_views: int) -> Iterable[tuple[Any, Any]]:
    """Yield (frame, decision) for each frame, stopping once ``max_views`` views are kept (0: never)."""
    for frame in frames:
        decision = capture.add(frame)
        yield frame, decision
        if max_views and len(capture.views) >= max_views:
            return
