"""Ours: an image-only pose of a needle seen nearly edge-on (its image a thin band), needing no track.

The needle's plane nearly contains the camera centre, so its normal is, within the plane's remaining tilt,
the normal of the plane through the camera centre and the band: the smallest singular vector of the mask
pixels' unit rays (undistorted).  In that plane the arc (known radius and arc angle) has three unknowns: its
centre (two) and its turn about the normal.  For each turn on a grid, the centre is the one whose arc spans
the band's angular extent (its middle and its width).  Each circle's tube (the wire's learned radius, its
width through the lens) is scored against the mask: the mask pixels it leaves out plus, at half weight, its
area off the mask (the gripper may hide the wire); the best starts are refined (turn, centre, the two tilts,
the centre's offset from the band plane) by a batched pattern search on that score.  What the image leaves
open (a near leg against a far one, the tilt's sign, depth against turn) shows as other circles scoring
nearly as well: the pose's covariance is the spread of every circle evaluated within ``MARGIN`` of the best,
with a floor (``FLOOR``) and the mask width's own uncertainty along the line of sight (``DEPTH_REL``): an
empirical spread of the search's own evaluations (it depends on its steps and rounds), not a posterior.  The
mask's width is a weak depth cue (its threshold, the narrow depth of field), so such a pose is never a
measurement: the tracker reports it as a band pose (``FrameResult.source`` "band"), with a track only where it
agrees with it (``prediction_cost``), and starts the edge fit from it (``fused``).  The next frame follows it
(``_follow``: a short search from it, ~12 ms of CPU against ~70 ms for the full one).

A band the image border cuts (``image_size`` given) is posed the same way, but its silhouette is not the whole
needle's: the tube's area beyond the image is not charged (it is unseen, not absent), and the starts also run
the arc past the cut end from the band's inner end, at depths near the one the band's thickness gives (the
arc's extent no longer fixes it).  What the border leaves open (how far the arc runs on out of view) shows as
circles scoring as well, i.e. in the spread.

Written by hand: no library fits a projected tube to a silhouette.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import cv2
import numpy as np

from surgapp.vision.circle_pose import CirclePose, cross3, plane_basis
from surgapp_needle_ar.circle_params import offset
from surgapp_needle_ar.edge_on import largest_sigma
from surgapp_needle_ar.segmentation import hsi

TURNS = np.radians(np.arange(0.0, 360.0, 10.0))  # the arc's turn about the normal, searched
DEPTHS = np.arange(0.015, 0.1201, 0.002)  # m: the centre's depth along the band's middle ray, searched
SAMPLES = 46  # points along the arc (4 deg apart for 180 deg)
SS = 2  # the tube is drawn at this many sub-pixels a pixel
CHUNKS = 6  # ... in this many pieces of one width
EXTRA = 0.5  # the score's weight on the tube's area off the mask (a gripper may hide the wire) against its
# leaving mask pixels out
PROFILE_BIN_PX = 2.0  # the band's profile across it is taken in bins this long along it
MAX_TILT = math.radians(20.0)  # the tilts a start's profile fit may reach
STARTS = 3  # this many of the best starts are refined
FOLLOW_MARGIN = 0.05  # ... while it scores at most this much worse than the last frame's
FOLLOW_MAX = 8  # a band pose is followed this many frames at most, then searched in full again
FOLLOW_ROUNDS = 4  # ... following the last frame's band pose (from half the first steps)
ROUNDS = 10  # pattern-search rounds (each: every start's 12 neighbours, one batch)
STEPS = np.array([math.radians(6.0), 1e-3, 2e-3, math.radians(1.0), math.radians(1.0), 2e-4])  # first steps
MIN_STEPS = STEPS / 8
MARGIN = 0.1  # circles scoring within this of the best (share of the mask) are as good: their spread is the
# pose's uncertainty (0.02 / 0.05 / 0.1: 79 / 91 / 94 % of 34 needle-sim bands of seeds 3, 5, 7, 11 within their
# stated 99 % ellipsoid, the centre's largest sigma 5.3 / 5.8 / 6.3 mm median)
TILT_BOUND = math.asin(0.15)  # the tilt from the band plane an edge-on needle may keep (tracking's axis ratio
# below which an ellipse is edge-on): ~8.6 deg, uniform within it: sigma = bound / sqrt(3) (a fitted tilt is
# not better: needle-sim's folded bands 4-10 deg off at fitted tilts of 1-3 deg)
TILTS = np.radians([-8.0, 0.0, 8.0])  # the full search's starts also at these tilts (both axes, unrefined by the
# profile): a band whose two legs lie apart (the plane a few degrees off the band plane, the arc's turn under the
# gripper) draws the profile fit's targets to neither leg (needle-sim seed 3's free 219: fitted 1 deg, the truth 8 /
# 6 deg; the truth scored 0.12, the search ended at 0.36, beyond MAX_SCORE).  8 deg: just within ``TILT_BOUND``;
# measured on 174 band frames of 7 seeds (full searches): +-4.3 / 6 / 8 deg posed 1 / 2 / 3 more, 23 / 14 / 8
# nearer the truth by > 1 mm, 15 / 7 / 1 farther; +-8.6 / 10 deg fewer (the steps' basins are narrow)
FLOOR = np.array([1e-3, 1e-3, 1e-3, TILT_BOUND / math.sqrt(3), TILT_BOUND / math.sqrt(3)])  # 1-sigma floors (m, rad);
# the normal's from the tilt the band's thickness allows when that is larger (``_tilt_limit``: a band of an arc too
# long, two legs apart, may be a plane 10-20 deg off the band plane, the search on the other side of it: needle-sim
# dev seed 71's free 121-124, 28-30 deg off at d2 23-26 against this floor's 5 deg; 4.7-5.6 with the band's bound)
DEPTH_REL = 0.1  # ... and along the line of sight this share of the distance: the mask's width, which fixes the
# depth, is 0.75-1.25 of what a whole arc's pose predicts (threshold and blur; disambiguation.width_scale)
MAX_SCORE = 0.35  # a best score above this (share of the mask unexplained) is no edge-on needle: no pose
MAX_RATIO = 0.35  # the band's thickness over its length (the rays' 2nd and 3rd singular values) above: not a band
WIDTH_SCALE = (0.67, 1.5)  # the seen wire width over the one its depth predicts lies within this (right poses
# 0.75-1.25 in needle-sim, set on whole arcs there; the tracker's wire-width check uses the same bounds)
HALF_ELLIPSE = math.sqrt(0.5 / (0.5 - 4 / math.pi ** 2))  # (2.30) a half ellipse's axis ratio b / a is at most
# this many times its points' singular-value ratio (the half cut across the minor axis: var along a^2 (1/2 -
# 4/pi^2), across b^2 / 2; a wire's width only
# lowers it), and the half's principal axis turns from the major axis by at most ~b / a rad (both computed for
# every half of ellipses with b / a 0.05-0.3; tests/needle_ar/test_band_bounds.py checks the first)
MAX_WIDTH_RATIO = 1.4  # the band's thinnest thickness over the pose's wire width must lie within this factor
MIN_WIDTH_RATIO = WIDTH_SCALE[0]  # ... above, and at least this share below (not 1 / 1.4): the mask's width over the
# pose's as low as the tracker's wire-width check allows it (the threshold thins the wire).  Needle-sim, 17 seeds' free
# motion: the bands refused below 1 / 1.4 measured 0.55-0.71, those at 0.68-0.71 posed 0.9-11 mm / 1-8.5 deg off
# (seed 79's 37-55); the wrong poses this check is for (fragments fitted far off and thin) lie above, 1.41-2.1
BORDER_PX = 1  # a wire this close to the image border (px) is cut by it (the tracker's rule too, ``tracking``)
CUT_PX = BORDER_PX + 1  # ... so mask pixels whose index from an image edge is below this mark the band's end cut
CUT_DEPTHS = (0.8, 1.0, 1.25)  # a cut band's starts: at these multiples of the depth its thinnest thickness gives
# (the wire's width through the lens is 0.8-1.0 of the pinhole's over the sim's image, the mask's 0.75-1.25 of
# the pose's: ``WIDTH_SCALE``)
COVERED_SHARE = 0.5  # a band whose end meets colourless or off-image pixels over at least this share of the disc
# beyond it (``covered_end``) may be a piece of the needle: its covariance is widened (``widened``) by
COVERED_ACROSS_M = 3e-3  # ... this 1-sigma across the line of sight and
COVERED_NORMAL = math.radians(8.0)  # ... this one about the normal: a third of the 99th percentiles of such band
# poses' errors (needle-sim, 105 band poses of 8 seeds' free motion, at 64af03d: across 8.3 mm, normal 24 deg; the 112
# whose ends meet tissue: 1.2 mm, 11.5 deg, within the floors' 3 sigma)


@dataclass(frozen=True)
class BandPose:
    """The image-only pose of an edge-on needle, its 5x5 covariance (centre m, then the normal's small
    rotation rad about ``plane_basis(normal)``'s u, v: ``edge_on.EdgeOnFit``'s convention), the arc's
    middle direction (unit, camera frame: where in its plane the arc lies), its score (the share of the mask
    it leaves unexplained) and how many circles scored within ``MARGIN`` of it."""

    pose: CirclePose
    covariance: np.ndarray
    middle: np.ndarray
    score: float
    alike: int
    tilt_rad: float = 0.0  # the angle between the pose's plane and the band plane (through the camera centre)
    spread: np.ndarray | None = None  # the covariance's part from the circles scoring as well (no floors)
    followed: int = 0  # frames followed since the last full search

    @property
    def sigma_m(self) -> float:
        """The centre's largest 1-sigma (m)."""
        return largest_sigma(self.covariance[:3, :3])

    @property
    def sigma_rad(self) -> float:
        """The normal's largest 1-sigma (rad)."""
        return largest_sigma(self.covariance[3:, 3:])


