"""One method's per-frame needle tracker: segmentation -> ellipse -> both circle poses -> disambiguation ->
temporal validation, with the time each step took.  ``method = "paper"`` or ``"ours"`` picks the ellipse fit,
the disambiguation and the search policy; everything else is shared.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field

import numpy as np

from surgapp.vision.circle_pose import CirclePose, circle_poses, normal_angle
from surgapp_needle_ar import disambiguation as dis
from surgapp_needle_ar.ellipse import ArcFit, Lens, fit_centre_line, fit_paper
from surgapp_needle_ar.refine import refine
from surgapp_needle_ar.segmentation import Segmentation, Thresholds, segment
from surgapp_needle_ar.validation import DISCARDED, INIT, LOST, TRACKED, WindowTracker

METHODS = ("paper", "ours")
PRIOR_FRAMES = 3  # ours refines with the last pose as prior when it is at most this many frames old
SHORT_ARC = math.radians(30.0)  # ... and the arc seen is this much shorter than the needle's
MIN_SPAN = math.radians(100.0)  # ours reports no pose from a shorter arc (its ellipse is ill-conditioned)


@dataclass(frozen=True)
class FrameResult:
    """What one method made of one frame: state, the pose when valid (INIT or TRACKED), both candidates,
    the fit, the segmentation, the window searched and timings (ms)."""

    state: str
    pose: CirclePose | None
    candidates: tuple[CirclePose, CirclePose] | None
    choice: dis.Choice | None
    fit: ArcFit | None
    segmentation: Segmentation
    window: tuple[int, int, int, int]
    ms: float
    ms_steps: dict = field(default_factory=dict)

    @property
    def valid(self) -> bool:
        return self.state in (INIT, TRACKED) and self.pose is not None


class NeedleTracker:
    """Tracks the needle in successive frames of one camera with one method."""

    def __init__(self, method: str, lens: Lens, size: tuple[int, int], needle: dis.NeedleGeometry,
                 thresholds: Thresholds, *, search_px: int = 200, margin_px: float = 50.0, max_change: float = 0.3,
                 lambda_ratio: float = 10.0, reinit_after: int = 10,
                 depth_range: tuple[float, float] = (0.015, 0.12)) -> None:
        if method not in METHODS:
            raise ValueError(f"method {method!r}: expected one of {METHODS}")
        self.method, self.lens, self.needle, self.thresholds = method, lens, needle, thresholds
        self.lambda_ratio = lambda_ratio
        self.depth_range = depth_range  # ours: m, the circle's centre depth a pose may have
        ours = method == "ours"
        self.window = WindowTracker(size, search_px=10 ** 6 if ours else search_px, margin_px=margin_px,
                                    max_change=max_change, reinit_after=3 if ours else reinit_after,
                                    lost_window="full" if ours else "grow")
        self.history: list[np.ndarray] = []  # normals of valid frames (for the motion fallback)
        self.score = dis.ImageScore()
        self._last: CirclePose | None = None  # the last valid pose (ours: the prior of the refinement)
        self._last_age = 0

    def reset(self) -> None:
        """Forget the track (a new sequence)."""
        self.window.reset()
        self.window._window = None
        self.history.clear()
        self.score.reset()
        self._last = None

    def process(self, image: np.ndarray, *, window: tuple[int, int, int, int] | None = None,
                update: bool = True) -> FrameResult:
        """Track in one BGR frame.  ``window`` overrides the search window (full-frame timing runs pass the
        whole image and ``update=False`` so the track is not changed)."""
        t0 = time.perf_counter()
        win = self.window.window() if window is None else window
        seg = segment(image, self.thresholds, win)
        t1 = time.perf_counter()
        steps = {"segment": (t1 - t0) * 1e3}
        if seg.found and update and not self.window.initialised and window is None:
            # found in the start-up area: the whole needle is the components passing through it
            seg = segment(image, self.thresholds, touching=win)
            win = (0, 0, *self.window.size)
        if not seg.found or len(seg.pixels) < 10:
            if update:
                self.score.miss()
                self._last_age += 1
            state = self.window.not_found() if update else LOST
            return self._result(state, None, None, None, None, seg, win, t0, steps)
        try:
            und = self.lens.undistort(seg.pixels)
            fit = fit_centre_line(und, seg.pixels) if self.method == "ours" else fit_paper(und)
            t2 = time.perf_counter()
            poses = circle_poses(fit.ellipse, self.lens.K, self.needle.radius)
        except ValueError:
            state = DISCARDED if self.window.initialised else INIT
            return self._result(state, None, None, None, None, seg, win, t0, steps)
        steps["ellipse"] = (t2 - t1) * 1e3
        if self.method == "ours" and fit.span_rad < MIN_SPAN:
            # too little of the arc for a well-conditioned ellipse (the view's border or the tissue hides it):
            # no pose rather than a wrong one
            if update:
                self.score.miss()
                self._last_age += 1
            return self._result(DISCARDED if self.window.initialised else INIT, None, poses, None, fit, seg, win,
                                t0, steps)
        choice = self._choose(fit, poses)
        if self.method == "ours" and not self.depth_range[0] <= choice.pose.center[2] <= self.depth_range[1]:
            # a circle outside the working range: the ellipse of a short or cut arc went wrong
            if update:
                self.score.miss()
                self._last_age += 1
            return self._result(DISCARDED if self.window.initialised else INIT, None, poses, choice, fit, seg, win,
                                t0, steps)
        if self.method == "ours" and self._last is not None and self._last_age <= PRIOR_FRAMES and \
                fit.span_rad < self.needle.arc - SHORT_ARC:
            choice = dataclasses.replace(choice, pose=refine(choice.pose, fit.points, self.lens.K, prior=self._last))
        t3 = time.perf_counter()
        steps["pose"] = (t3 - t2) * 1e3
        if not update:
            return self._result(TRACKED, choice.pose, poses, choice, fit, seg, win, t0, steps)
        e = fit.ellipse
        centre_px = self.lens.distort_px(e.center[None])[0]
        box = (*seg.pixels.min(axis=0), *seg.pixels.max(axis=0))
        state = self.window.check(np.array([e.cx, e.cy, e.a, e.b]), centre_px, box)
        if state in (INIT, TRACKED):
            self.history = (self.history + [choice.pose.normal])[-3:]
            self._last, self._last_age = choice.pose, 0
        else:
            self._last_age += 1
        return self._result(state, choice.pose, poses, choice, fit, seg, win, t0, steps)

    def _choose(self, fit: ArcFit, poses: tuple[CirclePose, CirclePose]) -> dis.Choice:
        if self.method == "paper":
            return dis.choose_paper(fit, poses, self.lens.K, self.needle, self.history,
                                    lambda_ratio=self.lambda_ratio)
        return self.score.choose(fit, poses, self.lens.K, self.needle, self.lens.project)

    def _result(self, state, pose, poses, choice, fit, seg, win, t0, steps) -> FrameResult:
        return FrameResult(state, pose if state in (INIT, TRACKED) else None, poses, choice, fit, seg, win,
                           (time.perf_counter() - t0) * 1e3, steps)


def candidate_gap_deg(poses: tuple[CirclePose, CirclePose]) -> float:
    """The angle between the two candidate normals (deg): small when the choice hardly matters."""
    return math.degrees(normal_angle(poses[0].normal, poses[1].normal))
