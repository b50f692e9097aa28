"""One method's per-frame needle tracker: segmentation -> ellipse -> both circle poses -> disambiguation ->
temporal validation, with the time each step took.  ``method = "paper"`` or ``"ours"`` picks the ellipse fit,
the disambiguation and the search policy; everything else is shared.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from dataclasses import dataclass, field

import numpy as np

from surgapp.vision.circle_pose import CirclePose, circle_conic, circle_poses, normal_angle
from surgapp_needle_ar import arc_fit
from surgapp_needle_ar import cut_arc
from surgapp_needle_ar import disambiguation as dis
from surgapp_needle_ar.arc_angles import eccentric_anomalies, widest_inner_gap
from surgapp_needle_ar.ellipse import ArcFit, Lens, fit_centre_line, fit_paper, median
from surgapp_needle_ar.band_pose import (BORDER_PX, COVERED_SHARE, TILT_BOUND, WIDTH_SCALE, BandPose, band_bounds,
                                         band_cost, band_pose, covered_end, explains, fused, prediction_cost,
                                         track_distance, widened)
from surgapp_needle_ar.continuity import FED_FLOOR_RAD, MOTION_SPEED_M, MOTION_SPEED_RAD, Prediction, TwoHypotheses
from surgapp_needle_ar.edge_on import MODEL_FLOOR, SIGMA_FLOOR_PX, EdgeOnFit, edge_on_pose, largest_sigma
from surgapp_needle_ar.edge_on import covariance as edge_on_covariance
from surgapp_needle_ar.edges import (EdgeFit, EdgeImage, WireWidth, edge_pose, region_edge_image,
                                     shared_edge_costs)
from surgapp_needle_ar.circle_params import CHI2_5_3SIGMA
from surgapp_needle_ar.refine import fit_rms, refine
from surgapp_needle_ar.segmentation import Scratch, Segmentation, Thresholds, ring_point, segment
from surgapp_needle_ar.validation import DISCARDED, INIT, LOST, TRACKED, WindowTracker

METHODS = ("paper", "ours")
SHORT_ARC = math.radians(20.0)  # ours: an arc this much shorter than the needle's is posed from the track
# (the closed form: 10-30 deg off at 100-150 deg of arc, still 1.6-2.5 mm / 8-16 deg at 150-160 deg, which
# the cut arcs that follow then inherited through the track: 30 deg gave 2.45 mm / 8 deg in needle-sim's
# suturing, 20 deg 1.03 mm / 3.3 deg)
LONG_ARC = math.radians(30.0)  # ours: an arc this much longer than the needle's was misfitted (end caps: <= 23)
MIN_SHORT_SPAN = math.radians(35.0)  # ... and from a shorter one than this no pose at all
# ours: a break in the seen arc wider than the gripper's jaws leave (GRASP_HIDES_M of wire along it, the needle
# driver's jaw width: 17.5 deg of an 8.5 mm needle) plus PIECE_BINS centre-line bins (the spacing between two bins'
# centroids and a partial bin dropped at each piece's end, each at most bin_px / b of eccentric anomaly) is the
# tissue's: the wire in it is unseen, and an arc whose pieces together show less than MIN_PIECES of the needle's
# arc is a cut arc (``_cut``).  From 13 seeds' two-piece whole arcs (MEASUREMENTS.md, session 15): with >= 90 deg
# seen the closed form was 0.2-0.5 mm (median, suturing, 190 frames: as good as the track's cut-arc poses, 0.51),
# below it 1.9-6 mm (8 frames); counting the break as unseen against SHORT_ARC instead cost measured two-piece
# arcs of 0.2-0.5 mm (seeds 7 / 11 / 13 / 37 / 43 suturing)
GRASP_HIDES_M = 2.6e-3
PIECE_BINS = 3
MIN_PIECES = 0.5
CENTRE_LINE_BIN_PX = fit_centre_line.__kwdefaults__["bin_px"]  # the bins the tracker's centre line is fitted with
END_SIGMA_PX = CENTRE_LINE_BIN_PX / 2  # ours, a cut arc with no track posed from its ends (``_from_ends``): the seen
# ends' weight (px, in the image): the outermost centre-line bin's centroid lies up to half a bin inside its end
END_MISS_PX = END_SIGMA_PX * math.sqrt(-2.0 * math.log(1.0 - math.sqrt(0.9973)))  # ... the outer ends are the
# needle's when the fit leaves both within this of the model's (px, 7.3): each end's miss 2-D Gaussian at END_SIGMA_PX,
# the larger of the two within 3 sigma (99.73 %).  Measured (needle-sim, 25 seeds' 266 ends fits in the working range,
# MEASUREMENTS "Session 18"): the right readings' 1.4-5.7 px but 3 (8.8-23.5: ends not the needle's), the wrong ones'
# from 4.0 px (seed 83's suturing): the miss alone does not separate them, the one-branch rule and the chains do
ENDS_PRIOR = 1.0 + CENTRE_LINE_BIN_PX / END_SIGMA_PX  # ... the edge fit's prior: the ends fit at this many (3) of its
# own 1-sigmas: its noise and the ends' bias its residuals do not average down (up to a bin short of the caps)
GATE = 25.0  # ours: a pose farther from the prediction (squared normalised distance, 5 dof) is discarded
PREDICTED_GATE = 9.0  # ... and a pose leaning on the prediction (a cut arc's) farther than 3 sigma
REINIT_AFTER = 2  # ... unless this many were discarded in a row: then the track restarts from the image
STALE_S = 0.5  # ours: a whole arc this long after the last pose restarts both tracks from the image's choice (its
# cost, not continuity: needle-sim seed 11's run restarted on the wrong circle after 1 s of a folded needle, 25
# frames 20-90 deg off, wrong normals 6.1 % of all poses -> 1.2 %; offline seeds 3 / 7 unchanged, seed 11 0 -> 2.1 %)
MAX_FIT_RMS_PX = 2.5  # ours: the centre line must lie on the pose's projected circle (RMS, px)
EDGE_RMS_PX = 1.0  # ours: ... or, for a pose refined on the wire's edges, the edges on its outline (RMS, px)
LATERAL = 10.0  # ours: a cut arc's prior holds the centre across the line of sight this much more loosely
MIN_AXIS_RATIO = 0.15  # ours: a thinner ellipse (the plane nearly edge-on) is not posed (see UNMEASURED)
UNMEASURED = ("edge-on", "arc too long")  # ours: arcs whose centre line is not the wire's axis: posed from the
# track on the wire's edges (``edge_on``) or not at all
BORDER_RMS_PX, BORDER_RATIO = 0.45, 0.6  # ours, a border-cut arc on its edges: the better circle's edge RMS,
# and how much better than the other's it must be (seed 3's first frames: right 0.18-0.39 px, wrong 0.70-0.99)
BORDER_ALONE_PX = 0.35  # ... when the other circle's edges are not found (synthetic: a 4 mm / 22 deg misfit at 0.21)
BORDER_COST = 20.0  # ... the image cost the worse one is charged (the hypotheses' evidence)
MIRROR = math.radians(20.0)  # ... a border arc's reading this far from the chosen one in normal is the other branch
CONFIRM_FRAMES, CONFIRM_MM, CONFIRM_DEG = 3, 3.0, 10.0  # ... with no track: frames that must agree, and how well
CONFIRM_GAP = 3.5  # ... at most this many frame intervals apart (undecided frames between them)
CONFIRM_LEAD = 2  # ... and that chain's decided poses must outnumber any other recent chain's by this many (as many
# as a chain needs: a rival's misfit is outweighed by the two decided poses a confirmation asks for)
CONFIRM_SPEED, CONFIRM_TURN = MOTION_SPEED_M, math.degrees(MOTION_SPEED_RAD)  # ... and over such a gap the centre
# may have moved this much more a second (m/s, 0.0598) and the normal turned this much more (deg/s, 22.0): needle-sim's
# free motion in the camera frame, the script's and the endoscope's (``continuity.MOTION_SPEED_*``, the prediction's
# bounds).  CONFIRM_MM / CONFIRM_DEG are one frame's allowance (the readings' spread and one frame's motion)
EDGE_BELOW_PX, EDGE_SHORT, EDGE_LEARN, EDGE_EVERY = 80.0, math.radians(10.0), 5, 8  # ours: when a whole
# arc is refined on its edges (see NeedleTracker._whole_on_edges)
EDGE_ROUNDS_WHOLE = 1  # ours: a whole arc's edges measured once, within 2 px of its closed form (edges.edge_pose:
# 2 x 2^(rounds - 1) px, halved each round; 2 rounds, 4 then 2 px: the same poses)
EDGE_ROUNDS_CUT = 3  # ... a cut arc's three times (8, 4, 2 px; 2 rounds: seed 3's suturing 0.28 -> 0.32 mm)
BAND_NEAR_S = 0.1  # ours: an edge-on band's pose this recent is one more start for the next (s)
SOURCES = ("measured", "predicted", "edge fit", "band", "edge-on partial")  # FrameResult.source
REFUSED_BAND_RATIO = 2 * MIN_AXIS_RATIO  # ours: a refused whole arc is tried as a band only below this axis
# ratio (the plane within ~17 deg of edge-on; b >= MIN_AXIS_RATIO a is never "edge-on" by ``_cut``, and an ordinary
# ellipse's refused band search cost ~65 ms), and its band pose kept only within ``band_pose.TILT_BOUND`` of the
# band plane (the tilt its covariance's floor allows for)
THIN_RATIO = REFUSED_BAND_RATIO  # ours: a whole arc whose ellipse is thinner (b / a) is posed on its
# edges (``_thin_on_edges``; needle-sim, 13 seeds: 102 such arcs, their closed forms 0.05-29 mm off; the edges decided
# 70, all for the right circle)
THIN_MOVE = 0.03  # ... its circle replaced by the edge fit only when that moved it by more than this share of its
# depth: the learned width's own uncertainty (3 %, as ``edge_on``'s), which a right closed form's fit may move it by
# (needle-sim: the right ones, 0.05-0.5 mm off, moved 0.2-0.8 %; the others 2-54 %)
BAND_TRACK_D2 = CHI2_5_3SIGMA  # ours, a band pose with a track: dropped when it lies farther from the track's
# prediction than 3 sigma (5 dof) of both stated covariances added (``band_pose.track_distance``: the prediction's
# grows with its age as the needle's motion allows, 99.3 % of needle-sim's 13 seeds' predictions within its 3 sigma;
# the band pose's is the spread of the circles explaining the band as well).  It replaces the drift table of
# predictions' errors by age (session 14, 13 seeds' 99th percentiles), which ignored what the band pose states of
# itself: a band pose 2-3 mm from the truth whose track had coasted 2 s (73-80 mm off) was dropped up to 0.5 s
# (needle-sim seed 19's free 226-231), a fresh prediction's 7 mm bound vetoed bands stated at 5-7 mm
BAND_SIGMA = 1.0  # ours, a band pose no edge fit replaced: reported only when its centre's largest stated 1-sigma
# is within this share of the needle's radius, and within ``GATE`` of the last band pose (both covariances added)
# when there is one within ``BAND_NEAR_S``
EDGE_ON_PARTIAL = ""  # ours, an edge-on band the edge fit could not pose with a track: "" the band's own pose (as
# before), "fuse" the band's bounds fused by the track as a partial measurement (``_partial_result``), "report" the
# same reported but not fed.  Off: on needle-sim (session 14, at 7649ec9) such poses broke their own 3-sigma
# statement (seeds 11 / 23 / 31: 23-100 % of them beyond it, from tracks that whole arcs 4-15 mm or an edge fit
# 11 deg off had fed), "fuse" lost held-out seed 31's free motion (79.9 -> 71.2 %) and "report" raised seed 3's
# wrong normals 0.4 -> 3.0 % (the needle_ar MEASUREMENTS.md, "Session 14, edge-on")
PARTIAL_SIGMA = 1.0  # ours, an edge-on pose from the band's bounds: reported (and fused) only when its centre's largest
# stated 1-sigma is within this share of the needle's radius (as a band pose with no track, ``BAND_SIGMA``)
PARTIAL_NORMAL_DEG = 20.0 / 3  # ... and its normal's within a third of a wrong normal's error (20 deg)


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
    note: str = ""  # ours: why no pose, or why the pose leans on the track (cut / edge-on / gate / fit / ...)
    predicted: bool = False  # ours: the pose leans on the track's prediction (a cut arc refined with it as prior)
    edge_on: bool = False  # ours: the plane is nearly edge-on (the degenerate state): posed by ``edge_on`` or not
    covariance: np.ndarray | None = None  # ours, an edge-on pose's 5x5 covariance (``edge_on.EdgeOnFit``)
    source: str = ""  # where the pose came from (``SOURCES``; "" without one): "measured" (the image's circle),
    # "predicted" (leans on the track's prediction), "edge fit" (``edge_on``'s MAP fit), "band" (``band_pose``:
    # the band's silhouette alone, image only, cm-level at worst: never a measurement, never fed to the tracks)

    @property
    def valid(self) -> bool:
        return self.state in (INIT, TRACKED) and self.pose is not None


class NeedleTracker:
    """Tracks the needle in successive frames of one camera with one method."""

    def __init__(self, method: str, lens: Lens, size: tuple[int, int], needle: dis.NeedleGeometry,
                 thresholds: Thresholds, *, search_px: int = 200, margin_px: float = 50.0, max_change: float = 0.3,
                 lambda_ratio: float = 10.0, reinit_after: int = 10,
                 depth_range: tuple[float, float] = (0.015, 0.12), fps: float = 30.0,
                 ring_hue: tuple[float, float] | None = (200.0, 260.0)) -> None:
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
        self._last: CirclePose | None = None  # the last valid pose
        self.hypotheses = TwoHypotheses()  # ours: both readings of the ambiguity, tracked
        self.wire_width = WireWidth(needle.wire / 2)  # ours: the wire's tube radius as its edges show it
        self.cut_width = _cut_width(needle)  # ... and the one a cut arc leaning on the track is fitted with
        self.fps = fps
        self.ring_hue = ring_hue  # ours: the HSI hue range (deg) of a coloured ring on the needle
        self.image: np.ndarray | None = None  # the frame being processed (the ring is looked for in it)
        self._frames = 0
        self._rejects = 0
        self._scratch = Scratch()  # the colour test's planes, reused
        self._confirm: list[list[tuple[float, CirclePose, bool]]] = []  # ours: chains of border-cut poses agreeing
        # so far (no track, or a stale one), each pose with its stamp and whether the image decided it
        self._read: tuple[float, tuple[CirclePose, ...]] | None = None  # ours: the last border arc read from the
        # image alone (``arc_fit.readings``): its stamp and fitting readings' poses (the next frame's starts)
        self._edge_rms: float | None = None  # ours: this frame's edge-fit RMS (px) when the pose is edge-refined
        self._edge_on = False  # ours: this frame's plane is nearly edge-on (UNMEASURED: posed by ``edge_on`` or not)
        self._green: EdgeImage | None = None  # ours: this frame's edge image (``_edge_image``)
        self._wholes = 0  # ours: whole arcs seen (every EDGE_EVERY-th is refined on its edges anyway)
        self._band: tuple[float, BandPose] | None = None  # ours: the last edge-on band's image-only pose and stamp
        self._ends_fed = False  # ours: the last pose fed to the tracks was a cut arc's posed from its ends
        self._cut_fed = False  # ours: ... a cut arc's posed with no track, not from its ends (``_provisional``)
        self._held_at: float | None = None  # ours: the stamp of the last cut arc posed from the track (``_misfit_short``)
        self._chain: _CutChain | None = None  # ours: the last cut arc posed leaning on a held pose (``_chained``)

    def reset(self) -> None:
        """Forget the track (a new sequence)."""
        self.window.restart()
        self.history.clear()
        self.hypotheses.reset()
        self._last = None
        self._rejects = 0
        self._confirm = []
        self._read = None
        self._wholes = 0
        self._band = None
        self._ends_fed = False
        self._cut_fed = False
        self._held_at = None
        self._chain = None
        self.wire_width = WireWidth(self.needle.wire / 2)  # learned again: another sequence's depth and blur
        self.cut_width = _cut_width(self.needle)

    def process(self, image: np.ndarray, *, window: tuple[int, int, int, int] | None = None,
                update: bool = True, stamp: float | None = None) -> FrameResult:
        """Track in one BGR frame taken at ``stamp`` (s; default: the frame count at ``fps``).  ``window``
        overrides the search window (full-frame timing runs pass the whole image and ``update=False`` so the
        track is not changed)."""
        t0 = time.perf_counter()
        self._edge_on = False  # set by ours when the plane is nearly edge-on (UNMEASURED)
        self._green = None
        if stamp is None:
            stamp = self._frames / self.fps
        if update:
            self._frames += 1
        win = self.window.window() if window is None else window
        seg = segment(image, self.thresholds, win, scratch=self._scratch)
        t1 = time.perf_counter()
        steps = {"segment": (t1 - t0) * 1e3}
        if seg.found and update and not self.window.initialised and window is None and self.method == "paper":
            # found in the start-up area: the whole needle is the components passing through it
            seg = segment(image, self.thresholds, touching=win, scratch=self._scratch)
            win = (0, 0, *self.window.size)
        if not seg.found or len(seg.pixels) < 10:
            if update:
                self._miss(stamp)
            state = self.window.not_found() if update else LOST
            return self._result(state, None, None, None, None, seg, win, t0, steps, "no green")
        if self.method == "ours":
            self.image = image
            return self._ours(seg, win, t0, t1, steps, update, stamp)
        try:
            und = self.lens.undistort(seg.pixels)
            fit = fit_paper(und)
            t2 = time.perf_counter()
            poses = circle_poses(fit.ellipse, self.lens.K, self.needle.radius)
        except ValueError:
            state = DISCARDED if self.window.initialised else INIT
            return self._result(state, None, None, None, None, seg, win, t0, steps)
        steps["ellipse"] = (t2 - t1) * 1e3
        choice = dis.choose_paper(fit, poses, self.lens.K, self.needle, self.history, lambda_ratio=self.lambda_ratio)
        t3 = time.perf_counter()
        steps["pose"] = (t3 - t2) * 1e3
        if not update:
            return self._result(TRACKED, choice.pose, poses, choice, fit, seg, win, t0, steps)
        e = fit.ellipse
        centre_px = self.lens.distort_px(e.center[None])[0]
        box = seg.box
        state = self.window.check(np.array([e.cx, e.cy, e.a, e.b]), centre_px, box)
        if state in (INIT, TRACKED):
            self.history = (self.history + [choice.pose.normal])[-3:]
        return self._result(state, choice.pose, poses, choice, fit, seg, win, t0, steps)

    def _ours(self, seg: Segmentation, win, t0: float, t1: float, steps: dict, update: bool,
              stamp: float) -> FrameResult:
        """Ours: the centre-line ellipse; both circles followed as two hypotheses (``TwoHypotheses``), the
        needle being the one whose candidates explained the images better; a cut arc refined with the
        prediction as prior, a short one posed from the prediction refined on its points; validated against
        the prediction (not by the ellipse's 30 % rule)."""
        hyp = self.hypotheses
        pred = hyp.predict(stamp)
        self._edge_rms = None  # set when the pose is refined on the wire's edges
        self._stated = None  # ours: (pose, covariance) of a cut arc posed from its ends (``_from_ends``)
        try:
            fit = fit_centre_line(self.lens, seg.pixels)
            t2 = time.perf_counter()
            poses = circle_poses(fit.ellipse, self.lens.K, self.needle.radius)
        except ValueError:
            fit, poses, t2 = None, None, time.perf_counter()
        steps["ellipse"] = (t2 - t1) * 1e3
        cut = self._cut(fit, seg)
        self._edge_on = cut in UNMEASURED
        edge_costs, border_rms, note, by_track = None, None, cut, False
        stale = pred is not None and pred.age_s > STALE_S  # nothing posed for a while: the track no longer vouches
        if not cut and self._misfit_short(seg, poses, stamp):
            cut = note = "cut arc"
        # an arc the border cuts, or any cut arc before there is a track: measured on its edges when they decide
        # (a cut arc with a track leans on it: the tissue hides the wire's ends)
        # (also a border-cut arc long enough for the closed form: seed 3's frame 48, 166 deg, was 8 mm off)
        border = cut == "cut by the border" or (not cut and fit is not None and self._touches_border(seg))
        ends, found, read_start = False, None, False
        provisional = self._provisional(pred, stale)
        if poses is not None and fit.span_rad >= MIN_SHORT_SPAN and cut == "cut arc" and not stale and \
                (pred is None or self._ends_fed or provisional):
            # a cut arc whose seen ends are the needle's tail and tip: measured from them (``_from_ends``; with no
            # track, or a provisional one, once confirmed; with one only while it is fed from the ends), else as before
            ends, found = self._from_ends(fit, seg, poses, stamp, update,
                                          confirm=(pred is None or provisional) and update,
                                          pred=None if provisional else pred)
        if poses is not None and fit.span_rad >= MIN_SHORT_SPAN and \
                (ends or border or (cut == "cut arc" and pred is None)):
            # a prediction older than ``STALE_S`` does not vouch for a re-entering arc: confirmed as with no track
            if not ends:
                # (a cut arc with no track is read as a border arc is, its readings confirmed over frames by the
                # chains; the track it starts is provisional)
                found = self._border_poses(fit, seg, poses, stamp, confirm=(pred is None or stale) and update,
                                           pred=None if stale else pred, read=border or cut == "cut arc",
                                           update=update)
            if found is not None:  # measured on the wire's edges: the width fixes what the short arc leaves open
                poses, edge_costs, border_rms, by_track = found
                read_start = cut == "cut arc" and not ends and pred is None
                cut, note = "", f"{cut or 'cut by the border'}, " + ("from its ends" if ends else "on its edges") + \
                    (", branch from the track" if by_track else "")
            elif (pred is None or stale) and self._confirm:
                note = f"{cut or 'cut by the border'}, confirming"
        if cut in UNMEASURED and pred is None:  # a nearly edge-on needle and no track: the band's own pose
            return self._band_result(seg, poses, fit, win, t0, t2, steps, update, stamp, cut, None)
        if fit is None or (poses is None and pred is None) or (cut and (pred is None or (border and stale))) or \
                fit.span_rad < MIN_SHORT_SPAN:
            # too little of the arc for a well-conditioned ellipse and no track to lean on (a stale one does not
            # pose an arc cut by the border: the needle re-entering the view is not where it left it, 8-54 mm off
            # after 0.7-1.4 s; an arc the tissue cuts it still poses: suturing's needle stays where it was held, and
            # the same rule for every cut arc cost needle-sim seed 3's suturing 40 points in session 13): no pose
            note = "no ellipse" if fit is None else "arc < 35 deg" if fit.span_rad < MIN_SHORT_SPAN else \
                note if note.endswith("confirming") else f"{cut or 'no circle'}, " + \
                ("no track" if pred is None else "stale track")
            return self._reject(stamp, update, poses, None, fit, seg, win, t0, steps, note)
        assignment, image, thin, anew = None, None, None, False
        if poses is not None and not cut:
            if edge_costs is not None:  # the branch a track picked is no evidence of the image's: no image costs
                image = np.zeros(2) if by_track else edge_costs
            else:
                thin = self._thin_on_edges(fit, seg, poses)  # a thin ellipse: both circles on the wire's edges
                if thin is not None:
                    poses, thin_rms, moved, decided = thin
                extra = self._extra_points(fit, seg)
                image = dis.image_costs(fit, poses, self.lens.K, self.needle, self.lens.project, extra=extra)
                if thin is not None and decided is not None:  # the edges' verdict, as a border arc's
                    image[1 - decided] += BORDER_COST
            assignment = hyp.assign(poses, stamp, cap=GATE)  # beyond the gate a candidate is no track's reading
            anew = provisional and ends  # confirmed from its ends: a provisional track vouches for nothing
            if assignment is not None and pred is not None and (pred.age_s > STALE_S or anew):
                assignment = None  # the tracks are too old to decide the ambiguity: start again from the image
            if assignment is None:
                j, reason, evidence = int(np.argmin(image)), "image", image
            else:
                ev = hyp.memory * hyp.prior_evidence(poses, stamp, GATE) + image[list(assignment)]
                active = [k for k in (0, 1) if hyp.tracks[k].active]
                h = min(active, key=lambda k: ev[k])
                pred = hyp.tracks[h].predict(stamp)
                j, reason = assignment[h], "continuity"
                evidence = ev if assignment == (0, 1) else ev[::-1]
            decided_j = 0 if edge_costs is not None and not by_track else \
                decided if thin is not None and decided is not None else None
            if decided_j is not None and j != decided_j and update and not self._agree(poses[0], poses[1]):
                # a border arc (or a thin arc, ``_thin_on_edges``) the image decided whose other circle (not the same
                # one: both may refine to it) the continuity takes: the two disagree, and neither is a measurement to
                # report (needle-sim seed 13: such poses 2-3 mm / 28-37 deg off, fed to the track); after
                # ``REINIT_AFTER`` such frames the decided circle restarts the tracks (not a branch a track picked:
                # the image did not decide it)
                if self._rejects < REINIT_AFTER:
                    return self._reject(stamp, update, poses, None, fit, seg, win, t0, steps,
                                        f"{note or 'thin arc'}, the track takes the other circle")
                j, reason = decided_j, "image"
            choice = dis.Choice(poses[j], j, reason, costs=(float(evidence[0]), float(evidence[1])))
            if edge_costs is not None:  # judged by the chosen circle's own edge fit (none: by its centre line)
                rms_j = border_rms[j]
                self._edge_rms = rms_j if math.isfinite(rms_j) else None
            if thin is not None and (moved[j] or not math.isfinite(thin_rms[j])):
                # judged by its edge fit (none found: its edges are on neither circle, the closed form untested)
                self._whole_on_edges(fit, count=update)  # (counted, not refined again with the width free)
                self._edge_rms = float(thin_rms[j])
                pose = choice.pose
            elif edge_costs is None and self._whole_on_edges(fit, count=update):
                # a whole arc: its closed form refined on the wire's two edges, width free
                pose = self._on_edges(choice.pose, fit, seg, learn=update)
                poses = tuple(pose if k == j else p for k, p in enumerate(poses))
            else:
                pose = choice.pose
        else:
            # a cut arc: the closed form is ill-conditioned (10-30 deg off at 100-150 deg of arc); start from
            # its candidate nearest the prediction (or the prediction itself) and refine on the points with the
            # prediction as prior
            if cut in UNMEASURED:
                # the centre line is not the wire's axis (a nearly edge-on needle's band wraps round on itself:
                # refined on it the poses were 15-22 mm off): the prediction refined on the wire's edges instead,
                # a MAP fit whose weak directions the prior holds (``edge_on``)
                if self._band is not None and 0 < stamp - self._band[0] <= BAND_NEAR_S and \
                        pred.age_s > stamp - self._band[0] + 1.5 / self.fps:
                    # the track's last pose is older than the last band pose by two frames or more: its prediction
                    # only drifts (in a stretch of band poses the edge fits from it failed, ~14 ms each, two tries);
                    # the edge fit is tried from the band pose instead (``_band_result``)
                    return self._band_result(seg, poses, fit, win, t0, t2, steps, update, stamp, cut, pred)
                eo = edge_on_pose(self._edge_image(seg), seg.pixels, seg.box, self.lens, self.needle, pred,
                                  self.wire_width.value)
                # coasting: the held pose too (a coasting track's constant velocity ran away: 5 mm a frame; added
                # for needle-sim seed 11's run, checked on seeds 3 / 7 only, not on other footage)
                if eo is None and pred.age_s > 1.5 / self.fps:
                    pred = hyp.predict(stamp, moving=False)
                    eo = edge_on_pose(self._edge_image(seg), seg.pixels, seg.box, self.lens, self.needle, pred,
                                      self.wire_width.value)
                if eo is None:  # the edges did not fix it from the track: the band's bounds on the track's pose
                    # (``EDGE_ON_PARTIAL``), else the band's own image-only pose
                    part = self._partial_result(seg, poses, fit, win, t0, t2, steps, update, stamp, cut, pred) \
                        if EDGE_ON_PARTIAL else None
                    return part if part is not None else \
                        self._band_result(seg, poses, fit, win, t0, t2, steps, update, stamp, cut, pred)
                return self._edge_on_result(eo, pred, poses, fit, seg, win, t0, t2, steps, update, stamp, cut)
            pred = hyp.predict(stamp, moving=False)
            start = dataclasses.replace(pred.pose, radius=self.needle.radius)
            if poses is not None:  # where the image puts it, at the predicted depth and tilt
                c = poses[0].center * (pred.pose.center[2] / poses[0].center[2])
                start = dataclasses.replace(start, center=c)
            pose = self._cut_on_edges(start, fit, seg, pred, self._chained(pred, stamp) if cut == "cut arc" else None)
            choice = dis.Choice(pose, -1, "prediction" if pose is not start else "prediction, not refined")
        choice = dataclasses.replace(choice, pose=pose)
        t3 = time.perf_counter()
        steps["pose"] = (t3 - t2) * 1e3
        if not update:
            return self._result(TRACKED, pose, poses, choice, fit, seg, win, t0, steps)
        # a pose refined on the wire's edges is judged by them (the centre line lies off a cut arc's axis: seed 3's
        # frame 48, edge pose 3.4 mm off at 0.18 px on the edges, 6.1 px off the centre line)
        fits = self._edge_rms <= EDGE_RMS_PX if self._edge_rms is not None else \
            fit_rms(pose, fit.points, self.lens.K) < MAX_FIT_RMS_PX
        if not fits and self._edge_rms is None and edge_costs is None and image is not None:
            # a whole arc whose centre line lies off its closed form's circle (a thin ellipse: the band's ends fold
            # the centre line off the wire's axis; needle-sim seed 23: 16 of 20 such arcs 0.0-1.5 mm off on their
            # edges at 0.17-0.27 px RMS): refined on its edges, width free, and judged by them
            pose = self._on_edges(pose, fit, seg, learn=False)
            if self._edge_rms is not None:
                fits = self._edge_rms <= EDGE_RMS_PX
                poses = tuple(pose if k == choice.index else p for k, p in enumerate(poses))
                choice = dataclasses.replace(choice, pose=pose)
        if fits and border and edge_costs is None and image is not None and (pred is None or stale) and \
                self._edge_rms is None:
            # a border arc its edge fits did not decide, posed as a whole arc with no track to gate it and not on its
            # edges (not refined, or they were not found): its circle must lie on the wire's edges (``BORDER_RMS_PX``,
            # width fixed, as a border arc's closed forms are tried), not only on the centre line the border cuts, and
            # is reported as fitted there.  Without the centre-line rise test: the border bends the centre line off
            # the wire's axis (needle-sim seed 53's free 94: with it no edge fit found the wire and the closed form,
            # 21 mm / 14 deg off, started the track, which refused the right poses after it; without it 0.68 mm /
            # 3.0 deg at 0.28 px; seed 59's 216: 0.40 mm / 6.1 deg -> 0.25 mm / 0.6 deg at 0.27 px); nor on the
            # centre line away from the border (tried: it refused right border poses, 0.3-0.8 mm, and no wrong one)
            ef = edge_pose(self._edge_image(seg), fit, pose, self.lens, self.needle, rho=self.wire_width.value,
                           max_rise_px=math.inf)
            fits = ef is not None and ef.rms_px <= BORDER_RMS_PX
            if fits:
                pose, self._edge_rms = ef.pose, float(ef.rms_px)
                poses = tuple(pose if k == choice.index else p for k, p in enumerate(poses))
                choice = dataclasses.replace(choice, pose=pose)
        in_range = self.depth_range[0] <= pose.center[2] <= self.depth_range[1]  # of the pose reported (after the
        # edge fits above, which may move it)
        ws = dis.width_scale(fit, pose, self.lens.K, self.needle, self.lens.project)
        wide = not math.isnan(ws) and not WIDTH_SCALE[0] <= ws <= WIDTH_SCALE[1]  # nan: too few bins to judge
        restart = (self._rejects >= REINIT_AFTER or anew) and image is not None
        # a cut arc's pose is the held prediction refined on the image: it may move across the line of sight
        # ... and a pose that leans on the prediction must stay within 3 sigma of it: farther, the refinement slid
        # along the short arc's family of circles (free motion: such poses were 5-19 mm / 12-47 deg off at gate
        # costs 10-25; suturing's predicted poses all below 8)
        # a border arc the image decided (on its edges, confirmed over ``CONFIRM_FRAMES``) is not gated by a stale
        # prediction: the needle re-entering after ``STALE_S`` out of view is where it is seen, not where it left
        near = pred is None or restart or (stale and edge_costs is not None) or \
            self._near(pose, pred, stamp, fit, image is not None, poses)
        if not (in_range and fits and near and not wide):
            note = "outside the working range" if not in_range else "off the circle" if not fits else \
                "wire width off" if wide else "gate"
            if update and poses is not None and pred is not None and not stale and not restart and in_range and \
                    not provisional:
                # a fresh track's refusal: the arc's own circles on the wire's edges may still be the needle (not a
                # provisional track's: it vouches for nothing, as in ``_from_ends``)
                refit = self._refit_refused(fit, seg, poses, pred, stamp) or \
                    self._refit_from_track(fit, seg, pred, stamp)
                if refit is not None:
                    return self._refit_result(refit, poses, fit, seg, win, t0, steps, stamp, note)
            if image is not None and update and fit.ellipse.b < REFUSED_BAND_RATIO * fit.ellipse.a:
                # a whole arc refused whose ellipse is thin: if its image is an edge-on band, the band's pose
                return self._band_result(seg, poses, fit, win, t0, t2, steps, update, stamp, "", pred,
                                         refused=note, refused_choice=choice)
            return self._reject(stamp, update, poses, choice, fit, seg, win, t0, steps, note)
        self._rejects = 0
        if image is None:
            hyp.hold(pose, stamp)
            self._chain = _CutChain(pred.track, tuple(pred.pose.center.tolist()), tuple(pose.normal.tolist()), stamp) \
                if cut == "cut arc" else None
        else:
            hyp.update(poses, image, stamp, assignment, restart=restart, cap=GATE)
            self._ends_fed, self._cut_fed = ends, read_start
        self._held_at = stamp if image is None else None
        state = self._follow(fit, seg)
        if self._cut_fed:  # a provisional track searches the whole frame, as with no track (its other piece, the
            # ends', may lie beyond the window round this one)
            self.window.search_whole_frame()
        self._last = pose
        if not (provisional and image is None):  # (a provisional track's held cut arcs keep the ends' chains)
            self._confirm = []
        return self._result(state, pose, poses, choice, fit, seg, win, t0, steps, note,
                            predicted=image is None or by_track, covariance=self._stated_for(pose))

    def _edge_on_result(self, eo: EdgeOnFit, pred, poses, fit: ArcFit, seg: Segmentation, win, t0: float,
                        t2: float, steps: dict, update: bool, stamp: float, cut: str, feed: bool = True
                        ) -> FrameResult:
        """Ours, a nearly edge-on needle posed by ``edge_on.edge_on_pose``: kept when its centre lies in the
        working range and within ``GATE`` of the prediction; reported as the MAP pose with its posterior
        covariance (``EdgeOnFit.stated_covariance``), ``predicted`` when its depth is the prior's
        (``EdgeOnFit.depth_from_image`` False).  The needle's track is fed the image-only estimate with the
        image-only covariance (``edge_on.image_estimate``: the prior the MAP fit used is the track's own
        prediction, so it is not counted twice) plus ``edge_on.MODEL_FLOOR`` (the edges' systematic error, which
        the stated covariance has too: without it the track fused a ~2 um tightest direction); not when ``feed`` is False (an edge fit started from the band:
        ``_band_result``)."""
        pose = eo.pose
        choice = dis.Choice(pose, -1, "edge-on")
        steps["pose"] = (time.perf_counter() - t2) * 1e3
        note = f"{cut}, on its edges" + ("" if eo.depth_from_image else ", depth from the track")
        if not update:
            return self._result(TRACKED, pose, poses, choice, fit, seg, win, t0, steps, note,
                                predicted=not eo.depth_from_image, covariance=eo.stated_covariance,
                                source="edge fit")
        in_range = self.depth_range[0] <= pose.center[2] <= self.depth_range[1]
        if not (in_range and pred.cost(pose) < GATE):
            note = "outside the working range" if not in_range else "gate"
            return self._reject(stamp, update, poses, choice, fit, seg, win, t0, steps, f"{cut}, {note}")
        if feed:
            self._rejects = 0
            self.hypotheses.measure(eo.image_pose, stamp, eo.image_covariance + np.diag(MODEL_FLOOR ** 2),
                                    eo.stated_covariance)
            self._ends_fed = self._cut_fed = False
        else:  # for the tracks a discarded frame, as a band pose's
            self._unfed(stamp)
        state = self._follow(fit, seg)
        self._last = pose
        self._confirm = []
        return self._result(state, pose, poses, choice, fit, seg, win, t0, steps, note,
                            predicted=not eo.depth_from_image, covariance=eo.stated_covariance, source="edge fit")

    def _partial_result(self, seg: Segmentation, poses, fit: ArcFit, win, t0: float, t2: float, steps: dict,
                        update: bool, stamp: float, cut: str, pred: Prediction) -> FrameResult | None:
        """Ours (``EDGE_ON_PARTIAL``), a nearly edge-on needle the edge fit could not pose, with a track: what the
        band bounds (``band_pose.band_bounds``: the normal near the band plane's, the centre near that plane, its
        depth and place along the band within what the band's span and width allow) fused by the needle's track
        as a partial measurement (``TwoHypotheses.partial``: the filter's own Gaussian truncated to the bounds, its
        weak directions left to the prediction), kept when the result's circle explains the band
        (``band_pose.explains``) and its centre's and normal's 1-sigmas are within ``PARTIAL_SIGMA`` of the
        needle's radius and ``PARTIAL_NORMAL_DEG``.  The frame's pose is the filtered one, leaning on the
        prediction: reported ``predicted``, source "edge-on partial", with the filter's posterior covariance; fed
        to the track with "fuse", not with "report" (then for the tracks a discarded frame).  None (the caller
        falls back on the band's own pose) when the band touches the image border (its span is then not the
        needle's), is not thin, or none of the above holds."""
        if self._touches_border(seg):
            return None
        bb = band_bounds(seg.pixels, self.lens, self.needle, self.wire_width.value)
        if bb is None:
            return None
        if not update:  # a timing run: the cost of the bounds, the track unchanged
            steps["pose"] = (time.perf_counter() - t2) * 1e3
            return self._result(TRACKED, pred.pose, poses, dis.Choice(pred.pose, -1, "edge-on partial"), fit, seg,
                                win, t0, steps, f"{cut}, partial", predicted=True, source="edge-on partial")
        rho, fuse = self.wire_width.value, EDGE_ON_PARTIAL == "fuse"

        def check(circle: CirclePose) -> bool:
            return explains(seg.pixels, seg.box, self.lens, dataclasses.replace(circle, radius=self.needle.radius), rho)

        out = self.hypotheses.partial(bb.bounds, stamp, max_sigma_m=PARTIAL_SIGMA * self.needle.radius,
                                      max_sigma_rad=math.radians(PARTIAL_NORMAL_DEG), check=check, commit=fuse)
        steps["pose"] = (time.perf_counter() - t2) * 1e3
        if out is None:
            return None
        pose = dataclasses.replace(out[0], radius=self.needle.radius)
        self._edge_on = True
        if fuse:
            self._rejects = 0
            self._ends_fed = self._cut_fed = False
        else:
            self._unfed(stamp)
        state = self._follow(fit, seg)
        self._last = pose
        self._confirm = []
        return self._result(state, pose, poses, dis.Choice(pose, -1, "edge-on partial"), fit, seg, win, t0, steps,
                            f"{cut}, partial", predicted=True, covariance=out[1], source="edge-on partial")

    def _band_result(self, seg: Segmentation, poses, fit: ArcFit, win, t0: float, t2: float, steps: dict,
                     update: bool, stamp: float, cut: str, pred: Prediction | None = None, refused: str = "",
                     refused_choice: dis.Choice | None = None) -> FrameResult:
        """Ours, a nearly edge-on needle the track could not pose (or no track), or a whole arc ``refused``
        (why) whose image is such a band: the band's image-only pose (``band_pose``, from the mask's silhouette,
        the whole frame's where the search window's edge cuts the band (``_whole_band``), the tube beyond the image
        unseen when the border cuts the band; the last band pose kept (reported, or
        replaced by the edge fit from it) within ``BAND_NEAR_S`` one more start; a full search ~70 ms of CPU, a
        followed one ~13 ms).  With a track (``pred``) it is dropped when it lies beyond 3 sigma of the prediction, both
        stated covariances added (``BAND_TRACK_D2``: a coasting prediction's capped sigma is the gate's, not its
        error's); where it agrees with the prediction within ``GATE`` (``band_pose.prediction_cost``, both
        uncertainties added) the edge fit (``edge_on``) is tried again from the band pose fused with the
        prediction, and its pose, when it fits and passes the gate, is the frame's (an edge fit:
        ``_edge_on_result``).  Otherwise, with a track or not, a band pose is kept only when its centre's stated
        1-sigma is within ``BAND_SIGMA`` of the needle's radius and it agrees with the last band pose within
        ``BAND_NEAR_S`` (``band_cost`` within ``GATE``).  A band pose kept is reported as such (``source`` "band",
        edge-on, with its covariance, not ``predicted``); it does not feed the tracks (the frame counts as a
        discarded one for them: they coast and the next whole arc restarts them from the image, as before such
        poses were made)."""
        why = refused or cut
        seg = self._whole_band(seg)
        near = self._band[1] if self._band is not None and 0 < stamp - self._band[0] <= BAND_NEAR_S else None
        # a band the image border cuts is not the whole needle's silhouette: fitted with the tube beyond the image
        # unseen (``band_pose``'s image_size)
        bp = band_pose(seg.pixels, seg.box, self.lens, self.needle, self.wire_width.value, near=near,
                       image_size=self.window.size if self._touches_border(seg) else None)
        if bp is not None and refused and bp.tilt_rad > TILT_BOUND:
            bp = None
        pose = None if bp is None else bp.pose
        if pose is None or not self.depth_range[0] <= pose.center[2] <= self.depth_range[1]:
            steps["pose"] = (time.perf_counter() - t2) * 1e3
            refit = self._band_refit(seg, poses, fit, pred, stamp, update, refused)
            if refit is not None:
                return self._refit_result(refit, poses, fit, seg, win, t0, steps, stamp, f"{cut}, not posed")
            return self._reject(stamp, update, poses, refused_choice, fit, seg, win, t0, steps,
                                refused or f"{cut}, not posed")
        self._edge_on = True
        drop = ""
        if pred is not None and self._off_track(bp, pred):
            drop = "off the track"
        elif pred is not None and prediction_cost(bp, pred) < GATE and \
                (eo := self._edge_fit_from_band(seg, bp, pred)) is not None:
            # reported, not fed: fed, seed 3's track (its last pose 0.3 s older) then chose the wrong circle for the
            # next 6 whole arcs (24-44 deg off; fed nothing, they restart from the image)
            if update:
                self._band = (stamp, bp)  # the track vouched for it: the next band's start
            return self._edge_on_result(eo, pred, poses, fit, seg, win, t0, t2, steps, update, stamp, why, feed=False)
        elif bp.sigma_m > BAND_SIGMA * self.needle.radius:
            drop = "too uncertain"
        elif near is not None and band_cost(bp, near) >= GATE:
            drop = "off the last band"
        steps["pose"] = (time.perf_counter() - t2) * 1e3
        refit = self._band_refit(seg, poses, fit, pred, stamp, update, refused) if drop else None
        if refit is not None:
            return self._refit_result(refit, poses, fit, seg, win, t0, steps, stamp, f"{why}, from the band, {drop}")
        if drop:  # (the dropped pose kept in the choice, for the record)
            return self._reject(stamp, update, poses, dis.Choice(pose, -1, "band, dropped"), fit, seg, win, t0,
                                steps, f"{why}, from the band, {drop}")
        choice = dis.Choice(pose, -1, "band")
        note = f"{why}, from the band"
        # an end at the gripper or the image border: maybe a piece of the needle, stated so (the decisions above
        # keep the band's own covariance: widened, more edge fits from it passed the gate, and broke theirs)
        stated = widened(bp) if covered_end(self.image, seg.pixels, self.lens, self.thresholds.s_min) >= \
            COVERED_SHARE else bp
        if stated is not bp:
            note += ", maybe a piece"
        if not update:
            return self._result(TRACKED, pose, poses, choice, fit, seg, win, t0, steps, note,
                                covariance=stated.covariance, source="band")
        # only a band pose kept starts the next band's search and is the one it must agree with: a dropped one
        # did (session 15), and a search started from it agreed with it by construction (seed 11's free 58-63,
        # 8-9 mm off beyond their stated 3 sigma); after a drop the next band is searched in full
        self._band = (stamp, bp)
        self._unfed(stamp)
        state = self._follow(fit, seg)
        self._last = pose
        return self._result(state, pose, poses, choice, fit, seg, win, t0, steps, note,
                            covariance=stated.covariance, source="band")

    def _refit_refused(self, fit: ArcFit, seg: Segmentation, poses: tuple[CirclePose, CirclePose],
                       pred: Prediction, stamp: float) -> tuple[CirclePose, float] | None:
        """Ours, an arc about to be refused (the gate, off the circle, the wire's width) while the track is fresh (its
        prediction at most ``STALE_S`` old): both closed-form circles refined on the wire's two edges with the learned
        width fixed and without the centre-line rise test (``edges.edge_pose``, 3 rounds, as a border arc's closed
        forms are tried: the width fixes the depth a thin or short ellipse leaves weak, and a border or a fold bends
        the centre line off the wire's axis).  A fit counts when its edges lie within ``BORDER_RMS_PX``, in the working
        range, its wire width within ``WIDTH_SCALE``.  The one nearest the prediction within ``GATE`` (the gate of a
        pose the image measured: the track only picks the branch) is returned with its edge RMS, unless the other
        circle's fit counts too and is not worse by ``BORDER_RATIO`` (the image shows both branches alike: a track on
        the wrong branch would pick its own); else None."""
        fits = [self._refit_counted(fit, seg, p) if self.depth_range[0] <= p.center[2] <= self.depth_range[1] else None
                for p in poses]
        costs = [pred.cost(f.pose) if f is not None else math.inf for f in fits]
        k = int(np.argmin(costs))
        if not costs[k] < GATE:
            return None
        other = fits[1 - k]
        if other is not None and fits[k].rms_px > BORDER_RATIO * other.rms_px:
            return None
        if not self._paired_with_track(fits[k].pose, other, stamp):
            return None
        return fits[k].pose, float(fits[k].rms_px)

    def _paired_with_track(self, pose: CirclePose, other: EdgeFit | None, stamp: float) -> bool:
        """A refit's branch is the pairing's (``TwoHypotheses.assign``, as a border arc's branch a fresh track picks):
        the needle's track must take ``pose``, the other track the other branch (``other``'s fit, else the mirror)."""
        pair = (pose, other.pose if other is not None else self._mirror(pose))
        a = self.hypotheses.assign(pair, stamp, cap=GATE)
        return a is None or a[self.hypotheses.best] == 0

    def _refit_counted(self, fit: ArcFit, seg: Segmentation, start: CirclePose) -> EdgeFit | None:
        """``start`` refined on the wire's edges as a refused arc's refit is (``edges.edge_pose``: the learned width
        fixed, 3 rounds, no centre-line rise test); the fit when it counts (its edges within ``BORDER_RMS_PX``, in the
        working range, its wire width within ``WIDTH_SCALE``), else None."""
        ef = edge_pose(self._edge_image(seg), fit, start, self.lens, self.needle, rho=self.wire_width.value,
                       max_rise_px=math.inf)
        if ef is None or ef.rms_px > BORDER_RMS_PX or \
                not self.depth_range[0] <= ef.pose.center[2] <= self.depth_range[1]:
            return None
        ws = dis.width_scale(fit, ef.pose, self.lens.K, self.needle, self.lens.project)
        return ef if math.isnan(ws) or WIDTH_SCALE[0] <= ws <= WIDTH_SCALE[1] else None

    def _refit_from_track(self, fit: ArcFit, seg: Segmentation, pred: Prediction, stamp: float
                          ) -> tuple[CirclePose, float] | None:
        """Ours, a refused arc whose closed forms gave no refit (``_refit_refused``: no fit of theirs counted, or the
        image or the pairing vetoed the nearest): the same refit started from the fresh track's moving prediction and
        its held pose (the closed forms of a misfit or wrapped ellipse may lie beyond the edge search's reach; the
        track's pose lies near the wire).  The fit nearest the prediction within ``GATE`` is returned with its edge
        RMS unless the fit of its mirror (the other circle of its image) lands on the other branch (beyond
        ``MIRROR``) and fits as well (``BORDER_RATIO``), or the pairing gives it to the other track; else None.
        (A fit started at the prediction all but passes ``GATE`` by construction: the evidence is the image's, the
        edge fit counted by ``_refit_counted`` and the mirror's, and the pairing; the gate only drops fits that ran
        off.)"""
        def counted(start: CirclePose) -> EdgeFit | None:
            return self._refit_counted(fit, seg, dataclasses.replace(start, radius=self.needle.radius))
        held = self.hypotheses.predict(stamp, moving=False)
        fits = [f for f in (counted(pred.pose), counted(held.pose) if held is not None else None) if f is not None]
        fits = [f for f in fits if pred.cost(f.pose) < GATE]
        if not fits:
            return None
        c = min(fits, key=lambda f: pred.cost(f.pose))
        m = counted(self._mirror(c.pose))
        if m is not None and normal_angle(m.pose.normal, c.pose.normal) <= MIRROR:
            m = None  # slid back to the same branch
        if m is not None and c.rms_px > BORDER_RATIO * m.rms_px:
            return None
        if not self._paired_with_track(c.pose, m, stamp):
            return None
        return c.pose, float(c.rms_px)

    def _band_refit(self, seg: Segmentation, poses, fit: ArcFit, pred: Prediction | None, stamp: float, update: bool,
                    refused: str) -> tuple[CirclePose, float] | None:
        """Ours, an edge-on band or an arc too long that neither the track's edge fit nor the band's own pose posed,
        with a fresh track: refit on its edges as a refused arc is (``_refit_refused``, then ``_refit_from_track``; a
        refused whole arc tried them before its band).  The closed forms of such an arc (its ellipse wrapped round the
        band) are 28-42 mm off, yet their width-fixed edge fits reached the wire (needle-sim seeds 7 / 97 / 73:
        0.2-0.9 mm).  Not while the track is provisional (``_provisional``): it vouches for nothing."""
        if refused or not update or fit is None or poses is None or pred is None or pred.age_s > STALE_S or \
                self._cut_fed:
            return None
        return self._refit_refused(fit, seg, poses, pred, stamp) or self._refit_from_track(fit, seg, pred, stamp)

    def _refit_result(self, refit: tuple[CirclePose, float], poses, fit: ArcFit, seg: Segmentation, win, t0: float,
                      steps: dict, stamp: float, why: str) -> FrameResult:
        """Ours, a refused arc's refit (``_refit_refused``) reported as leaning on the track (it picked the branch)
        and fed to nothing: for the tracks and the search window the frame is the refusal it was (``_reject``), so
        what follows is what followed without the refit.  The state ``window.reject()`` returns (DISCARDED, or INIT
        once the window re-initialised after its discards) is not reported: the frame is reported TRACKED, its pose
        being the refit, while the window re-initialises (seed 97's free 288 / 289 / 293 were INIT); harmless for what
        follows, as the next whole arc restarts the tracks from the image (``restart`` skips the refit) as it did
        without it."""
        pose, rms = refit
        self._edge_rms = rms
        self._miss(stamp)
        self._rejects += 1
        self.window.reject()
        return self._result(TRACKED, pose, poses, dis.Choice(pose, -1, "refit"), fit, seg, win, t0, steps,
                            f"{why}, refit on its edges", predicted=True)

    def _whole_band(self, seg: Segmentation) -> Segmentation:
        """The band as the whole frame shows it: when the search window's edge (not the image border) cuts the
        segmented wire, the frame segmented again in full, keeping the components reaching into the wire's box in
        the window (``segment(touching=)``), the edge image built anew for it.  The band search explains a
        silhouette as the whole needle's or as one the image border cuts (``band_pose(image_size=)``); a band the
        window cut was posed as a whole one (a ray-cast band cut to 60 % of its length by the window a whole arc
        12 mm aside left: 21.6 mm off at d2 22, beyond its stated 3 sigma).  The frame has what the window left
        out, so it is read rather than left unseen (a seen rectangle would widen the pose's spread for nothing);
        one full-frame segmentation (a few ms, against a band search's ~70-140) on such frames only; ``seg``
        itself otherwise."""
        if not self._touches_window(seg):
            return seg
        x0, y0, x1, y1 = (int(v) for v in seg.box)
        whole = segment(self.image, self.thresholds, touching=(x0, y0, x1 + 1, y1 + 1), scratch=self._scratch)
        if not whole.found or len(whole.pixels) <= len(seg.pixels):
            return seg
        self._green = None  # (the edge image is built around the wire's box)
        return whole

    def _touches_window(self, seg: Segmentation) -> bool:
        """The wire reaches (within ``BORDER_PX``) an edge of the search window that lies inside the image: the
        window, not the image, cuts it."""
        bx0, by0, bx1, by1 = seg.box
        wx0, wy0, wx1, wy1 = seg.window
        w, h = self.window.size
        return (0 < wx0 and bx0 <= wx0 + BORDER_PX) or (0 < wy0 and by0 <= wy0 + BORDER_PX) or \
            (wx1 < w and bx1 >= wx1 - 1 - BORDER_PX) or (wy1 < h and by1 >= wy1 - 1 - BORDER_PX)

    @staticmethod
    def _off_track(bp: BandPose, pred: Prediction) -> bool:
        """The band pose and the track's prediction disagree beyond their stated uncertainties
        (``BAND_TRACK_D2``): then the track, not the band, is believed."""
        return not track_distance(bp, pred) < BAND_TRACK_D2

    def _edge_fit_from_band(self, seg: Segmentation, bp: BandPose, pred: Prediction) -> EdgeOnFit | None:
        """``edge_on_pose`` started from the band pose fused with the track's prediction (``band_pose.fused``;
        the prior's 1-sigmas the fused covariance's largest), kept when it lies within the working range and
        ``GATE`` of the track's own prediction."""
        pose, C = fused(bp, pred)
        prior = Prediction(pose, largest_sigma(C[:3, :3], 1e-12), largest_sigma(C[3:, 3:], 1e-12), pred.age_s)
        eo = edge_on_pose(self._edge_image(seg), seg.pixels, seg.box, self.lens, self.needle, prior,
                          self.wire_width.value)
        if eo is None or not self.depth_range[0] <= eo.pose.center[2] <= self.depth_range[1] or \
                pred.cost(eo.pose) >= GATE:
            return None
        return eo

    def _border_poses(self, fit: ArcFit, seg: Segmentation, poses: tuple[CirclePose, CirclePose], stamp: float,
                      *, confirm: bool, pred: Prediction | None = None, read: bool = True, update: bool = True
                      ) -> tuple[tuple[CirclePose, CirclePose], np.ndarray, tuple, bool] | None:
        """Ours, an arc the image border cuts: both closed-form circles refined on the wire's two edges with
        its width fixed (``edges.edge_pose``: the width fixes the depth the short arc's ellipse leaves open;
        the closed forms of these arcs were 5-130 mm off); when that does not decide and ``read``, the arc's readings
        from the image alone (``arc_fit.readings``: known radius and wire width, no ellipse, no prediction; also an
        arc the tissue cuts with no track, suturing's start, whose track is then provisional: ``_provisional``).
        Decided:
        the better circle's edges fit within ``BORDER_RMS_PX`` and clearly better than the other's
        (``BORDER_RATIO``), or both refined to the same circle, or (the other not found; with a track, its
        mirror's fit on the other branch neither) within ``BORDER_ALONE_PX``.  Returns the pair, the chosen first,
        image costs favouring it, both circles' edge RMS (px; inf: not found) and whether the track picked the
        branch; None when nothing decides.

        Undecided readings that fit (within ``BORDER_RMS_PX``) leave a branch to pick: the track picks it, the
        reading nearest a fresh prediction ``pred`` (within ``GATE``), or, while confirming, the first one joining
        a recent confirmation chain (``_joins``); such a pose is the image's up to the branch, and reported as leaning on
        the track.  ``confirm`` (no track, or a stale one): only after ``CONFIRM_FRAMES`` frames agree in a chain
        (``_confirmed``: each within ``CONFIRM_MM`` / ``CONFIRM_DEG`` of the chain's last pose and ``CONFIRM_GAP``
        frame intervals; undecided frames between them are skipped), at least two of them decided by the image,
        so that one misfit starts no track.  An arc whose wire the profile does not measure (``arc_fit.wire_profile``
        None) with no readings of the last frame to start from is undecided at once: no edge fit is tried."""
        green = self._edge_image(seg)
        # while a border stretch continues (the last frame's arc read from the image alone) its readings start
        # this frame's fits (``arc_fit``'s bound); with a track the closed forms (5-130 mm off on such arcs) are
        # then not refined (while confirming they are: their fits decide a re-entering arc where readings tie)
        previous = self._read[1] if read and self._read is not None and \
            0 < stamp - self._read[0] <= 1.5 / self.fps else ()
        mask_width = median(fit.widths) if len(fit.widths) else math.nan  # the mask's wire width (px; nan: none)
        profile = None
        if read and not previous:
            # the wire measured across its centre line first (``arc_fit.wire_profile``, ~0.6 ms): where its two
            # edges are not found at 8 points the arc is undecided without an edge fit (on 79 such frames of 13
            # needle-sim seeds' free motion the closed forms' fits, 1.3-3.4 ms each, decided none: the same
            # results; the readings need the profile)
            profile = arc_fit.wire_profile(green, self.lens, fit, mask_width)
            if profile is None:
                if update:
                    self._read = (stamp, ())
                return None
        # a closed form outside the working range is not refined (needle-speed-3: on such stubs, 160-173 mm deep, the
        # edge fits failed or did not decide; 0 of 6,253 frames of 13 needle-sim seeds changed)
        fits = [None, None] if previous and not confirm else \
            [edge_pose(green, fit, p, self.lens, self.needle, rho=self.wire_width.value)
             if self.depth_range[0] <= p.center[2] <= self.depth_range[1] else None for p in poses]
        rms = np.array([math.inf if f is None else f.rms_px for f in fits])
        j = int(np.argmin(rms))
        if fits[1 - j] is None and rms[j] <= BORDER_ALONE_PX and not confirm:
            # with a track, the other closed form's edges not found: it may have started too far off to converge
            # (these closed forms are 5-130 mm off), which does not rule its circle out, and a decided circle the
            # track does not take restarts it after ``REINIT_AFTER`` frames: the fitted circle's mirror is fitted
            # as a lone reading's is (needle-sim seed 29's 52-54: a lone fit 64 deg off at 0.20-0.34 px was
            # decided, the other closed form 9 mm / 7 deg off had not converged, and the wrong circle restarted the
            # track); a mirror fit that slid back within ``MIRROR`` of it is the same branch.  While confirming the
            # chain guards against a lone misfit (seed 47's first frames: a right lone fit's mirror fit 19 deg off
            # at 0.39 px against 0.28 would have held the chain up five frames)
            m = edge_pose(green, fit, self._mirror(fits[j].pose), self.lens, self.needle, rho=self.wire_width.value)
            if m is not None and normal_angle(m.pose.normal, fits[j].pose.normal) > MIRROR:
                fits[1 - j], rms[1 - j] = m, m.rms_px
                j = int(np.argmin(rms))
        if fits[1 - j] is None:  # the other circle's edges were not found: only a tight fit decides alone
            decided = rms[j] <= BORDER_ALONE_PX
        else:  # clearly better than the other, or both refined to the same circle (the ambiguity gone)
            same = np.linalg.norm(fits[0].pose.center - fits[1].pose.center) <= CONFIRM_MM / 2e3 and \
                math.degrees(normal_angle(fits[0].pose.normal, fits[1].pose.normal)) <= CONFIRM_DEG / 2
            decided = rms[j] <= BORDER_RMS_PX and (rms[j] <= BORDER_RATIO * rms[1 - j] or same)
        by_track = False
        if decided:
            best = fits[j].pose
            other = fits[1 - j].pose if fits[1 - j] is not None else poses[1 - j]
            pair_rms = (float(rms[j]), float(rms[1 - j]))
        elif not read:
            return None
        else:  # the closed forms' edge fits did not decide: the arc's readings from the image alone (``arc_fit``)
            rd = arc_fit.readings(green, fit, self.lens, self.needle, self.wire_width.value,
                                  mask_width, previous=previous, decides=self._read_decided, profile=profile)
            if update:  # (a timing pass, ``update`` False, leaves the next frame's starts as they were)
                self._read = (stamp, tuple(r.pose for r in rd if r.rms_px <= BORDER_RMS_PX)[:2])
            alone = len(rd) == 1 and rd[0].rms_px <= BORDER_ALONE_PX
            if alone:  # one reading: the other starts did not converge, which does not rule its mirror out (a
                # 4 mm / 22 deg misfit fitted at 0.21 px): the mirror's own edge fit must be worse by BORDER_RATIO
                m = edge_pose(green, fit, self._mirror(rd[0].pose), self.lens, self.needle, rho=self.wire_width.value)
                # both on one circle: no ambiguity; or, while confirming, the mirror's edges not found at all, as a
                # closed form whose other circle's edges are not found (a chain still asks for three agreeing frames;
                # needle-sim seed 7's re-entry 203-208: three such readings 0.4-0.5 mm off had started no
                # chain; with a fresh track it stays undecided: 1 of 50 such readings was wrong, session 15)
                alone = arc_fit.same(m.pose, rd[0].pose) if m is not None else confirm
                if m is not None and not alone:
                    rd = sorted(rd + [arc_fit.ArcReading(m.pose, float(m.rms_px), math.nan)], key=lambda r: r.rms_px)
            decided = alone or (len(rd) >= 2 and self._read_decided(rd))
            if not decided and confirm:  # a confirmation's branch is picked among every circle that fits: the
                # readings and the closed forms' edge fits (needle-sim seed 47's re-entry: no reading, a closed form
                # fitted 0.4 mm / 8 deg off); with a fresh track an undecided arc keeps the old rules (a whole arc
                # touching the border is posed as one: its closed form's fit as a branch turned measured whole arcs
                # of seed 3 into predicted ones)
                rd = sorted(rd + [arc_fit.ArcReading(f.pose, float(f.rms_px), math.nan) for f in fits
                                  if f is not None and not any(arc_fit.same(f.pose, r.pose) for r in rd)],
                            key=lambda r: r.rms_px)
            k = 0 if decided else self._branch([r.pose for r in rd if r.rms_px <= BORDER_RMS_PX], stamp,
                                               None if confirm else pred)
            if k is None:  # an undecided frame between agreeing ones neither confirms nor breaks the agreement
                return None
            by_track = not decided
            best = rd[k].pose
            # the other branch for the second track: the best-fitting reading of another plane (the mirror reading
            # lay 40-90 deg off in needle-sim; a reading a few degrees off is the same branch), else the chosen
            # circle's own mirror (the other circle of its image's conic; the border arc's closed forms, 5-130 mm
            # off, had let a junk second track win later: needle-sim seed 5, 67 mm off)
            mirror = [r for r in rd if normal_angle(r.pose.normal, best.normal) > MIRROR]
            other = mirror[0].pose if mirror else self._mirror(best)
            pair_rms = (rd[k].rms_px, mirror[0].rms_px if mirror else math.inf)
            if by_track and not confirm and pred is not None:
                # the branch a fresh track picks is the pairing's (``TwoHypotheses.assign``, as ``_ours`` pairs the
                # two circles): when it gives the needle's track the other circle, the tracks do not agree on a
                # branch (review 14 M2; ``_branch`` asks the needle's track alone)
                a = self.hypotheses.assign((best, other), stamp, cap=GATE)
                if a is not None and a[self.hypotheses.best] != 0:
                    return None
        pair, costs = (best, other), np.array([0.0, BORDER_COST])
        if not confirm:
            return pair, costs, pair_rms, by_track
        return (pair, costs, pair_rms, by_track) if self._confirmed(stamp, best, not by_track) else None

    def _provisional(self, pred: Prediction | None, stale: bool) -> bool:
        """Ours: the track is provisional, started by a cut arc with no track that was not posed from its ends (its
        closed forms' edge fits, or its readings from the image alone confirmed over frames by the chains as a border
        arc's, ``_border_poses``) and fed nothing since (its cut arcs lean on the held pose).  Such a start is right in
        most frames, but the held pose drifts as the needle turns (needle-sim seed 47's suturing: a start 5.9 deg
        off, 6-23 deg twenty frames on), so the needle's own ends are still asked and confirmed over frames as with no
        track (``_from_ends``; confirmed, they restart the tracks), the held cut arcs keep those chains, and the
        window searches the whole frame as with no track (the ends' second piece lay beyond the window round the
        first: seed 47's 314-323)."""
        return pred is not None and not stale and self._cut_fed

    def _confirmed(self, stamp: float, pose: CirclePose, decided: bool) -> bool:
        """Ours, a border-cut pose with no track (or a stale one) added to the chains of agreeing poses: each chain
        whose last pose is at most ``CONFIRM_GAP`` frame intervals old and agrees with it (``_joins``) grows by it;
        a pose the image ``decided`` that agrees with none starts its own chain and breaks no other (with one
        chain, a misfit between agreeing frames restarted it: needle-sim seed 29's frame 94, 13 deg off, cost the
        right chain four frames), a branch the track picked starts none.  Confirmed once a chain it joined has
        ``CONFIRM_FRAMES`` poses, at least two of them decided by the image, while every other recent chain (the image
        showed another circle within ``CONFIRM_GAP`` frame intervals) is outgrown: the chain holds ``CONFIRM_LEAD``
        decided poses more than it, and as many decided since its last decided one.  A misfit no longer breaks the
        chain, nor holds it up until it is ``CONFIRM_GAP`` intervals old once the image decided the chain's circle twice
        after it (needle-sim seed 3's frames 292-295: a misfit, then three agreeing poses; seed 29's 93-96: the misfit
        between the first two); two circles the image shows in turn never confirm (each decided once since the
        other's last)."""
        chains = [c for c in self._confirm if stamp - c[-1][0] <= CONFIRM_GAP / self.fps]
        grown = [c + [(stamp, pose, decided)] for c in chains if self._joins(pose, stamp, c)]
        rest = [c for c in chains if not self._joins(pose, stamp, c)]
        self._confirm = rest + (grown or ([[(stamp, pose, True)]] if decided else []))

        def decided_in(c: list) -> int:
            return sum(d for _, _, d in c)

        def outgrown(o: list, c: list) -> bool:  # the chain outnumbers the rival, also since its last decided pose
            last = max(s for s, _, d in o if d)
            return decided_in(o) <= decided_in(c) - CONFIRM_LEAD and \
                sum(d for s, _, d in c if s > last) >= CONFIRM_LEAD
        return any(len(c) >= CONFIRM_FRAMES and decided_in(c) >= 2 and all(outgrown(o, c) for o in rest)
                   for c in grown)

    @staticmethod
    def _read_decided(rd: list) -> bool:
        """Two or more readings of a border arc (best edge RMS first) decide: the best fits within
        ``BORDER_RMS_PX`` and clearly better than the next (``BORDER_RATIO``)."""
        return rd[0].rms_px <= BORDER_RMS_PX and rd[0].rms_px <= BORDER_RATIO * rd[1].rms_px

    def _branch(self, candidates: list[CirclePose], stamp: float, pred: Prediction | None) -> int | None:
        """Which of an undecided arc's fitting readings the track picks: the one nearest the fresh prediction
        ``pred`` (within ``GATE``), else (confirming) the first one joining a recent confirmation chain
        (``_joins``); None when neither applies.  (The index is into the readings, which are sorted by their
        edge RMS as ``candidates`` is: the fitting ones come first.)"""
        if not candidates:
            return None
        if pred is not None:
            costs = [pred.cost(c) for c in candidates]
            k = int(np.argmin(costs))
            return k if costs[k] < GATE else None
        chains = [c for c in self._confirm if stamp - c[-1][0] <= CONFIRM_GAP / self.fps]
        near = [k for k, p in enumerate(candidates) if any(self._joins(p, stamp, c) for c in chains)]
        return near[0] if near else None

    def _joins(self, pose: CirclePose, stamp: float, chain: list) -> bool:
        """A border pose at ``stamp`` agrees with the last pose of a confirmation ``chain``: within ``CONFIRM_MM``
        / ``CONFIRM_DEG`` (``_agree``), the centre's allowance grown by ``CONFIRM_SPEED`` and the normal's by
        ``CONFIRM_TURN`` over the frame intervals beyond the first (undecided frames between them: the needle moved
        and turned on)."""
        last_stamp, last, _ = chain[-1]
        gap = max(0.0, stamp - last_stamp - 1.0 / self.fps)
        return np.linalg.norm(pose.center - last.center) <= CONFIRM_MM / 1e3 + CONFIRM_SPEED * gap and \
            math.degrees(normal_angle(pose.normal, last.normal)) <= CONFIRM_DEG + CONFIRM_TURN * gap

    def _mirror(self, pose: CirclePose) -> CirclePose:
        """The other circle of the needle's radius whose image is ``pose``'s (the two-fold reading's other
        branch)."""
        try:
            pair = circle_poses(circle_conic(pose, self.lens.K), self.lens.K, pose.radius)
        except ValueError:  # a circle seen exactly edge-on: no ellipse
            return pose
        return max(pair, key=lambda p: normal_angle(p.normal, pose.normal))

    @staticmethod
    def _agree(a: CirclePose, b: CirclePose) -> bool:
        """Two border poses agree (``CONFIRM_MM``, ``CONFIRM_DEG``)."""
        return np.linalg.norm(a.center - b.center) <= CONFIRM_MM / 1e3 and \
            math.degrees(normal_angle(a.normal, b.normal)) <= CONFIRM_DEG

    def _edge_image(self, seg: Segmentation) -> EdgeImage:
        """This frame's edge image around the segmented wire, built once for every pose refined on it."""
        if self._green is None:
            self._green = region_edge_image(self.image, seg.box)
        return self._green

    def _thin_on_edges(self, fit: ArcFit, seg: Segmentation, poses: tuple[CirclePose, CirclePose]
                       ) -> tuple[tuple[CirclePose, CirclePose], np.ndarray, list[bool], int | None] | None:
        """Ours, a whole arc whose ellipse is thin (b < ``THIN_RATIO`` a): both closed-form circles refined on the
        wire's two edges with the learned width fixed (``edges.edge_pose``, ``EDGE_ROUNDS_CUT`` rounds).  The
        centre line of such an arc folds where its two legs come within a wire's width of each other (the band's
        turn), its ellipse is then biased (needle-sim: a 10-20 % short, both circles 6-14 mm too deep) and the arc
        left (one turn and its two legs) hardly fixes a; the wire's width does, as for a cut arc.  A circle is
        replaced by its edge fit only when the fit moved it by more than ``THIN_MOVE`` of its depth (what the
        learned width's own bias may move a right closed form); the edges decide the branch as a border arc's
        (``BORDER_RMS_PX``, ``BORDER_RATIO``, ``BORDER_ALONE_PX``; needle-sim: right in all 70 it decided, the
        other circle's edges 0.3-1.0 px off or not found).  The centre-line check of ``edges.edge_pose`` is left out:
        the centre line is not the wire's axis, and the right fit raised its RMS.  Returns both poses, each one's
        edge RMS (px; inf: no fit), which were replaced, and the branch the edges decided (None: undecided); None
        for an ordinary ellipse.  Cost: two 3-round edge fits (~4.5 ms each), on thin arcs only."""
        e = fit.ellipse
        if e.b >= THIN_RATIO * e.a:
            return None
        green = self._edge_image(seg)
        fits = [edge_pose(green, fit, p, self.lens, self.needle, rho=self.wire_width.value, rounds=EDGE_ROUNDS_CUT,
                          max_rise_px=math.inf) for p in poses]  # (its centre line is not the wire's axis: no check)
        rms = np.array([math.inf if f is None else f.rms_px for f in fits])
        k = int(np.argmin(rms))
        if math.isfinite(rms[1 - k]):
            decided = k if rms[k] <= BORDER_RMS_PX and rms[k] <= BORDER_RATIO * rms[1 - k] else None
        else:
            decided = k if rms[k] <= BORDER_ALONE_PX else None
        moved = [f is not None and np.linalg.norm(f.pose.center - p.center) > THIN_MOVE * p.center[2]
                 for f, p in zip(fits, poses)]
        out = tuple(f.pose if m else p for f, p, m in zip(fits, poses, moved))
        return out, rms, moved, decided

    def _whole_on_edges(self, fit: ArcFit, *, count: bool = True) -> bool:
        """Ours: is this whole arc's closed form refined on its edges?  Where the closed form is weak: a small
        ellipse (semi-major axis < ``EDGE_BELOW_PX``, the needle beyond ~50 mm: suturing's measured whole arcs at
        58 mm 0.51 mm off without, 0.16 mm with) or an arc shorter than the needle's by ``EDGE_SHORT``; else the
        first ``EDGE_LEARN`` whole arcs of a sequence and every ``EDGE_EVERY``-th, which learn the wire's seen
        width for the cut arcs (learned from none, a cut arc at 45 mm was 1.8 mm off instead of < 1).  A large whole
        arc's closed form was 0.17 mm / 0.75 deg off in free motion, and the edge fit costs ~4 ms a frame.
        ``count``: this frame counts toward ``EDGE_EVERY`` (not a timing run's)."""
        self._wholes += count
        return fit.ellipse.a < EDGE_BELOW_PX or fit.span_rad < self.needle.arc - EDGE_SHORT or \
            self._wholes <= EDGE_LEARN or self._wholes % EDGE_EVERY == 0

    def _on_edges(self, pose: CirclePose, fit: ArcFit, seg: Segmentation, prior=None, lateral: float = 1.0,
                  learn: bool = True) -> CirclePose:
        """Ours: ``pose`` refined on the wire's two outline edges (``edges.edge_pose``): a whole arc's with the
        width free (its ellipse fixes the depth; the width it shows is learned), a cut arc's with the track's
        ``prior`` and that learned width (there the width is what fixes the depth the short arc leaves open);
        ``pose`` itself when too few edges are found.  ``learn``: a whole arc's width is learned (not a timing
        run's, which would count the frame twice)."""
        whole = prior is None
        ef = edge_pose(self._edge_image(seg), fit, pose, self.lens, self.needle, prior=prior, lateral=lateral,
                       free_width=whole, rho=None if whole else self.wire_width.value,
                       rounds=EDGE_ROUNDS_WHOLE if whole else EDGE_ROUNDS_CUT)
        if ef is None and whole:
            return self._whole_width_fixed(pose, fit, seg)
        self._edge_rms = None if ef is None else ef.rms_px
        if ef is None:
            return pose
        if whole and learn:
            self.wire_width.add(ef.rho)
            if fit.span_rad >= self.needle.arc - EDGE_SHORT:  # (``_cut_width``: the cut arcs' from long arcs only)
                self.cut_width.add(ef.rho)
        return ef.pose

    def _whole_width_fixed(self, pose: CirclePose, fit: ArcFit, seg: Segmentation) -> CirclePose:
        """Ours, a whole arc whose edges the width-free fit did not find within its 2 px search of the closed form: the
        closed form refined on them with the learned width fixed over ``EDGE_ROUNDS_CUT`` rounds (8, 4, 2 px) and
        without the centre-line rise test, as a border arc's closed form is when it is posed as a whole arc, kept when
        its edges fit within ``BORDER_RMS_PX`` (then judged by them; else ``pose`` itself, judged by its centre line as
        before). Such closed forms are weak in depth (needle-sim free motion, 25 seeds: 29 such arcs of 161-209 deg, b/a
        0.31-0.90, closed forms 0.1-21 mm off, median 2.7; 27 fits within 0.45 px, 0.07-1.95 mm off, median 0.38; seed
        71's 152, 12.7 mm off, had passed the gate and lost the next two frames): the width fixes the depth. A closed
        form outside the working range is not refined (as in ``_border_poses``: from such, 90-110 mm off, the fits
        settled 60-73 mm off, and suturing seed 83's 312 started the track on the other branch, 34 deg off), nor one
        whose own width check does not pass it (``WIDTH_SCALE``; or too few bins to judge): the fit fixes the width, so
        the width would no longer check it, and seed 83's suturing 329 (refused by it) was fitted 2.4 mm / 33 deg off
        and fed the track."""
        ws = dis.width_scale(fit, pose, self.lens.K, self.needle, self.lens.project)
        if not self.depth_range[0] <= pose.center[2] <= self.depth_range[1] or \
                not WIDTH_SCALE[0] <= ws <= WIDTH_SCALE[1]:
            self._edge_rms = None
            return pose
        ef = edge_pose(self._edge_image(seg), fit, pose, self.lens, self.needle, rho=self.wire_width.value,
                       rounds=EDGE_ROUNDS_CUT, max_rise_px=math.inf)
        if ef is None or not ef.rms_px <= BORDER_RMS_PX:
            self._edge_rms = None
            return pose
        self._edge_rms = float(ef.rms_px)
        return ef.pose

    def _cut_on_edges(self, start: CirclePose, fit: ArcFit, seg: Segmentation, pred: Prediction,
                      prior: Prediction | None = None) -> CirclePose:
        """Ours, a cut arc leaning on the track: ``start`` (the held pose placed where the image puts it) refined on
        the centre line and then on the wire's edges, and the held pose itself refined on the edges, both with the
        held prediction ``pred`` as prior; the fit with the lower objective over the same edge points (both fits'
        kept points, each pose's prior terms added: ``edges.shared_edge_costs``) is kept.  A short arc's
        closed-form centre (which places ``start``) and its centre line (0.1-0.4 px off the wire's axis) are
        ill-conditioned near face-on: from them the edge fit settled in minima 10-30 deg off (needle-sim seed 83's
        suturing, a 60-90 deg arc 10-20 deg from face-on: 15-30 deg off at 0.19-0.48 px), while from the held
        pose the same objective reached 2.4-5 deg at 0.07-0.24 px.  Each fit's own RMS does not compare: it is
        over the points that fit kept after its own outlier rejection, at angles on its own start, without the prior
        (chosen by it, on seed 37's suturing the worse fit won 35 of 74 times).  The held fit is not held to the
        refined start's centre line: that start minimises the centre line's RMS, which a border bends off the wire's
        axis (seed 79's free 218-232: right held fits 1.1-2.0 px against 0.4-1.0 px, the start 4-22 mm off).
        The wire's width fixed is ``cut_width`` (``_cut_width``): with it fixed the width is what sets the depth.
        ``prior``: the fits' prior where it is not ``pred`` (``_chained``); the held pose is a start either way."""
        prior = pred if prior is None else prior
        refined = refine(start, fit.points, self.lens.K, prior=prior, lateral=LATERAL)
        green, rho = self._edge_image(seg), self.cut_width.value
        efs = [edge_pose(green, fit, p, self.lens, self.needle, prior=prior, lateral=LATERAL, rho=rho,
                         rounds=EDGE_ROUNDS_CUT) for p in (refined, dataclasses.replace(pred.pose,
                                                                                        radius=self.needle.radius))]
        if efs[0] is not None and efs[1] is not None:
            costs = shared_edge_costs(tuple(efs), rho, self.lens.K, prior=prior, lateral=LATERAL)
            efs = [efs[int(costs[1] < costs[0])]]
        ef = next((e for e in efs if e is not None), None)
        self._edge_rms = None if ef is None else ef.rms_px
        return refined if ef is None else ef.pose

    def _chained(self, pred: Prediction, stamp: float) -> Prediction:
        """Ours: the prior of a cut arc leaning on the held prediction ``pred``, after a cut arc posed on the same held
        pose (``_CutChain``; none: ``pred``): its normal is the two normals' product of Gaussians, the held pose's and
        that arc's, each as uncertain as a fed pose (``FED_FLOOR_RAD``) plus the largest turn the needle's motion
        allows since it was posed (``MOTION_SPEED_RAD`` times the age), held no looser than ``pred``'s capped
        ``sigma_rad``; the centre and its sigma are ``pred``'s.  Why: the held pose goes stale as the needle turns
        through the tissue (needle-sim's suturing: 5-15 deg off after 1-2.5 s), and its 6-deg capped prior pulled
        the cut arcs' normals with it, while the cut arc one frame back is near the needle; the held pose's term
        keeps a restoring pull where the short arc leaves a direction open (the arc alone walked 3-5 deg off there),
        a short-lived one: its share of the weight (the last arc one frame back) is 42 % at an age of 0.1 s, 17 % at
        0.3 s, 2 % at 1 s.  (The two terms are not independent, the last arc having been fitted with a prior holding
        the held normal: the fused sigma is optimistic, bounded as each frame's arc term restarts at
        ``FED_FLOOR_RAD``.)
        The centre is not chained (chained too, the depth along the line of sight drifted: MEASUREMENTS.md); nor an
        arc the image border cuts (the needle leaving the view in free motion: chained, one 21 deg off passed the
        gate).  Only a cut arc's (``_cut``: the tissue hides the rest) prior and chain."""
        c = self._chain
        if c is None or c.track != pred.track or c.held != tuple(pred.pose.center.tolist()) or stamp <= c.stamp:
            return pred
        w_held = 1.0 / (FED_FLOOR_RAD ** 2 + (MOTION_SPEED_RAD * pred.age_s) ** 2)
        w_arc = 1.0 / (FED_FLOOR_RAD ** 2 + (MOTION_SPEED_RAD * (stamp - c.stamp)) ** 2)
        held = pred.pose.normal
        arc = np.array(c.normal)
        arc = arc if float(arc @ held) >= 0 else -arc
        normal = w_held * held + w_arc * arc  # (small angles: the weighted mean of the two unit normals)
        sigma = min(pred.sigma_rad, 1.0 / math.sqrt(w_held + w_arc))
        return dataclasses.replace(pred, pose=CirclePose(pred.pose.center, normal / np.linalg.norm(normal),
                                                         pred.pose.radius), sigma_rad=sigma)

    def _extra_points(self, fit: ArcFit, seg: Segmentation) -> tuple:
        """The paper's optional extra points seen in this frame: the gripper's grasp (the gap its jaws cut in
        the wire) and a coloured ring, each with its fraction of the arc from the tail."""
        out = []
        if self.needle.grasp > 0:
            g = dis.grasp_gap(fit)
            if g is not None:
                out.append((g, self.needle.grasp))
        if self.needle.ring > 0 and self.ring_hue is not None:
            r = ring_point(self.image, seg, self.ring_hue, self.lens)
            if r is not None:
                out.append((r, self.needle.ring))
        return tuple(out)

    def _from_ends(self, fit: ArcFit, seg: Segmentation, poses: tuple[CirclePose, CirclePose], stamp: float,
                   update: bool, *, confirm: bool, pred: Prediction | None = None) -> tuple[bool, tuple | None]:
        """Ours, a cut arc (no track, or one whose last fed pose is from the ends): measured from the needle's own
        ends where the seen arc's two outer ends are its tail and tip (an arc in two pieces, the tissue hiding the wire
        between them: needle-sim seed 47's suturing).
        Each closed-form circle is fitted to the centre line with the two ends as point terms (``cut_arc.ends_fit``,
        the ends weighted by ``END_SIGMA_PX``, in the image); the hypothesis holds on exactly one branch when
        that branch's ends lie within ``END_MISS_PX`` of the needle model's projected ends and inside the working
        range while the other's do not.  Then its pose is refined on the wire's edges (the learned width fixed), with
        the ends fit as prior at ``ENDS_PRIOR`` times its own 1-sigmas (the outermost bins' centroids lie up to a bin
        short of the caps, a bias the fit's residuals do not average down), and its covariance is that edge fit's
        (``edge_on.covariance``: the edges and that prior) plus ``edge_on.MODEL_FLOOR``; where the edges leave the
        ends' reading beyond ``GATE`` of that prior the hypothesis does not hold (seed 47 suturing's one piece read
        ~106 mm deep, the needle 58 mm away: its edge pose 6.6 mm / 23 deg off).  With ``confirm`` (no track)
        it joins the confirmation chains (``_confirmed``) as a decided border arc does and is measured once they
        confirm it; with a track (``pred``) it is a measurement at once, paired and gated as a whole arc, when it lies
        within ``GATE`` of the prediction and nearer it than the other reading (else the arc leans on the track as
        before): a track a single such pose started held the next cut arcs too loosely (seed 47's slid 2-3 mm /
        7-12 deg along the family).  A track last fed by any other pose (a whole arc's) is not asked (``process``):
        it predicts its cut arcs better than their ends do (needle-sim seed 43's free motion: ends poses 0.25-1.6 mm /
        1-10 deg where the track's had been 0.1-1.0 mm / 0.4-9 deg).  Returns
        whether the hypothesis held (then ``_border_poses`` is not asked this frame: one pose a frame joins the
        chains) and the pair (the chosen first, image costs favouring it, edge RMS, False) when the pose is measured,
        else None."""
        K = self.lens.K
        fits = []
        for p in poses:
            ef = cut_arc.ends_fit(p, fit.points, fit.ends, K, self.needle.radius, self.needle.arc,
                                  sigma_end_px=END_SIGMA_PX) if p.center[2] > 0 else None
            holds = ef is not None and self.depth_range[0] <= ef.pose.center[2] <= self.depth_range[1] and \
                ef.end_miss_px <= END_MISS_PX
            fits.append((ef, holds))
        if [h for _, h in fits].count(True) != 1:
            return False, None
        k = 0 if fits[0][1] else 1
        ef = fits[k][0]
        C = ef.covariance
        prior = Prediction(ef.pose, ENDS_PRIOR * largest_sigma(C[:3, :3], 1e-6),
                           ENDS_PRIOR * largest_sigma(C[3:, 3:], 1e-6), 0.0)
        rho = self.wire_width.value
        eg = edge_pose(self._edge_image(seg), fit, ef.pose, self.lens, self.needle, prior=prior, rho=rho,
                       rounds=EDGE_ROUNDS_CUT)
        if eg is None:  # its edges not found: the hypothesis holds, nothing is measured
            return True, None
        if not prior.cost(eg.pose) <= GATE:  # the edges left the ends' reading beyond the gate of the prior they were
            return False, None  # fitted with: they contradict the ends (a piece's, read ~2x too deep: seed 47 suturing)
        pose = eg.pose
        self._stated = (pose, edge_on_covariance(eg, K, rho, eg.ref, prior, max(eg.rms_px, SIGMA_FLOOR_PX))
                        + np.diag(MODEL_FLOOR ** 2))
        other = fits[1 - k][0].pose if fits[1 - k][0] is not None else poses[1 - k]
        if pred is not None and not pred.cost(pose) < min(GATE, pred.cost(other)):
            # the track vouches for neither this reading nor its branch: the cut arc leans on the track as before (a
            # piece whose far end is the tissue's can leave the ends near the model's: OpenCV-drawn, 20 deg short)
            return False, None
        found = (pose, other), np.array([0.0, BORDER_COST]), (float(eg.rms_px), math.inf), False
        if not confirm:
            return True, found
        return True, (found if self._confirmed(stamp, pose, True) else None)

    def _stated_for(self, pose: CirclePose) -> np.ndarray | None:
        """The covariance stated for the frame's reported ``pose``: a cut arc's posed from its ends
        (``_from_ends``), None for any other."""
        return self._stated[1] if self._stated is not None and self._stated[0] is pose else None

    def _cut(self, fit: ArcFit | None, seg: Segmentation) -> str:
        """Why the arc is not seen well enough for the closed form ("" when it is): shorter than the needle by
        more than ``SHORT_ARC``, because the image border cuts it (the wire touches the border) or not, the
        ellipse nearly a line (the plane edge-on), or its arc longer than the needle's by more than
        ``LONG_ARC`` (the fit went wrong), or in pieces showing together less than ``MIN_PIECES`` of the
        needle's arc (the span counts the break between them, ``_unseen``).  An arc the border cuts by less is
        posed like a whole one (measured: its closed form within 0.1-3 mm at 150-171 deg of arc)."""
        if fit is None:
            return "no ellipse"
        e = fit.ellipse
        border = self._touches_border(seg)
        if e.b < MIN_AXIS_RATIO * e.a:
            return "edge-on"
        if not border and fit.span_rad - self._unseen(fit) < MIN_PIECES * self.needle.arc:
            return "cut arc"  # in two pieces (the tissue hides the wire between them): the span counts the break
        if fit.span_rad < self.needle.arc - SHORT_ARC or (border and fit.span_rad > self.needle.arc):
            # a border that cuts less leaves a well-posed arc; one showing more than the needle was misfitted
            return "cut by the border" if border else "cut arc"
        if fit.span_rad > self.needle.arc + LONG_ARC:
            return "arc too long"
        return ""

    def _misfit_short(self, seg: Segmentation, poses: tuple[CirclePose, CirclePose] | None, stamp: float) -> bool:
        """Ours: an arc ``_cut`` takes for whole (its span long enough) right after a cut arc the track posed
        (within 1.5 frame intervals), the border not cutting it, whose closed-form circles both lie outside the
        working range: the same cut arc misfitted as a small ellipse, its span in eccentric anomaly inflated
        (needle-sim seeds 3 / 5 suturing: spans 162-172 deg, closed forms 121-132 mm deep, the truth 58-59 mm, ~35 %
        of the needle seen, between cut arcs the track posed at 0.2-1.6 mm).  Not after any other frame: free motion's
        such arcs beside a fresh track were 11-16 mm / 10-25 deg off posed as cut arcs (seed 3, its last pose a border
        arc's).  Posed from the track, such an arc shares the held pose's error (seed 3's free 280: 15.5 mm after the
        held 279's 13.9)."""
        return self._held_at is not None and 0 < stamp - self._held_at <= 1.5 / self.fps and poses is not None \
            and not self._touches_border(seg) and \
            not any(self.depth_range[0] <= p.center[2] <= self.depth_range[1] for p in poses)

    def _unseen(self, fit: ArcFit) -> float:
        """The angle (rad, eccentric anomaly) of the widest break inside the seen arc when it is wider than the
        gripper's jaws can leave (``GRASP_HIDES_M``, ``PIECE_BINS``), else 0: the jaws' break is part of a whole
        arc (``dis.grasp_gap``), a wider one is wire the tissue hides."""
        e = fit.ellipse
        gap = widest_inner_gap(np.sort(eccentric_anomalies(e, fit.points)))
        grasp = GRASP_HIDES_M / self.needle.radius + PIECE_BINS * CENTRE_LINE_BIN_PX / e.b
        return gap if gap > grasp else 0.0

    def _touches_border(self, seg: Segmentation) -> bool:
        """The wire reaches the image border (within ``BORDER_PX``): the border cuts it."""
        x0, y0, x1, y1 = seg.box
        w, h = self.window.size
        return not (x0 > BORDER_PX and y0 > BORDER_PX and x1 < w - 1 - BORDER_PX and y1 < h - 1 - BORDER_PX)

    def _near(self, pose: CirclePose, pred: Prediction, stamp: float, fit: ArcFit, whole: bool,
              circles: tuple[CirclePose, CirclePose] | None = None) -> bool:
        """Ours: the pose lies within the gate of the track's prediction (a ``whole`` arc's: ``GATE``; one leaning
        on the prediction: ``PREDICTED_GATE``, its centre across the line of sight ``LATERAL`` times looser); a whole
        arc's also within ``GATE`` of the same track's held pose (``TwoHypotheses.other_motion``): the needle stopped
        or turned where it was last seen, and the track's velocity is then wrong (needle-sim seed 19's free motion:
        whole arcs 0.1-2.3 mm off lay 4-8 mm from the moving prediction one frame old, 1-4 mm from the held pose).
        Not a thin one (b/a < ``THIN_RATIO``): its closed form is biased 4-14 mm in depth and the held pose is
        the last such measurement (seeds 7 / 31: 10-15 mm off, near the held pose, the moving prediction right).
        A cut arc (leaning on the held pose already) beyond its gate is kept when the image vouches for it: it agrees
        with one of the arc's own closed-form ``circles`` (``_agree``: 3 mm / 10 deg; an image-only estimate, which
        the refinement started from the prediction's depth and tilt has come to) and lies within 3 sigma of the
        prediction's stated covariance (``Prediction.mahalanobis``: where the needle can have gone since; the gate's
        capped sigma is not that).  Needle-sim, 13 seeds at 6cc94bc: the cut arcs the gate refused in free motion
        were right (< 2 mm and 10 deg) in 14 of 36, 13 of them agreeing with a closed form (the needle moved on while
        the arc was cut: the held pose 9-21 mm off), the wrong ones in 2 of 22, both beyond the stated 3 sigma;
        suturing's 9, all wrong (15-79 deg), agreed with neither circle."""
        lateral, gate = (1.0, GATE) if whole else (LATERAL, PREDICTED_GATE)
        if pred.cost(pose, lateral) < gate:
            return True
        if not whole:
            return circles is not None and any(self._agree(pose, c) for c in circles) and \
                pred.mahalanobis(pose) < CHI2_5_3SIGMA
        if fit.ellipse.b < THIN_RATIO * fit.ellipse.a:
            return False
        held = self.hypotheses.other_motion(pred, stamp)
        return held is not None and held.cost(pose) < GATE

    def _miss(self, stamp: float) -> None:
        self.hypotheses.expire(stamp)

    def _unfed(self, stamp: float) -> None:
        """A pose reported but not fed to the tracks: for them the frame is a discarded one."""
        self._miss(stamp)
        self._rejects += 1

    def _follow(self, fit: ArcFit, seg: Segmentation) -> str:
        """The search window follows this frame's ellipse and the wire's box; the state it gives."""
        e = fit.ellipse
        return self.window.follow(np.array([e.cx, e.cy, e.a, e.b]), self.lens.distort_px(e.center[None])[0],
                                  seg.box)

    def _reject(self, stamp, update, poses, choice, fit, seg, win, t0, steps, note="") -> FrameResult:
        if not update:
            return self._result(DISCARDED, None, poses, choice, fit, seg, win, t0, steps, note)
        self._miss(stamp)
        self._rejects += 1
        state = self.window.reject()
        return self._result(state, None, poses, choice, fit, seg, win, t0, steps, note)

    def _result(self, state, pose, poses, choice, fit, seg, win, t0, steps, note="", *,
                predicted: bool = False, covariance: np.ndarray | None = None, source: str = "") -> FrameResult:
        valid = state in (INIT, TRACKED)
        posed = valid and pose is not None
        source = (source or ("predicted" if predicted else "measured")) if posed else ""
        if choice is not None and _read_only(choice.pose):
            choice = dataclasses.replace(choice, pose=_writable(choice.pose))
        return FrameResult(state, _writable(pose) if valid else None, poses, choice, fit, seg, win,
                           (time.perf_counter() - t0) * 1e3, steps, note, predicted and posed, self._edge_on,
                           covariance if posed else None, source)


@dataclass(frozen=True)
class _CutChain:
    """Ours: the last cut arc posed leaning on a held pose (``NeedleTracker._chained``): the track and the held
    pose's centre it leaned on (the held pose stays the same while neither track is fed), its normal and stamp."""

    track: int | None
    held: tuple[float, float, float]
    normal: tuple[float, float, float]  # (a copy: the reported pose's arrays are its receiver's)
    stamp: float


def _cut_width(needle: dis.NeedleGeometry) -> WireWidth:
    """Ours: the wire's width a cut arc leaning on the track is fitted with (``NeedleTracker._cut_on_edges``), learned
    from the whole arcs seen over the needle's arc less ``EDGE_SHORT`` (where the tracker calls a whole arc's closed
    form strong), all of them since the sequence began.  With the width fixed a cut arc's depth is the width's (1 %
    of width: 0.58 mm at 58 mm), so the width must not follow a stretch of weaker whole arcs: a whole arc shorter
    than that (the needle entering the tissue) fits its width and depth together, traded (needle-sim suturing, seeds
    13 / 37 / 73: such arcs' widths 0.484-0.498 mm, their poses 0.2-0.7 mm too near, the width's error and the depth's
    correlated 0.8-0.97), and the last 15 whole arcs before a cut stretch are mostly such arcs: the cut arcs after
    them were 0.7-1.5 mm too near (their depth error correlated 0.89-0.92 with the width's), while the longer whole
    arcs' widths (0.502-0.506 mm) match the cut arcs' own at the truth (0.503).  All since the start (not the last 15):
    those longer arcs' widths show no trend with depth (25-60 mm, free motion of seeds 3 / 19 / 37), so more of them
    only average their scatter down.  The other users of the width (border, thin and edge-on arcs, bands) keep
    ``wire_width``: given this one too, free motion's border decisions moved (seed 13's wrong normals 2.3 -> 9.8 %)."""
    return WireWidth(needle.wire / 2, keep=sys.maxsize)


def _read_only(pose: CirclePose | None) -> bool:
    """Whether ``pose`` holds an array its receiver may not write."""
    return pose is not None and not (pose.center.flags.writeable and pose.normal.flags.writeable)


def _writable(pose: CirclePose | None) -> CirclePose | None:
    """``pose`` with arrays its receiver may write: a pose made from a prediction (``dataclasses.replace`` of its
    circle, "prediction, not refined") holds the track memo's read-only arrays (``PoseTrack.predict``)."""
    if not _read_only(pose):
        return pose
    return dataclasses.replace(pose, center=np.array(pose.center), normal=np.array(pose.normal))


def candidate_gap_deg(poses: tuple[CirclePose, CirclePose]) -> float:
    """The angle between the two candidate normals (deg): small when the choice hardly matters."""
    return math.degrees(normal_angle(poses[0].normal, poses[1].normal))
