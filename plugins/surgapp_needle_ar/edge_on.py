"""Ours: a pose for the needle seen nearly edge-on (the paper's degenerate state), with its uncertainty.

When the needle's plane nearly contains the camera centre its image is a thin band: the centre-line ellipse
wraps round the band (its "arc" is longer than the needle's) and no closed form applies.  The pose is still
measurable, with a larger uncertainty: the plane through the camera and the imaged band fixes the normal
well, the band's ends fix where the arc lies in that plane, and the wire's apparent width (the tube radius
learned on whole arcs) and the band's length (known radius and arc angle) fix the depth, weakly.  So the
circle (5 dof, radius and tube radius known) is fitted to the wire's two outline edges (``edges.fit_edges``)
from the track's constant-velocity prediction, with that prediction as a Gaussian prior: a MAP estimate in
which the image decides the directions it observes and the prior the weak ones (a free fit without the prior
found minima 4-15 mm apart at equal cost).  The covariance is the inverse Gauss-Newton information of the
same cost (edge offsets over the sigma the final pass weighed them with, plus the prior terms) at the minimum; the image's own
information (the same without the prior) gives the image-only estimate and covariance a filter fuses (the
prior is then not counted twice), and decides whether the image fixed the plane and the depth at all.

Where the band is seen: the predicted circle sampled every 2 degrees, kept where its image lies near the
mask, the longest run of such angles (the needle's arc; the circle's other half projects elsewhere while the
band is not a line), after moving the prediction across its line of sight so that its circle's image lies
on the band best (a chamfer search over image shifts: the prediction's lateral error).  Angles whose edges
the arc hides itself (seen side-on, the needle's near leg in front of its far one) are left out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from surgapp.vision.circle_pose import CirclePose, plane_basis
from surgapp_needle_ar.edges import EdgeFit, EdgeImage, fit_edges, outline
from surgapp_needle_ar.refine import prior_residuals, prior_terms, turned_normals

STEP = math.radians(2.0)  # the predicted circle's sampling (rad)
ON_MASK_PX = 3.0  # a sample within this of a mask pixel lies on the band
END_SAMPLES = 3  # samples left out at each end of the run (the end caps: 6 deg; the cap is rho / r = 3.4 deg)
MIN_RUN = math.radians(60.0)  # fewer degrees of the circle on the band: no edge-on pose
GATE = 25.0  # ... and end within 5 sigma of the prediction (squared normalised distance, as the tracker's gate)
MAX_EDGE_RMS_PX = 0.6  # the edges must lie this close to the fitted outline (RMS)
# the normal's image-only 1-sigma must be below this (see edge_on_pose); chosen on needle-sim seeds 3 / 7 / 11 only
# (0.8-1.0 deg tried there), not checked on another renderer or real footage
MAX_SIGMA_NORMAL = math.radians(0.5)
SIGMA_PX = 0.5  # the edge offsets' sigma (px) in the first pass's cost; the second pass's (and the covariance's)
SIGMA_FLOOR_PX = 0.3  # is the first pass's edge RMS, at least this (px)
RHO_SIGMA = 0.03  # the tube radius's relative uncertainty (the learned width vs a side view's: shading at the
# grazing limb; set from needle-sim's side views only, which came out 1-3 % narrower, i.e. 1-2 mm farther, than
# whole arcs show: this renderer's limb shading, not measured on real footage)
LOOSE = np.array([0.05, 0.05, 0.05, 1.0, 1.0])  # an unobserved direction's sigma without a prior (m, rad)
# what the pose reports (``EdgeOnFit.stated_covariance``) adds these 1-sigmas (m, rad) of what the edges' count
# does not average down: the calibration's and the renderer's systematic edge errors, common to every edge point
# (without them the posterior's tightest direction, the centre across the band plane turned with the normal, was
# stated at ~2 um; needle-sim seeds 3 / 11: kept poses 0.1-0.8 mm / 0.02-0.8 deg off, none within the stated 95 %
# ellipsoid, with these most of them; not the guesses 9-11 deg off)
MODEL_FLOOR = np.array([2e-4, 2e-4, 2e-4, math.radians(0.5), math.radians(0.5)])
FD = np.array([1e-6, 1e-6, 1e-6, 1e-5, 1e-5])  # the covariance's finite-difference steps (m, rad)


@dataclass(frozen=True)
class EdgeOnFit:
    """The edge-on needle's pose, its covariance (5x5: centre m, then the normal's small rotation rad about
    the fitted normal's ``plane_basis`` u, v axes), the edges' fit and the arc of the circle seen (rad, in
    the fit's basis)."""

    pose: CirclePose
    covariance: np.ndarray
    edges: EdgeFit
    span_rad: float
    image_covariance: np.ndarray  # the same from the edges alone (no prior; ``LOOSE`` where they say nothing)
    image_pose: CirclePose  # the edges' own estimate (the MAP with the prior's pull taken out): what a filter fuses
    depth_from_image: bool  # the image-only depth sigma is within the prediction's (else the depth is the prior's)

    @property
    def stated_covariance(self) -> np.ndarray:
        """The covariance a caller reports: ``covariance`` plus ``MODEL_FLOOR``^2 (the fit's own is the edges'
        random scatter only; the track fuses ``image_covariance`` as before)."""
        return self.covariance + np.diag(MODEL_FLOOR ** 2)

    @property
    def image_sigma_depth_m(self) -> float:
        """1-sigma of the centre along its line of sight from the edges alone."""
        return depth_sigma(self.image_covariance, self.pose.center)

    @property
    def image_sigma_normal_rad(self) -> float:
        """1-sigma of the normal's direction from the edges alone."""
        return float(math.sqrt(max(np.trace(self.image_covariance[3:, 3:]), 0.0)))

    @property
    def sigma_depth_m(self) -> float:
        """1-sigma of the centre along its line of sight."""
        return depth_sigma(self.covariance, self.pose.center)

    @property
    def sigma_center_m(self) -> float:
        """1-sigma of the centre's position (the root of the centre block's trace)."""
        return float(math.sqrt(max(np.trace(self.covariance[:3, :3]), 0.0)))

    @property
    def sigma_normal_rad(self) -> float:
        """1-sigma of the normal's direction (the root of the rotation block's trace)."""
        return float(math.sqrt(max(np.trace(self.covariance[3:, 3:]), 0.0)))


def edge_on_pose(green: EdgeImage, pixels: np.ndarray, box, lens, needle, prior, rho: float) -> EdgeOnFit | None:
    """The MAP circle of a nearly edge-on needle: ``prior`` (a continuity Prediction: pose and sigmas) refined
    on the wire's edges seen in ``green`` along the part of the predicted circle lying on the mask's
    ``pixels`` (raw px, (N, 2); ``box`` their bounding box), tube radius ``rho`` (m).  None when too little of
    the circle lies on the band, the edges are not found, fit worse than ``MAX_EDGE_RMS_PX``, end beyond
    ``GATE`` of the prediction, or leave the normal's image-only sigma above ``MAX_SIGMA_NORMAL`` (the image
    did not fix the plane): where the needle folds over itself (most edges hidden) the normal is the prior's
    and the pose a guess (needle-sim: such fits 4-8 mm off at a stated 1.2-5.7 deg).  ``depth_from_image``
    is False when the edges' own depth sigma exceeds the prediction's (the depth is the prior's: a caller
    reports such a pose as predicted, not measured).  Starting the
    fit also from the closed form's circles (the lower edge RMS winning) was tried: far-off circles fit the
    edges as well (the depth ambiguity), seed 7's edge-on poses went 4 -> 7 mm."""
    band = Band.of(pixels, box)
    start = band.align(CirclePose(prior.pose.center, prior.pose.normal, needle.radius), lens)
    fit, sigma = None, SIGMA_PX
    for search, rounds in ((8.0, 3), (4.0, 2)):  # edges searched within 8, 4, 2 px; then again from that fit
        if fit is not None:
            sigma = max(fit[0].rms_px, SIGMA_FLOOR_PX)  # the edges' own scatter, in the cost and its covariance
        fit = _fit_from(green, band, lens, needle, prior, rho, start, search, rounds, sigma)
        if fit is None:
            return None
        start = fit[0].pose
    ef, ref, span = fit
    post, image = covariance(ef, lens.K, rho, ref, prior, sigma), covariance(ef, lens.K, rho, ref, sigma_px=sigma)
    pose_img = image_estimate(ef.pose, post, image, prior)
    depth_ok = depth_sigma(image, ef.pose.center) <= prior.sigma_m
    out = EdgeOnFit(ef.pose, post, ef, span, image, pose_img, depth_ok)
    return out if out.image_sigma_normal_rad <= MAX_SIGMA_NORMAL else None


def largest_sigma(block: np.ndarray, floor: float = 0.0) -> float:
    """The largest 1-sigma of a covariance block (the root of its largest eigenvalue, at least ``floor``)."""
    return float(math.sqrt(max(float(np.linalg.eigvalsh(block)[-1]), floor)))


def depth_sigma(covariance: np.ndarray, center: np.ndarray) -> float:
    """1-sigma (m) of a circle's centre along its line of sight, from its 5x5 covariance."""
    ray = center / np.linalg.norm(center)
    return float(math.sqrt(max(ray @ covariance[:3, :3] @ ray, 0.0)))


def image_estimate(pose: CirclePose, posterior: np.ndarray, image: np.ndarray, prior) -> CirclePose:
    """The edges' own estimate behind the MAP ``pose``: with I_p the prior's information (the posterior's
    minus the image's, in ``covariance``'s 5 parameters about the pose), x_img = x_map + C_img I_p (x_map -
    x_pred); fused with ``image`` (C_img) by a filter whose prediction is ``prior`` it gives back the MAP
    (linearised), so the prior is counted once."""
    n0 = pose.normal / np.linalg.norm(pose.normal)
    u0, v0 = plane_basis(n0)
    info_prior = np.linalg.inv(posterior) - np.linalg.inv(image) + np.diag(1.0 / LOOSE ** 2)
    pn = prior.pose.normal if prior.pose.normal @ n0 >= 0 else -prior.pose.normal
    w = pn - (pn @ n0) * n0
    t = math.atan2(float(np.linalg.norm(w)), float(pn @ n0))
    w = w * (t / max(float(np.linalg.norm(w)), 1e-12))  # the rotation taking n0 to pn is a u0 + b v0 with
    x_pred = np.concatenate([prior.pose.center - pose.center, [-(w @ v0), w @ u0]])  # b u0 - a v0 = w
    dx = -image @ info_prior @ x_pred
    return CirclePose(pose.center + dx[:3], turned_normals(dx[None], n0, u0, v0)[0], pose.radius)


def _fit_from(green: EdgeImage, band: "Band", lens, needle, prior, rho: float, start: CirclePose,
              search_px: float, rounds: int, sigma_px: float) -> tuple[EdgeFit, np.ndarray, float] | None:
    """One pass of ``edge_on_pose`` from ``start``: the edge fit (``rounds`` of edges searched within
    ``search_px``, halved each round; the offsets' sigma ``sigma_px`` against the prior), the in-plane basis
    vector its angles use and the arc seen."""
    angles = band.seen_angles(start, lens, needle.arc)
    if angles is None:
        return None
    span = float(angles[-1] - angles[0])
    angles = angles[unoccluded(angles, start, lens.K, rho)]
    if len(angles) < 10:
        return None
    try:
        ef = fit_edges(green, lens, start, rho, angles, prior=prior, rounds=rounds, search_px=search_px,
                       sigma_px=sigma_px)
    except ValueError:
        return None
    if ef.rms_px > MAX_EDGE_RMS_PX or prior.cost(ef.pose) > GATE:
        return None
    return ef, plane_basis(start.normal)[0], span


@dataclass(frozen=True)
class Band:
    """The needle's mask as a distance map (px to the nearest mask pixel) over its box, from (x0, y0)."""

    dist: np.ndarray
    x0: int
    y0: int

    @staticmethod
    def of(pixels: np.ndarray, box, pad: int = 40) -> "Band":
        """The band of the mask's ``pixels`` (raw px, (N, 2)) within ``box`` (x0, y0, x1, y1) + ``pad``."""
        x0, y0, x1, y1 = (int(v) for v in box)
        x0, y0 = x0 - pad, y0 - pad
        mask = np.full((y1 - y0 + pad + 1, x1 - x0 + pad + 1), 255, np.uint8)
        p = np.asarray(pixels).astype(int)
        mask[p[:, 1] - y0, p[:, 0] - x0] = 0
        return Band(cv2.distanceTransform(mask, cv2.DIST_L2, 3), x0, y0)

    def distance(self, q: np.ndarray) -> np.ndarray:
        """The distance (px) from each image point (M, 2) to the mask (inf outside the map)."""
        finite = np.isfinite(q).all(axis=1)
        q = np.clip(np.where(finite[:, None], q, -1e6), -1e6, 1e6)  # behind the camera / far off: off the map
        ix, iy = np.round(q[:, 0]).astype(int) - self.x0, np.round(q[:, 1]).astype(int) - self.y0
        inside = finite & (ix >= 0) & (iy >= 0) & (ix < self.dist.shape[1]) & (iy < self.dist.shape[0])
        out = np.full(len(q), np.inf)
        out[inside] = self.dist[iy[inside], ix[inside]]
        return out

    def align(self, pose: CirclePose, lens, reach_px: float = 24.0, step_px: float = 2.0) -> CirclePose:
        """``pose`` moved across its line of sight so that most of its circle's image lies on the band (the
        image shift within ``reach_px`` putting the most samples within ``ON_MASK_PX``, the centroid of the
        best shifts): a prediction's lateral error, before the edges are searched within a few px."""
        q = lens.project(pose.points(np.arange(0.0, 2 * math.pi, STEP)))
        shifts = np.arange(-reach_px, reach_px + 1e-9, step_px)
        S = np.stack(np.meshgrid(shifts, shifts), axis=-1).reshape(-1, 2)
        on = (self.distance((q[None] + S[:, None]).reshape(-1, 2)) <= ON_MASK_PX).reshape(len(S), -1).sum(axis=1)
        best = S[on == on.max()].mean(axis=0)
        if on.max() == 0 or not best.any():
            return pose
        z = pose.center[2]
        K = np.asarray(lens.K, dtype=float)
        shift = np.array([best[0] * z / K[0, 0], best[1] * z / K[1, 1], 0.0])
        return CirclePose(pose.center + shift, pose.normal, pose.radius)

    def seen_angles(self, pose: CirclePose, lens, arc: float) -> np.ndarray | None:
        """``seen_angles`` on this band."""
        ang = np.arange(0.0, 2 * math.pi, STEP)
        on = self.distance(lens.project(pose.points(ang))) <= ON_MASK_PX
        return _longest_run(ang, on, arc)


def seen_angles(pixels: np.ndarray, box, pose: CirclePose, lens, arc: float) -> np.ndarray | None:
    """The angles (rad, ``plane_basis(pose.normal)``, increasing) of the longest run of the pose's circle
    whose image lies within ``ON_MASK_PX`` of a mask pixel (``pixels``, raw px (N, 2), in ``box``), at most
    ``arc`` + 20 degrees long (the middle of a longer run), ``END_SAMPLES`` left out at each end; None when
    the run is shorter than ``MIN_RUN``."""
    return Band.of(pixels, box).seen_angles(pose, lens, arc)


def _longest_run(ang: np.ndarray, on: np.ndarray, arc: float) -> np.ndarray | None:
    """``seen_angles``' run of ``on`` samples at angles ``ang`` (a full turn)."""
    if on.all():
        run = np.arange(len(ang))
    else:
        start = int(np.argmin(on))  # begin the scan on a sample off the band, so no run wraps round
        order = np.roll(np.arange(len(ang)), -start)
        best, cur = [], []
        for k in order:
            cur = cur + [k] if on[k] else []
            if len(cur) > len(best):
                best = cur
        run = np.array(best, dtype=int)
    limit = int(round((arc + math.radians(20.0)) / STEP)) + 1
    if len(run) > limit:
        cut = (len(run) - limit) // 2
        run = run[cut:cut + limit]
    run = run[END_SAMPLES:len(run) - END_SAMPLES]  # the wire's end caps: no side edges there
    if len(run) * STEP < MIN_RUN:
        return None
    return np.unwrap(ang[run])


def unoccluded(angles: np.ndarray, pose: CirclePose, K: np.ndarray, rho: float) -> np.ndarray:
    """Which ``angles`` (bool) of the pose's arc have edges the arc itself does not hide: seen side-on, the
    needle folds over itself (its near leg in front of its far one), and an edge behind the other leg is not
    where the outline model puts it.  Hidden: another part of the arc (more than 20 degrees away) nearer to
    the camera projects within a wire's width (+ 1 px) of this one."""
    P = pose.points(angles)
    h = P @ np.asarray(K, dtype=float).T
    q = h[:, :2] / h[:, 2:3]
    width = K[0, 0] * 2 * rho / P[:, 2]
    d = np.linalg.norm(q[:, None] - q[None], axis=2)
    apart = np.abs(angles[:, None] - angles[None]) > math.radians(20.0)
    nearer = P[None, :, 2] < P[:, None, 2]
    return ~np.any(apart & nearer & (d < width[:, None] + 1.0), axis=1)


def covariance(ef: EdgeFit, K: np.ndarray, rho: float, ref: np.ndarray, prior=None,
               sigma_px: float = SIGMA_PX) -> np.ndarray:
    """The pose's 5x5 covariance: the inverse of J^T J, J the Jacobian (forward differences about the fit)
    of the edge points' offsets along the outline's normals over ``sigma_px`` (the fit's own weight), of
    the tube radius's prior (``RHO_SIGMA``; the radius is then marginalised out: its error becomes depth) and,
    with a ``prior`` (a continuity Prediction), of its terms (``refine.prior_residuals``); without one, the
    directions the edges leave open get a variance of ``LOOSE``^2 instead of none.  ``ref``: the in-plane
    basis vector the fit's angles are measured from."""
    n0 = ef.pose.normal / np.linalg.norm(ef.pose.normal)
    u0, v0 = plane_basis(n0)
    sides = ef.sides
    m_hat = _offset_normals(ef.pose, rho, ef.angles, sides, ref, K)
    sigma = sigma_px
    terms = None if prior is None else prior_terms(prior.pose, n0, prior.sigma_m, prior.sigma_rad, 1.0)

    def residuals(X: np.ndarray) -> np.ndarray:  # (B, 6): centre, the normal's turn, the tube radius's log-scale
        N = turned_normals(X, n0, u0, v0)
        rows = []
        for x, n in zip(X, N):
            q = _outline_px(x[:3], n, ef.pose.radius, rho * math.exp(x[5]), ef.angles, sides, ref, K)
            rows.append(np.sum((ef.points - q) * m_hat, axis=1) / sigma)
        r = np.concatenate([np.array(rows), X[:, 5:6] / RHO_SIGMA], axis=1)
        return r if terms is None else np.concatenate([r, prior_residuals(X[:, :3], N, terms)], axis=1)

    x0 = np.concatenate([ef.pose.center, [0.0, 0.0, 0.0]])
    steps = np.append(FD, 1e-4)
    R = residuals(np.vstack([x0, x0 + np.diag(steps)]))
    J = ((R[1:] - R[0]) / steps[:, None]).T
    info = J.T @ J
    if prior is None:
        info[:5, :5] += np.diag(1.0 / LOOSE ** 2)
    return np.linalg.inv(info)[:5, :5]  # the tube radius marginalised out


def _outline_px(center: np.ndarray, normal: np.ndarray, radius: float, rho: float, angles: np.ndarray,
                sides: np.ndarray, ref: np.ndarray, K: np.ndarray) -> np.ndarray:
    """The pinhole image (M, 2) of each edge point's outline point (side +1: ``outline``'s index 0)."""
    Q, _ = outline(center[None], normal[None], radius, rho, angles, ref)
    pts = np.where((sides > 0)[:, None], Q[0, 0], Q[0, 1])
    h = pts @ K.T
    return h[:, :2] / h[:, 2:3]


def _offset_normals(pose: CirclePose, rho: float, angles: np.ndarray, sides: np.ndarray, ref: np.ndarray,
                    K: np.ndarray) -> np.ndarray:
    """Unit image directions (M, 2) across the wire at each edge point, from its opposite side to it."""
    this = _outline_px(pose.center, pose.normal, pose.radius, rho, angles, sides, ref, K)
    other = _outline_px(pose.center, pose.normal, pose.radius, rho, angles, -sides, ref, K)
    m = this - other
    return m / np.maximum(np.linalg.norm(m, axis=1, keepdims=True), 1e-12)
