"""Temporal validation of the ellipse (paper 003, "Needle tracking"): a search window that follows the
needle, and the 30 % rule on the ellipse's parameters.

At start-up the needle must pass the central ``search_px`` square.  Once found, the next search window is
the needle's bounding box moved by the motion vector m_t = c_t - c_(t-1) and expanded by ``margin_px``; a new
ellipse is valid when its centre lies in the window and x0, y0, a, b each changed by less than
``max_change`` of their previous value (theta is not checked: it can turn fast).  A discarded ellipse
leaves the reference as it was.  While nothing is found the window keeps growing by ``margin_px`` per frame;
after ``reinit_after`` discards in a row the reference is dropped and the next ellipse starts tracking again.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from surgapp_needle_ar.segmentation import centre_window, clip_window

#: Per-frame states (the paper's tracking shares).
INIT, TRACKED, DISCARDED, LOST = "init", "tracked", "discarded", "lost"


@dataclass
class WindowTracker:
    """The search window and validation state of one method."""

    size: tuple[int, int]
    search_px: int = 200
    margin_px: float = 50.0
    max_change: float = 0.3
    reinit_after: int = 10
    lost_window: str = "grow"  # "grow": expand by the margin per frame; "full": search the whole image
    _ref: np.ndarray | None = field(default=None, repr=False)  # x0, y0, a, b of the last valid ellipse
    _box: tuple[float, float, float, float] | None = field(default=None, repr=False)
    _motion: np.ndarray = field(default_factory=lambda: np.zeros(2), repr=False)
    _window: tuple[int, int, int, int] | None = field(default=None, repr=False)
    _discards: int = 0

    @property
    def initialised(self) -> bool:
        return self._ref is not None

    def window(self) -> tuple[int, int, int, int]:
        """Where to segment this frame."""
        if self._window is None:
            self._window = centre_window(self.size, self.search_px)
        return self._window

    def search_whole_frame(self) -> None:
        """The next frame is segmented over the whole image, whatever the window was (the tracker's choice: a
        provisional track's other piece may lie beyond the window round the one it follows)."""
        self._window = (0, 0, *self.size)

    def not_found(self) -> str:
        """Nothing green in the window: ``init`` before the first find, else ``lost`` (the window grows)."""
        if not self.initialised:
            return INIT
        x0, y0, x1, y1 = self.window()
        m = self.margin_px
        self._window = (0, 0, *self.size) if self.lost_window == "full" else \
            clip_window((x0 - m, y0 - m, x1 + m, y1 + m), self.size)
        return LOST

    def check(self, params: np.ndarray, centre_px: np.ndarray, box: tuple[float, float, float, float]) -> str:
        """Validate an ellipse (x0, y0, a, b), its centre in image pixels and the needle's pixel box;
        update the window and reference when valid.  Returns the frame's state."""
        if not self.initialised:
            self._accept(params, centre_px, box)
            return INIT
        x0, y0, x1, y1 = self.window()
        inside = x0 <= centre_px[0] <= x1 and y0 <= centre_px[1] <= y1
        change = np.abs(params - self._ref) / np.maximum(np.abs(self._ref), 1e-9)
        if inside and np.all(change < self.max_change):
            self._accept(params, centre_px, box)
            return TRACKED
        self._discards += 1
        if self._discards >= self.reinit_after:
            self.reset()
        return DISCARDED

    def follow(self, params: np.ndarray, centre_px: np.ndarray, box: tuple[float, float, float, float]) -> str:
        """Ours: the pose was validated elsewhere (against the track's prediction); move the window and the
        reference to this ellipse.  Returns ``init`` for the first one, else ``tracked``."""
        state = TRACKED if self.initialised else INIT
        self._accept(params, centre_px, box)
        return state

    def reject(self) -> str:
        """Ours: a discarded pose (counted toward re-initialisation like a failed check)."""
        was = self.initialised
        self._discards += 1
        if self._discards >= self.reinit_after:
            self.reset()
        return DISCARDED if was else INIT

    def reset(self) -> None:
        """Back to start-up: the next ellipse found is taken as the new reference."""
        self._ref, self._box, self._discards = None, None, 0
        self._motion = np.zeros(2)
        self._window = (0, 0, *self.size) if self.lost_window == "full" else None

    def restart(self) -> None:
        """A new sequence: back to start-up with the start search area in the image centre (the paper's start), not
        the whole frame ``reset`` gives a lost track with ``lost_window = "full"``."""
        self.reset()
        self._window = None

    def _accept(self, params: np.ndarray, centre_px: np.ndarray, box: tuple[float, float, float, float]) -> None:
        if self._ref is not None:
            self._motion = params[:2] - self._ref[:2]
        self._ref, self._box, self._discards = np.array(params, dtype=float), box, 0
        bx0 = min(box[0], centre_px[0]) + self._motion[0]
        by0 = min(box[1], centre_px[1]) + self._motion[1]
        bx1 = max(box[2], centre_px[0]) + self._motion[0]
        by1 = max(box[3], centre_px[1]) + self._motion[1]
        m = self.margin_px
        self._window = clip_window((bx0 - m, by0 - m, bx1 + m, by1 + m), self.size)
        x0, y0, x1, y1 = self._window
        if x1 <= x0 or y1 <= y0:
            # the motion carried the window off the image (a needle leaving it fast, its ellipse's centre outside):
            # the box where it was last seen, without the motion (an empty window cannot be segmented)
            self._window = clip_window((min(box[0], centre_px[0]) - m, min(box[1], centre_px[1]) - m,
                                        max(box[2], centre_px[0]) + m, max(box[3], centre_px[1]) + m), self.size)