def band_pose(pixels: np.ndarray, box, lens, needle, rho: float, near: "BandPose | None" = None,
              image_size: tuple[int, int] | None = None) -> BandPose | None:
    """The image-only pose of the edge-on needle whose mask is ``pixels`` (raw px (N, 2), within ``box``),
    tube radius ``rho`` (m).  ``near``: the last frame's band pose: followed (its pose refined by a short
    search, ``FOLLOW_ROUNDS``, its circles' spread kept when larger than the short search's) while it still
    scores within ``FOLLOW_MARGIN`` of the last frame's and for ``FOLLOW_MAX`` frames, else the full search.
    None when the band is not thin (``MAX_RATIO``), no circle explains the mask within ``MAX_SCORE``, or the
    band is not as wide as the pose's wire (``MAX_WIDTH_RATIO``, ``MIN_WIDTH_RATIO``).  ``image_size`` (w, h):
    the band may be cut by the image border (the module's docstring)."""
    rays = _rays(lens, pixels)
    _, s, Vt = np.linalg.svd(rays, full_matrices=False)
    if s[2] > MAX_RATIO * s[1]:
        return None
    n = Vt[2]
    mean = rays.mean(axis=0)
    if n @ mean > 0:
        n = -n
    e_m = mean - (mean @ n) * n  # the band's middle ray, in the plane
    e_m = e_m / np.linalg.norm(e_m)
    frame = np.column_stack([cross3(e_m, n), e_m, n])  # camera <- band plane (columns: across, the middle ray,
    # the normal)
    theta = np.arctan2(rays @ frame[:, 0], rays @ e_m)
    psi = np.arcsin(np.clip(rays @ n, -1.0, 1.0))
    cut = _cut_ends(pixels, theta, image_size) if image_size is not None else (False, False)
    sil = _Silhouette(pixels, box, lens, rho, needle.radius, needle.arc, frame, image_size=image_size, cut=cut)
    thick = _thickness(theta, psi, float(lens.K[0, 0]))
    found = None if near is None or near.followed >= FOLLOW_MAX else _follow(sil, near, theta, psi, rho)
    if found is None:
        found = _full(sil, theta, psi, rho, thick)
    if found is None:
        return None
    x, best, allX, alls, inherited = found
    followed = near.followed + 1 if inherited is not None else 0
    if not math.isfinite(best) or best > MAX_SCORE:
        return None
    # the band's thickness where it is thinnest against the pose's wire: a needle only partly seen (the gripper
    # or the border hiding most of it) is short, fitted far off and thin (ratios 1.5-2.0 in needle-sim; right
    # poses 0.85-1.26)
    if not _width_fits(sil, x, thick, MAX_WIDTH_RATIO, MIN_WIDTH_RATIO):
        return None
    alike = allX[alls <= best + MARGIN]
    P, C, N = sil.circles(np.vstack([x, alike]))
    pose = CirclePose(C[0], N[0], needle.radius)
    middle = 0.5 * (P[0, (SAMPLES - 1) // 2] + P[0, SAMPLES // 2]) - C[0]  # the arc's middle (SAMPLES even)
    spread = _spread(C[0], N[0], C[1:], N[1:])
    if inherited is not None:  # each block the larger: a short search sees only the minimum it followed, the
        # full one saw the others (the blocks apart: a trace over m^2 and rad^2 is the rotation block's alone)
        keep = (np.trace(inherited[:3, :3]) > np.trace(spread[:3, :3]),
                np.trace(inherited[3:, 3:]) > np.trace(spread[3:, 3:]))
        if all(keep):
            spread = inherited
        elif any(keep):  # one block from each, without cross terms (block-diagonal: still a covariance)
            c, r = (inherited if keep[0] else spread), (inherited if keep[1] else spread)
            spread = np.zeros((5, 5))
            spread[:3, :3], spread[3:, 3:] = c[:3, :3], r[3:, 3:]
    tilt = math.acos(min(abs(float(N[0] @ n)), 1.0))
    C = _covariance(pose.center, spread, _tilt_limit(float(s[2] / s[1])))
    return BandPose(pose, C, middle / np.linalg.norm(middle), best, len(alike), tilt, spread, followed)


@dataclass(frozen=True)
class BandBounds:
    """What an edge-on band alone bounds of the needle's circle (``band_bounds``): ``bounds``, each (kind, t,
    lo, hi) with kind "centre" (t . c in [lo, hi], m) or "normal" (t . n in [lo, hi], lo = -hi), as
    ``continuity.PoseTrack.partial`` fuses them; ``depth_m`` the centre's distance interval, ``tilt_rad`` the
    largest tilt of the needle's plane from the band plane, ``normal`` the band plane's."""

    bounds: tuple
    depth_m: tuple[float, float]
    tilt_rad: float
    normal: np.ndarray


def band_bounds(pixels: np.ndarray, lens, needle, rho: float) -> BandBounds | None:
    """The bounds an edge-on band's mask (``pixels``, raw px (N, 2)) puts on the needle's circle, from the
    geometry alone (no search, no tuned constant; ~1 ms): what a track fuses as a partial measurement
    (``continuity.PoseTrack.partial``: inside the bounds its prediction is left alone).  With r the needle's
    radius, rho the tube's, the band plane the plane through the camera centre and the mask's rays (their
    smallest singular vector n_b), the band's rays' singular-value ratio q:
    - the needle's plane is tilted from the band plane by at most asin k, k <= ``HALF_ELLIPSE`` q the ellipse's
      axis ratio: the normal's component toward the line of sight within +-k; along the band within +-k (a half
      ellipse's principal axis turns from its major axis by at most ~b / a rad);
    - the centre lies within r k + D x (the band's half thickness, rad) of the band plane (the arc is in the band,
      the centre r from it in the needle's plane);
    - a half circle seen edge-on spans between h and 2 h of angle (h = asin(r / D), D the centre's distance: its
      chord along or across the line of sight), so the band's span w puts D within [r / sin w, r / sin(w / 2)]
      (the end caps, rho / D each, counted in w for the lower bound, out of it for the upper) and the centre's
      direction within the band's span; the band's thinnest thickness, the wire's, puts D within
      ``WIDTH_SCALE`` of 2 rho f / thickness.  D's interval: the width's lower bound to the lower of the upper ones.
    None when the band is not thin (``MAX_RATIO``), has too few pixels, or is a fragment (its span's lower
    bound on D beyond the upper one: the bounds above are a whole half circle's)."""
    if len(pixels) < 20:
        return None
    rays = _rays(lens, pixels)
    _, s, Vt = np.linalg.svd(rays, full_matrices=False)
    q = float(s[2] / s[1])
    if q > MAX_RATIO:
        return None
    n = Vt[2]
    mean = rays.mean(axis=0)
    e_m = mean - (mean @ n) * n
    e_m = e_m / np.linalg.norm(e_m)
    e_d = cross3(e_m, n)
    theta = np.arctan2(rays @ e_d, rays @ e_m)
    psi = np.arcsin(np.clip(rays @ n, -1.0, 1.0))
    lo, hi = (float(v) for v in np.percentile(theta, [0.5, 99.5]))
    r, w = needle.radius, hi - lo
    span_lo = r / math.sin(min(w, math.pi / 2))
    w_arc = max(w - 2 * rho / span_lo, 1e-3)
    span_hi = r / math.sin(min(w_arc, math.pi) / 2)
    # the wire's width: where the band is thinnest it is the wire's, seen within WIDTH_SCALE of what its depth
    # predicts (threshold, blur).  The lower bound is the width's alone (the gripper may hide an end, shortening
    # the span, which raises the span's); a span whose lower bound lies beyond the width's upper one is not the
    # needle's whole arc (a fragment: its plane is not the needle's, its thinness no tilt bound): None
    f = float(lens.K[0, 0])
    thick = _thickness(theta, psi, f)  # px (undistorted)
    if not (math.isfinite(thick) and thick > 0):
        return None
    d_w = 2 * rho * f / thick
    d_lo, d_hi = WIDTH_SCALE[0] * d_w, min(span_hi, WIDTH_SCALE[1] * d_w)
    if span_lo > d_hi or d_hi <= d_lo:
        return None
    k = min(HALF_ELLIPSE * q, 1.0)
    half = 0.5 * float(np.percentile(psi, 99.5) - np.percentile(psi, 0.5))
    mid = 0.5 * (lo + hi)
    ray = math.cos(mid) * e_m + math.sin(mid) * e_d
    side = lambda a: math.cos(a) * e_d - math.sin(a) * e_m  # c . side(a) >= 0: c's angle in the plane >= a
    off = r * k + d_hi * half
    bounds = (("centre", ray, d_lo, d_hi), ("centre", side(lo), 0.0, math.inf), ("centre", side(hi), -math.inf, 0.0),
              ("centre", n, -off, off), ("normal", e_d, -k, k), ("normal", e_m, -k, k))
    return BandBounds(bounds, (d_lo, d_hi), math.asin(k), n)


def explains(pixels: np.ndarray, box, lens, pose: CirclePose, rho: float, share: float = 0.95) -> bool:
    """Does the circle ``pose`` explain the band's mask (``pixels``, raw px (N, 2), in ``box``)?  ``share`` of
    the mask pixels lie within the wire's seen half width of its image (the circle drawn whole, through the
    lens: the arc's place on it is not the circle's), that is ``WIDTH_SCALE``'s upper end times rho f / depth,
    plus a pixel.  A circle a few mm farther or nearer along the line of sight images longer or shorter than the
    band, one tilted a few degrees opens into an ellipse round it: the check the band's loose bounds cannot
    make (needle-sim: tracks fed by whole arcs 8-15 mm off reached an edge-on stretch within every bound)."""
    x0, y0, x1, y1 = (int(v) for v in box)
    pad = 8
    h, w = y1 - y0 + 2 * pad + 1, x1 - x0 + 2 * pad + 1
    q = lens.project(pose.points(np.linspace(0.0, 2 * math.pi, 721)))
    if not np.isfinite(q).all():
        return False
    canvas = np.full((h, w), 255, np.uint8)
    pts = np.round((q - [x0 - pad, y0 - pad]) * 4).astype(np.int32)
    cv2.polylines(canvas, [pts], True, 0, 1, cv2.LINE_8, shift=2)
    dist = cv2.distanceTransform(canvas, cv2.DIST_L2, 3)
    p = np.asarray(pixels).astype(int)
    d = dist[p[:, 1] - (y0 - pad), p[:, 0] - (x0 - pad)]
    half = WIDTH_SCALE[1] * rho * float(lens.K[0, 0]) / float(np.linalg.norm(pose.center))
    return float(np.mean(d <= half + 1.0)) >= share


def covered_end(image: np.ndarray, pixels: np.ndarray, lens, s_min: float) -> float:
    """The larger share, over the band's two ends, of a disc just beyond the end (its radius the band's thinnest
    thickness, the wire's; 2 px past the end pixel, away from the band) that is colourless (saturation below
    ``s_min``, the segmentation's: neither tissue nor wire, an instrument) or beyond the image.  A band whose end
    meets such pixels may go on hidden there: it is then maybe only a piece of the needle, and a whole arc fitted
    to it has neither its plane nor its depth (needle-sim: bands ending at the gripper's jaw, 5-14 mm / 8-49 deg
    off at 4-10 times their stated variance).  The ends are the mask's extreme pixels along the band (angles in
    its plane through the camera centre); ``image`` BGR uint8."""
    rays = _rays(lens, pixels)
    _, _, Vt = np.linalg.svd(rays, full_matrices=False)
    n = Vt[2]
    mean = rays.mean(axis=0)
    e_m = mean - (mean @ n) * n
    e_m = e_m / np.linalg.norm(e_m)
    theta = np.arctan2(rays @ cross3(e_m, n), rays @ e_m)
    psi = np.arcsin(np.clip(rays @ n, -1.0, 1.0))
    radius = max(_thickness(theta, psi, float(lens.K[0, 0])), 2.0) if len(pixels) else 2.0
    if not math.isfinite(radius):
        radius = 2.0
    h, w = image.shape[:2]
    px = np.asarray(pixels, dtype=float)
    r = int(math.ceil(radius))
    yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
    disc = xx ** 2 + yy ** 2 <= radius ** 2
    xx, yy = xx[disc], yy[disc]
    worst = 0.0
    for k in (int(np.argmin(theta)), int(np.argmax(theta))):
        end = px[k]
        out = end - px[np.linalg.norm(px - end, axis=1) < 12.0].mean(axis=0)  # away from the band
        out = out / max(float(np.linalg.norm(out)), 1e-9)
        c = end + out * (radius + 2.0)
        X, Y = np.round(c[0] + xx).astype(int), np.round(c[1] + yy).astype(int)
        inside = (X >= 0) & (Y >= 0) & (X < w) & (Y < h)
        covered = float(np.count_nonzero(~inside))
        if inside.any():
            _, sat, _ = hsi(np.ascontiguousarray(image[Y[inside], X[inside]][None]))
            covered += float(np.count_nonzero(sat < s_min))
        worst = max(worst, covered / len(X))
    return worst


def widened(bp: BandPose) -> BandPose:
    """The band pose with its covariance widened for a band that may be a piece of the needle (``covered_end``):
    ``COVERED_ACROSS_M`` across the line of sight and ``COVERED_NORMAL`` about the normal added (in quadrature).
    Its pose is the same: only what it states of itself."""
    ray = bp.pose.center / np.linalg.norm(bp.pose.center)
    C = bp.covariance.copy()
    C[:3, :3] += COVERED_ACROSS_M ** 2 * (np.eye(3) - np.outer(ray, ray))
    C[3:, 3:] += COVERED_NORMAL ** 2 * np.eye(2)
    return replace(bp, covariance=C)


def prediction_cost(bp: BandPose, pred) -> float:
    """The squared Mahalanobis distance (5 dof) between the band pose and a track's prediction (a continuity
    ``Prediction``: pose and isotropic 1-sigmas), with both uncertainties added: the band pose agrees with
    the track when this is within the tracker's gate."""
    d = offset(bp, pred.pose)
    S = bp.covariance + np.diag([pred.sigma_m ** 2] * 3 + [pred.sigma_rad ** 2] * 2)
    return float(d @ np.linalg.solve(S, d))


def track_distance(bp: BandPose, pred) -> float:
    """The squared Mahalanobis distance (5 dof) between the band pose and a track's prediction (a continuity
    ``Prediction``) in their stated covariances added: the prediction's ``covariance`` (what the track's motion
    allows at its age, not the gate's capped sigmas) and the band pose's own (not ``widened``), its rotation block
    carried into the prediction's parameters (the small rotation about ``plane_basis`` of each one's normal).
    ValueError for a prediction stating no covariance (one no track made)."""
    Cp = pred.covariance
    if Cp is None:
        raise ValueError("the prediction states no covariance (no track made it)")
    n0, n1 = (p.normal / np.linalg.norm(p.normal) for p in (bp.pose, pred.pose))
    (u0, v0), (u1, v1) = plane_basis(n0), plane_basis(n1)
    J = np.eye(5)
    J[3:, 3:] = [[u1 @ u0, u1 @ v0], [v1 @ u0, v1 @ v0]]
    d = offset(pred, bp.pose)
    return float(d @ np.linalg.solve(Cp + J @ bp.covariance @ J.T, d))


def band_cost(bp: BandPose, other: BandPose) -> float:
    """The squared Mahalanobis distance (5 dof) between two band poses, both covariances added."""
    d = offset(bp, other.pose)
    return float(d @ np.linalg.solve(bp.covariance + other.covariance, d))


def fused(bp: BandPose, pred) -> tuple[CirclePose, np.ndarray]:
    """The band pose and a track's prediction fused (information-weighted, linearised about the band pose):
    the pose and its 5x5 covariance.  It starts the edge fit where the band fixed what the prediction did not
    (the band plane, the arc's place along the band) and the prediction what the band did not (the depth)."""
    P = np.diag([pred.sigma_m ** 2] * 3 + [pred.sigma_rad ** 2] * 2)
    C = np.linalg.inv(np.linalg.inv(bp.covariance) + np.linalg.inv(P))
    x = C @ np.linalg.solve(P, offset(bp, pred.pose))
    n0 = bp.pose.normal / np.linalg.norm(bp.pose.normal)
    u0, v0 = plane_basis(n0)
    a, b = x[3], x[4]
    t = math.hypot(a, b)
    n = math.cos(t) * n0 + (math.sin(t) / t if t > 1e-12 else 1.0) * (b * u0 - a * v0)
    return CirclePose(bp.pose.center + x[:3], n, bp.pose.radius), C


def _width_fits(sil: "_Silhouette", x: np.ndarray, thick: float, limit: float, low: float | None = None) -> bool:
    """The band's thinnest thickness ``thick`` (px) is within ``limit`` times the wire width (median px) the
    circle of search point ``x`` (1, 6) predicts, and at least ``low`` times it (1 / ``limit`` when None)."""
    ratio = thick / float(np.median(2 * sil.tube(sil.circles(x)[0])[1]))
    return (1 / limit if low is None else low) <= ratio <= limit


def _full(sil: "_Silhouette", theta: np.ndarray, psi: np.ndarray, rho: float, thick: float):
    """The full search: the starts on the turn grid (tilts and offset fitted to the band's profile, and at
    ``TILTS``), the best ``STARTS`` refined, the best one's tilt sign probed.  (best point (1, 6), its score, every
    evaluation and its score, None) or None without a start, or when the best start's wire is far from the band's width
    (beyond 1.25 ``MAX_WIDTH_RATIO``: the search would end refused, at ~50 ms; seed 3's partial views)."""
    lo, hi = np.percentile(theta, [0.5, 99.5])
    X = _starts(lo, hi, sil.radius, sil.arc)
    if any(sil.cut):
        f = float(sil.lens.K[0, 0])
        depths = [2 * rho * f / max(thick - 1.0, 1.0) * k for k in CUT_DEPTHS]  # (- 1: ``_thickness``'s pixel width)
        X = np.vstack([X, _cut_starts(lo, hi, sil.cut, depths, sil.radius, sil.arc)])
    if not len(X):
        return None
    X = np.vstack([_profile_fit(sil, X, theta, psi, rho), _tilted(X)])
    scores = sil.score(X)
    if not _width_fits(sil, X[int(np.argmin(scores))][None], thick, 1.25 * MAX_WIDTH_RATIO):
        return None
    seen_X, seen_s = [X], [scores]
    order = np.argsort(scores)[:STARTS]
    X, scores = _search(sil, X[order], scores[order], seen_X, seen_s)
    k = int(np.argmin(scores))
    probe = X[k:k + 1].copy()
    probe[:, 3:5] *= -1  # the tilts' sign, which the band's profile may hardly show
    seen_X.append(probe)
    seen_s.append(sil.score(probe))
    return X[k:k + 1], float(scores[k]), np.vstack(seen_X), np.concatenate(seen_s), None


def _tilted(X: np.ndarray) -> np.ndarray:
    """The starts ``X`` (B, 6) again at each pair of ``TILTS`` but the untilted one (8 B rows)."""
    pairs = np.array([(a, b) for a in TILTS for b in TILTS if a or b])
    out = np.repeat(X[None], len(pairs), axis=0)
    out[..., 3:5] = pairs[:, None, :]
    return out.reshape(-1, 6)


def _follow(sil: "_Silhouette", near: BandPose, theta: np.ndarray, psi: np.ndarray, rho: float):
    """The short search from the last frame's band pose (its turn, the centre re-placed on this band's
    extent, tilts and offset fitted to this band's profile): ``_full``'s result with the last pose's circles'
    spread, or None when the followed pose scores worse than ``FOLLOW_MARGIN`` beyond the last one (the band changed:
    the full search instead; a slow drift is caught by the full search every ``FOLLOW_MAX`` frames)."""
    last = sil.params(near.pose, near.middle)[0]
    lo, hi = np.percentile(theta, [0.5, 99.5])
    X = _starts(lo, hi, sil.radius, sil.arc, last[0] + np.radians([-4.0, 0.0, 4.0]))  # its turn, on this band
    if any(sil.cut):  # a cut band's extent is not its arc's: the last pose as it was is a start too
        X = np.vstack([X, last])
    if not len(X):
        return None
    X[:, 3:6] = last[3:6]
    X = _profile_fit(sil, X, theta, psi, rho, iterations=2)
    scores = sil.score(X)
    seen_X, seen_s = [X], [scores]
    k = int(np.argmin(scores))
    X, scores = _search(sil, X[k:k + 1], scores[k:k + 1], seen_X, seen_s, STEPS / 2, FOLLOW_ROUNDS)
    if not scores[0] <= near.score + FOLLOW_MARGIN:
        return None
    return X[:1], float(scores[0]), np.vstack(seen_X), np.concatenate(seen_s), near.spread


def _thickness(theta: np.ndarray, psi: np.ndarray, f: float, bin_px: float = 3.0) -> float:
    """The band's thickness (px) where it is thinnest: the 25th percentile over bins of ``bin_px`` along it
    (angle ``theta``) of the mask rays' spread across it (angle ``psi``), + 1 px (a pixel's own width)."""
    b = np.floor((theta - theta.min()) * f / bin_px).astype(int)
    order = np.argsort(b, kind="stable")
    b, psi = b[order], psi[order]
    starts = np.flatnonzero(np.r_[True, b[1:] != b[:-1]])
    counts = np.diff(np.r_[starts, len(b)])
    spread = (np.maximum.reduceat(psi, starts) - np.minimum.reduceat(psi, starts)) * f + 1.0
    spread = spread[counts >= 3]
    return float(np.percentile(spread, 25)) if len(spread) else math.nan


def _rays(lens, pixels: np.ndarray) -> np.ndarray:
    """Unit rays (N, 3) of raw pixels."""
    und = lens.undistort(np.asarray(pixels, dtype=float))
    K = lens.K
    xy = np.column_stack([(und[:, 0] - K[0, 2]) / K[0, 0], (und[:, 1] - K[1, 2]) / K[1, 1], np.ones(len(und))])
    return xy / np.linalg.norm(xy, axis=1, keepdims=True)


def _arc(turn, radius: float, arc: float) -> np.ndarray:
    """In-plane points (..., SAMPLES, 2) of the arc about the origin, centred on angle ``turn``."""
    phi = np.asarray(turn)[..., None] + arc * (np.linspace(0.0, 1.0, SAMPLES) - 0.5)
    return radius * np.stack([np.cos(phi), np.sin(phi)], axis=-1)


def _starts(lo: float, hi: float, radius: float, arc: float, turns: np.ndarray = TURNS) -> np.ndarray:
    """For each of the ``turns``, the in-plane centre (x, z) whose arc spans the band's angles [lo, hi]
    (middle and width), no tilt: the search's starts (B, 6) (turn, x, z, the two tilts, the offset)."""
    TURNS = np.asarray(turns, dtype=float)
    P = _arc(TURNS, radius, arc)  # (T, S, 2)
    mid, width = 0.5 * (lo + hi), hi - lo
    z = np.broadcast_to(DEPTHS[None, :], (len(TURNS), len(DEPTHS)))
    x = z * math.tan(mid)
    for _ in range(4):  # the arc's middle onto the band's (shift across)
        th = np.arctan2(x[..., None] + P[:, None, :, 0], z[..., None] + P[:, None, :, 1])
        x = x + (mid - 0.5 * (th.max(axis=2) + th.min(axis=2))) * np.hypot(x, z)
    th = np.arctan2(x[..., None] + P[:, None, :, 0], z[..., None] + P[:, None, :, 1])
    w = th.max(axis=2) - th.min(axis=2)  # (T, D): falls with depth
    out = []
    for t in range(len(TURNS)):
        k = np.nonzero((w[t, :-1] >= width) & (w[t, 1:] < width))[0]
        if not len(k):
            continue
        k = int(k[0])
        f = (w[t, k] - width) / max(w[t, k] - w[t, k + 1], 1e-12)
        out.append([TURNS[t], x[t, k] + f * (x[t, k + 1] - x[t, k]), z[t, k] + f * (z[t, k + 1] - z[t, k]),
                    0.0, 0.0, 0.0])
    return np.array(out).reshape(-1, 6)


def _cut_ends(pixels: np.ndarray, theta: np.ndarray, image_size: tuple[int, int]) -> tuple[bool, bool]:
    """Which of the band's two ends (low, high ``theta``) the image border cuts: mask pixels within ``CUT_PX`` of
    the border lying in that end's half of the band's extent."""
    w, h = image_size
    p = np.asarray(pixels, dtype=float)
    at = (p[:, 0] < CUT_PX) | (p[:, 1] < CUT_PX) | (p[:, 0] >= w - CUT_PX) | (p[:, 1] >= h - CUT_PX)
    if not at.any():
        return False, False
    mid = 0.5 * (float(theta.min()) + float(theta.max()))
    return bool((theta[at] < mid).any()), bool((theta[at] >= mid).any())


def _cut_starts(lo: float, hi: float, cut: tuple[bool, bool], depths, radius: float, arc: float,
                turns: np.ndarray = TURNS) -> np.ndarray:
    """For a band the border cuts at its low / high end (``cut``): for each of the ``turns`` and ``depths`` (m,
    along the band's middle ray) the in-plane centre whose arc ends at the band's other (inner) end and runs on
    past the cut one (kept when it covers the band), no tilt: more starts (B, 6) for ``_full``."""
    T = np.asarray(turns, dtype=float)
    P = _arc(T, radius, arc)  # (T, S, 2)
    out = []
    for z in depths:
        for inner, low in ((lo, True), (hi, False)):
            if not cut[1 if low else 0]:  # the arc runs past the high end when that one is cut (and vice versa)
                continue
            x = np.full(len(T), z * math.tan(inner))
            for _ in range(4):  # the arc's inner extreme onto the band's inner end
                th = np.arctan2(x[:, None] + P[..., 0], z + P[..., 1])
                x = x + (inner - (th.min(axis=1) if low else th.max(axis=1))) * np.hypot(x, z)
            th = np.arctan2(x[:, None] + P[..., 0], z + P[..., 1])
            covers = th.max(axis=1) >= hi if low else th.min(axis=1) <= lo
            for t in np.nonzero(covers & (z + P[..., 1] > 0).all(axis=1))[0]:
                out.append([T[t], x[t], z, 0.0, 0.0, 0.0])
    return np.array(out).reshape(-1, 6)


def _profile_fit(sil: "_Silhouette", X: np.ndarray, theta: np.ndarray, psi: np.ndarray, rho: float,
                 iterations: int = 4) -> np.ndarray:
    """Each start's two tilts and offset (X[:, 3:6]) fitted to the band's profile across its plane: the
    angle out of the band plane of each arc point against the mean of the mask rays' angles near it (in its
    ``PROFILE_BIN_PX`` bin along the band, within the wire's half width + 3 px across), Gauss-Newton with the
    targets re-taken each iteration (a folded band's two legs each attract their own points).  The tilts shape
    what the silhouette score sees (the band's hook and bow) but cost it a 6-dof search; here they are
    near-linear in the profile."""
    f = float(sil.lens.K[0, 0])
    lo = float(theta.min())
    b = np.floor((theta - lo) * f / PROFILE_BIN_PX).astype(int)
    order = np.argsort(b, kind="stable")
    b, ps_sorted = b[order], psi[order]
    nb = int(b[-1]) + 1
    first = np.searchsorted(b, np.arange(nb))
    rank = np.arange(len(b)) - first[b]
    table = np.full((nb, int(rank.max()) + 1), np.nan)  # each bin's rays' angles across the band
    table[b, rank] = ps_sorted
    X = X.copy()
    steps = np.array([1e-4, 1e-4, 1e-6])
    for _ in range(iterations):
        th, ps, dist = _profile(sil, X)
        k = np.floor((th - lo) * f / PROFILE_BIN_PX).astype(int)
        inside = (k >= 0) & (k < nb)
        vals = table[np.clip(k, 0, nb - 1)]  # (B, S, C)
        with np.errstate(invalid="ignore"):
            sel = (np.abs(vals - ps[..., None]) < (rho / dist + 3.0 / f)[..., None]) & inside[..., None]
        cnt = sel.sum(axis=2)
        target = np.where(cnt > 0, np.where(sel, vals, 0.0).sum(axis=2) / np.maximum(cnt, 1), ps)
        w = (cnt > 0).astype(float)
        r = (ps - target) * w  # (B, S)
        J = np.empty(r.shape + (3,))
        for i in range(3):
            Y = X.copy()
            Y[:, 3 + i] += steps[i]
            J[..., i] = (_profile(sil, Y)[1] - ps) * w / steps[i]
        A = np.einsum("bsi,bsj->bij", J, J) + 1e-12 * np.eye(3)
        g = np.einsum("bsi,bs->bi", J, r)
        X[:, 3:6] -= np.linalg.solve(A, g[..., None])[..., 0]
        X[:, 3:5] = np.clip(X[:, 3:5], -MAX_TILT, MAX_TILT)
    return X


def _profile(sil: "_Silhouette", X: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The arc points' angles along (B, S) and out of (B, S) the band plane, and their distances (B, S)."""
    P = sil.circles(X)[0]
    e_d, e_m, n = sil.frame.T
    dist = np.linalg.norm(P, axis=2)
    return np.arctan2(P @ e_d, P @ e_m), np.arcsin(np.clip((P @ n) / dist, -1.0, 1.0)), dist


def _search(sil: "_Silhouette", X: np.ndarray, scores: np.ndarray, seen_X: list, seen_s: list,
            first: np.ndarray = STEPS, rounds: int = ROUNDS):
    """A pattern search from each row of ``X``: each round every point's 12 neighbours (one step up and
    down in each parameter) are scored in one batch; a point moves to its best neighbour when that is better,
    else its steps halve (down to ``MIN_STEPS``).  Every evaluation is kept in ``seen_X`` / ``seen_s``."""
    X, scores = X.copy(), scores.copy()
    steps = np.tile(first, (len(X), 1))
    E = np.vstack([np.eye(6), -np.eye(6)])
    for _ in range(rounds):
        live = np.nonzero((steps >= MIN_STEPS - 1e-15).all(axis=1))[0]
        if not len(live):
            break
        Y = (X[live, None, :] + E[None] * steps[live, None, :]).reshape(-1, 6)
        s = sil.score(Y).reshape(len(live), 12)
        seen_X.append(Y)
        seen_s.append(s.ravel())
        j = np.argmin(s, axis=1)
        for a, i in enumerate(live):
            if s[a, j[a]] < scores[i]:
                X[i], scores[i] = Y[a * 12 + j[a]], s[a, j[a]]
            else:
                steps[i] /= 2
    return X, scores


def _spread(c0: np.ndarray, n0: np.ndarray, C: np.ndarray, N: np.ndarray) -> np.ndarray:
    """The 5x5 second moment of circles' (C, N) offsets from (c0, n0) (centre, the normal's turn about
    ``plane_basis(n0)``'s u, v; a normal as a line)."""
    u0, v0 = plane_basis(n0)
    N = np.where((N @ n0)[:, None] >= 0, N, -N)
    w = cross3(n0[None, :], N)  # the small rotation taking n0 to each normal: a u0 + b v0
    D = np.column_stack([C - c0, w @ u0, w @ v0])
    return D.T @ D / max(len(D), 1)


def _covariance(center: np.ndarray, spread: np.ndarray, tilt: float = TILT_BOUND) -> np.ndarray:
    """The pose's covariance: the circles' ``spread`` plus ``FLOOR``^2 (the normal's from ``tilt``, uniform within
    it, when larger than ``TILT_BOUND``) and ``DEPTH_REL`` of the distance along the line of sight."""
    floor = FLOOR.copy()
    floor[3:] = max(tilt, TILT_BOUND) / math.sqrt(3)
    out = spread + np.diag(floor ** 2)
    out[:3, :3] += DEPTH_REL ** 2 * np.outer(center, center)  # (|c| ray)(|c| ray)^T
    return out


def _tilt_limit(q: float) -> float:
    """The largest tilt (rad) of the needle's plane from the band plane that a band whose rays' singular-value ratio
    is ``q`` allows: its ellipse's axis ratio is at most ``HALF_ELLIPSE`` q (``band_bounds``'s bound), the sine of
    the tilt."""
    return math.asin(min(HALF_ELLIPSE * q, 1.0))


class _Silhouette:
    """The mask over its box and the score of circles in the band plane ``frame`` against it."""

    def __init__(self, pixels: np.ndarray, box, lens, rho: float, radius: float, arc: float, frame: np.ndarray,
                 pad: int = 16, image_size: tuple[int, int] | None = None,
                 cut: tuple[bool, bool] = (False, False)) -> None:
        x0, y0, x1, y1 = (int(v) for v in box)
        self.x0, self.y0 = x0 - pad, y0 - pad
        mask = np.zeros((y1 - y0 + 2 * pad + 1, x1 - x0 + 2 * pad + 1), np.float32)
        p = np.asarray(pixels).astype(int)
        mask[p[:, 1] - self.y0, p[:, 0] - self.x0] = 1.0
        self.mask = mask
        self.area = float((mask > 0).sum())
        self.mask_ss = cv2.resize((mask > 0).astype(np.uint8) * 255, (mask.shape[1] * SS, mask.shape[0] * SS),
                                  interpolation=cv2.INTER_NEAREST)
        self.lens, self.rho, self.radius, self.arc, self.frame = lens, rho, radius, arc, frame
        self.image_size = image_size  # (w, h): the tube beyond the image is unseen, not charged (a band it cuts)
        self.cut = cut  # the band's low / high end cut by the image border (``_cut_ends``)
        self.seen_ss = None
        if image_size is not None:  # the canvas's pixels inside the image
            X = np.arange(mask.shape[1] * SS) / SS + self.x0
            Y = np.arange(mask.shape[0] * SS) / SS + self.y0
            inside = ((Y >= 0) & (Y < image_size[1]))[:, None] & ((X >= 0) & (X < image_size[0]))[None, :]
            self.seen_ss = inside.astype(np.uint8) * 255

    def circles(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The arcs' points (B, SAMPLES, 3), centres (B, 3) and normals (B, 3) of search points X (B, 6) =
        (turn, x, z, tilt toward the middle ray, tilt across it, offset): the normal the band plane's turned by
        the two tilts, the centre (x, z) in the band plane moved along its normal so that the arc's points lie
        about it on average, and by the offset (m)."""
        e_d, e_m, n = self.frame.T
        turn, cx, cz, ta, tb, cy = X.T
        N = n[None] + np.tan(ta)[:, None] * e_m[None] + np.tan(tb)[:, None] * e_d[None]
        N /= np.linalg.norm(N, axis=1, keepdims=True)
        u = e_d[None] - (N @ e_d)[:, None] * N
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        v = cross3(N, u)
        v = np.where((v @ e_m)[:, None] >= 0, v, -v)
        A = _arc(turn, self.radius, self.arc)  # (B, S, 2)
        c = cx[:, None] * e_d[None] + cz[:, None] * e_m[None]
        P = c[:, None, :] + A[..., 0:1] * u[:, None, :] + A[..., 1:2] * v[:, None, :]
        shift = cy - np.mean(P @ n, axis=1)
        return P + shift[:, None, None] * n, c + shift[:, None] * n, N

    def params(self, pose: CirclePose, middle: np.ndarray) -> np.ndarray:
        """The search point (1, 6) of a circle whose arc's middle lies along ``middle`` (the inverse of
        ``circles``, to first order in the offset)."""
        F = self.frame
        m, c, nn = F.T @ middle, F.T @ pose.center, F.T @ pose.normal
        if nn[2] < 0:
            nn = -nn
        x = np.array([[math.atan2(m[1], m[0]), c[0], c[1], math.atan2(nn[1], nn[2]), math.atan2(nn[0], nn[2]), 0.0]])
        x[0, 5] = c[2] - float(F[:, 2] @ self.circles(x)[1][0])
        return x

    def tube(self, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The image (B, S, 2; raw px) of arcs' centre-line points P (B, S, 3) and the wire's half width there
        (B, S; px): its diameter across its tangent and the line of sight, through the lens (the lens's local
        scale is 0.8-1.0 over the sim's image: left out, the depth came out up to 10 mm farther at its edge)."""
        B, S = P.shape[:2]
        across = cross3(np.gradient(P, axis=1), P)
        across *= self.rho / np.linalg.norm(across, axis=2, keepdims=True)
        q3 = self.lens.project(np.concatenate([P, P + across, P - across], axis=1).reshape(-1, 3))
        q3 = q3.reshape(B, 3 * S, 2)
        return q3[:, :S], 0.5 * np.linalg.norm(q3[:, S:2 * S] - q3[:, 2 * S:], axis=2)

    def score(self, X: np.ndarray) -> np.ndarray:
        """The score (B,) of search points X (B, 6): the share of the mask the circle's drawn tube leaves out
        (drawn at ``SS`` sub-pixels a pixel: a smoother score than at one), plus ``EXTRA`` times the
        tube's area off the mask (beyond the mask's box too) over the mask's area; inf for a circle reaching
        behind the camera."""
        P, _, _ = self.circles(X)
        B, S = P.shape[:2]
        bad = (P[..., 2] <= 1e-3).any(axis=1)
        Q, H = self.tube(np.where(bad[:, None, None], np.array([0.0, 0.0, 1.0]), P))
        Q = Q - [self.x0, self.y0]
        seg = np.linalg.norm(np.diff(Q, axis=1), axis=2) * (H[:, 1:] + H[:, :-1])  # each segment's area (px)
        h, w = self.mask.shape
        out_of_box = (Q[..., 0] < 0) | (Q[..., 1] < 0) | (Q[..., 0] >= w) | (Q[..., 1] >= h)
        seen = None
        if self.image_size is not None:  # a point beyond the image border is unseen: its segment not charged
            Qi = Q + [self.x0, self.y0]
            seen = (Qi[..., 0] >= 0) & (Qi[..., 1] >= 0) & (Qi[..., 0] < self.image_size[0]) & \
                (Qi[..., 1] < self.image_size[1])
        out = np.full(B, math.inf)
        canvas = np.zeros((h * SS, w * SS), np.uint8)
        both = np.empty_like(canvas)
        # the tube in CHUNKS pieces of one width each (a line a segment cost 4x as much; the width varies < 3 %
        # a piece)
        step = -(-S // CHUNKS)
        chunks = [np.arange(i, min(i + step + 1, S)) for i in range(0, S, step)]  # each to the next's first
        thick = np.maximum(1, np.round(2 * SS * np.column_stack([H[:, k].mean(axis=1) for k in chunks]))).astype(int)
        caps = np.maximum(1, np.round(SS * H[:, [0, S - 1]])).astype(int)
        PTS = np.round((Q + 0.5) * SS - 0.5).astype(np.int32)
        for b in np.nonzero(~bad & (np.abs(Q) < 1e4).all(axis=(1, 2)))[0]:
            canvas[:] = 0
            pts = PTS[b]
            for c, k in enumerate(chunks):
                cv2.polylines(canvas, [pts[k]], False, 255, int(thick[b, c]), cv2.LINE_8)
            for c, k in enumerate((0, S - 1)):
                cv2.circle(canvas, (int(pts[k, 0]), int(pts[k, 1])), int(caps[b, c]), 255, -1)
            cv2.bitwise_and(canvas, self.mask_ss, dst=both)
            on = cv2.countNonZero(both) / SS ** 2  # the drawn tube's area on the mask (px)
            if self.seen_ss is not None:  # only the tube's area inside the image is seen
                cv2.bitwise_and(canvas, self.seen_ss, dst=canvas)
            extra = cv2.countNonZero(canvas) / SS ** 2 - on
            o = out_of_box[b] & seen[b] if seen is not None else out_of_box[b]
            if o.any():  # drawn beyond the box: off the mask
                extra += float(seg[b][o[1:] | o[:-1]].sum())
            out[b] = ((self.area - on) + EXTRA * extra) / max(self.area, 1.0)
        return out
