"""Ours: a short arc of the needle posed from the image alone, without its ellipse and without a prediction.

An arc the image border cuts (the needle entering or leaving the view) shows 50-130 deg of the circle; the conic
through such an arc is ill-conditioned (its closed-form circles were 5-225 mm off), and after the needle was out
of view the track's prediction is stale (4-50 mm off).  The circle's radius is known and so is the wire's, which
makes the arc well posed up to the two-fold reading of a circle seen obliquely:

- the wire is measured across its centre line, independently of any pose (``wire_profile``): at each centre-line
  point both edges along the centre line's normal in the greenness image (the sub-pixel extrema of its
  derivative), which give the axis point (their middle) and the wire's apparent width (their separation);
- every plane normal of a grid (``NORMALS`` directions within ``MAX_TILT`` of the line of sight) is a plane
  hypothesis: the axis points' rays cut the plane n . X = 1 in a curve whose best circle (an algebraic fit, the
  radius free) scaled to the needle's radius gives the circle's centre and depth.  The image alone then scores it
  twice, through the arc's shape (the axis points' distances to that circle's image, px) and through its depth
  (the wire's apparent widths against the tube's at each point's depth: 2 rho f / Z, the learned tube radius);
- the best-scoring normals, a few degrees apart (the distinct minima of the family a short arc leaves open), are
  the starts of the wire's two-edge fit (``edges.edge_pose``, tube radius fixed: the width pins the depth); the
  converged circles, merged when they agree, are the arc's readings, ordered by their edge RMS.

Whether the image decides it (one reading clearly better than every other, or the only one) or a track must
pick the branch is the caller's (``tracking._border_poses``).

Cost (thread CPU, needle-sim seed 3's replay, load 1-5): the wire profile and plane family ~3 ms, each edge fit
~3 ms (3 rounds; 2 ms in 2).  Bounded by refining at most ``STARTS`` (3) starts in score order, stopping once the
caller's rule decides, and, while a border stretch continues, by starting from the last frame's readings (in
``PREVIOUS_ROUNDS``): a reading call median 13 ms, max 19 ms (it was 25 / 39 ms with 6 starts of 3 rounds); a
frame cut by the border median 15 ms, max 22 ms (27 / 60 ms; 16 / 26 ms with a lone reading's mirror fitted too,
``tracking._border_poses``): still up to ~3/4 of a 30 fps frame.

Written by hand: no library fits a circle of known radius to a perspective arc and a tube's width profile.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from surgapp.vision.circle_pose import CirclePose, normal_angle
from surgapp_needle_ar.arc_angles import eccentric_anomalies, largest_gap
from surgapp_needle_ar.edges import MIN_EDGE_STEP, EdgeImage, derivative_peaks, edge_pose

MAX_TILT = math.radians(84.0)  # plane normals searched: within this of the line of sight (b/a >= 0.1)
NORMALS = 900  # ... this many (a Fibonacci spiral: ~2.4 deg apart)
PROFILE_PX = 1.2  # the wire profile is searched to this multiple of the mask's median width each side of the axis
MIN_STEP = MIN_EDGE_STEP  # an edge's greenness derivative must reach this (grey levels per px), as in ``edges``
WIDTH_SIGMA = 0.08  # the wire's measured width against a plane's prediction: its log ratio's 1-sigma (blur, the
# mask's threshold; the edges of a whole arc fit within 3-5 % of its learned width)
CENTRE_SIGMA_PX = 0.5  # the axis points' distances to a plane's circle image: their 1-sigma
STARTS = 3  # distinct minima of the plane family refined on the edges (in score order: 6 cost 2x for the same shares)
DISTINCT = math.radians(8.0)  # ... at least this far apart in normal
SAME_MM, SAME_DEG = 1.5, 5.0  # two refined readings closer than this are one
PREVIOUS_ROUNDS = 2  # the last frame's readings are refined in this many rounds (they start a few px off)


@dataclass(frozen=True)
class WireProfile:
    """The wire measured across its centre line: axis points (undistorted px, (M, 2)) and apparent widths
    (undistorted px, (M,)), in order along the arc."""

    points: np.ndarray
    widths: np.ndarray


@dataclass(frozen=True)
class ArcReading:
    """One reading of the arc: the circle refined on the wire's edges, its edge RMS (px) and the plane family's
    score of its start (lower is better; nan: started from the last frame's reading)."""

    pose: CirclePose
    rms_px: float
    score: float


def wire_profile(green: EdgeImage, lens, fit, mask_width_px: float) -> WireProfile | None:
    """Both edges of the wire along the normals of ``fit``'s centre line (undistorted px), wherever both are found
    (a greenness step of at least ``MIN_STEP`` on each side within ``PROFILE_PX`` mask widths of the axis): the
    axis point between them and their separation.  None when fewer than 8 points are measured.  The profile is
    sampled in undistorted pixels (mapped into the raw frame through the lens), so the widths are the pinhole
    camera's."""
    pts = np.asarray(fit.points, dtype=float)
    if len(pts) < 8:
        return None
    order = np.argsort(eccentric_anomalies(fit.ellipse, pts))  # along the arc, from after its largest gap
    g = largest_gap(eccentric_anomalies(fit.ellipse, pts)[order])
    order = np.concatenate([order[g + 1:], order[:g + 1]])
    p = pts[order]
    t = np.gradient(p, axis=0)
    t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-9)
    n = np.column_stack([-t[:, 1], t[:, 0]])
    w = float(mask_width_px)
    half = PROFILE_PX * (max(w, 3.0) if math.isfinite(w) else 3.0)  # (nan: no widths measured)
    ts = np.arange(-half, half + 1e-9, 0.5)
    samples = p[:, None, :] + ts[None, :, None] * n[:, None, :]  # (M, T, 2) undistorted px
    raw = lens.distort_px(samples.reshape(-1, 2)).reshape(len(p), len(ts), 2)
    prof = cv2.remap(green.values, (raw[..., 0] - green.x0).astype(np.float32),
                     (raw[..., 1] - green.y0).astype(np.float32), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_CONSTANT, borderValue=float("nan")).astype(np.float64)
    d = np.diff(prof, axis=1) / 0.5  # per undistorted px, at ts[:-1] + 0.25
    mid = len(ts) // 2
    rise, fall = _peak(d[:, :mid], ts[:mid] + 0.25), _peak(-d[:, mid:], ts[mid:-1] + 0.25)
    ok = np.isfinite(rise) & np.isfinite(fall)
    if ok.sum() < 8:
        return None
    axis = p + (0.5 * (rise + fall))[:, None] * n
    return WireProfile(axis[ok], (fall - rise)[ok])


def _peak(d: np.ndarray, ts: np.ndarray) -> np.ndarray:
    """Per row, the sub-pixel position (in ``ts``) of the derivative's maximum; nan where it is at the row's end,
    below ``MIN_STEP`` or next to a missing sample."""
    jj, off, ok = derivative_peaks(np.where(np.isnan(d), -np.inf, d), MIN_STEP)  # (``edges``' peak)
    out = ts[jj] + np.clip(off, -0.5, 0.5) * (ts[1] - ts[0])
    return np.where(ok, out, np.nan)


def _spiral(n: int, max_tilt: float) -> np.ndarray:
    """``n`` unit vectors within ``max_tilt`` of +z, evenly spread (a Fibonacci spiral on the spherical cap)."""
    i = np.arange(n) + 0.5
    z = 1.0 - (1.0 - math.cos(max_tilt)) * i / n
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    r = np.sqrt(1.0 - z * z)
    return np.column_stack([r * np.cos(phi), r * np.sin(phi), z])


_GRID = _spiral(NORMALS, MAX_TILT)
_GRID_U = np.cross(_GRID, np.array([0.0, 1.0, 0.0]))  # each grid plane's in-plane axes (the grid is fixed: once, not
_GRID_U /= np.linalg.norm(_GRID_U, axis=1, keepdims=True)  # every call; row by row the same values)
_GRID_V = np.cross(_GRID, _GRID_U)


def plane_family(profile: WireProfile, K: np.ndarray, radius: float, rho: float
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For every normal of the grid whose plane all the axis rays meet in front of the camera: the circle (centre
    (G, 3) m, normal (G, 3) toward the camera) the plane's best circle scaled to ``radius`` gives, and its score
    (G,): the axis points' squared distances to the circle (in-plane, as px at each point's depth) over
    ``CENTRE_SIGMA_PX`` plus the widths' squared log ratios to the tube's (2 ``rho`` f / Z) over ``WIDTH_SIGMA``,
    each averaged over the points.  The algebraic fit's normal equations are summed point by point in the points'
    order from (M, G) arrays: the bits of the einsum over (G, M, 3) x (G, M, 3) they replace (a sum over a leading
    axis accumulates in order, as that einsum did), at a third of its cost."""
    Kinv = np.linalg.inv(np.asarray(K, dtype=float))
    f = float(math.sqrt(K[0, 0] * K[1, 1]))
    rays = np.column_stack([profile.points, np.ones(len(profile.points))]) @ Kinv.T  # (M, 3), z = 1
    rn = rays @ _GRID.T  # (M, G)
    front = np.all(rn > 1e-3, axis=0)
    N, rn = _GRID[front], rn[:, front]
    X = rays[None, :, :] / rn.T[:, :, None]  # (G, M, 3) on the planes N . X = 1
    U, V = _GRID_U[front], _GRID_V[front]
    x, y = np.einsum("gmk,gk->gm", X, U), np.einsum("gmk,gk->gm", X, V)
    # the rows (2x, 2y, 1) against x^2 + y^2: A^T A and A^T b, each a sum over the points (axis 0 of (M, G) arrays)
    x2, y2 = np.ascontiguousarray((2 * x).T), np.ascontiguousarray((2 * y).T)
    q = np.ascontiguousarray((x * x + y * y).T)
    ata, atb = np.empty((len(N), 3, 3)), np.empty((len(N), 3, 1))
    ata[:, 0, 0], ata[:, 1, 1] = np.add.reduce(x2 * x2, axis=0), np.add.reduce(y2 * y2, axis=0)
    ata[:, 0, 1] = ata[:, 1, 0] = np.add.reduce(x2 * y2, axis=0)
    ata[:, 0, 2] = ata[:, 2, 0] = np.add.reduce(x2, axis=0)
    ata[:, 1, 2] = ata[:, 2, 1] = np.add.reduce(y2, axis=0)
    ata[:, 2, 2] = float(x.shape[1])
    atb[:, 0, 0], atb[:, 1, 0], atb[:, 2, 0] = (np.add.reduce(x2 * q, axis=0), np.add.reduce(y2 * q, axis=0),
                                                np.add.reduce(q, axis=0))
    try:
        sol = np.linalg.solve(ata, atb)
    except np.linalg.LinAlgError:  # coincident or collinear axis points (a straight stub): some planes' systems
        sol = np.linalg.pinv(ata) @ atb  # are singular; their least-norm circles score as any other (no traceback)
    a, b, c = sol[:, 0, 0], sol[:, 1, 0], sol[:, 2, 0]
    r2 = c + a * a + b * b
    r = np.sqrt(np.maximum(r2, 1e-30))
    scale = radius / r  # the plane's distance for a circle of the needle's radius
    z = X[:, :, 2] * scale[:, None]  # the points' depths (m)
    shape = (np.hypot(x - a[:, None], y - b[:, None]) - r[:, None]) * scale[:, None] * f / z / CENTRE_SIGMA_PX
    width = np.log(profile.widths[None, :] * z / (2.0 * rho * f)) / WIDTH_SIGMA
    score = np.mean(shape * shape, axis=1) + np.mean(width * width, axis=1)
    score = np.where(r2 > 0, score, np.inf)
    centres = scale[:, None] * (a[:, None] * U + b[:, None] * V + N)
    return centres, -N, score


def readings(green: EdgeImage, fit, lens, needle, rho: float, mask_width_px: float, *,
             previous: tuple[CirclePose, ...] = (), decides=None, profile: WireProfile | None = None
             ) -> list[ArcReading]:
    """The arc's readings from the image alone, best edge RMS first (empty when the wire is not measured): the
    plane family's ``STARTS`` best distinct minima (in score order) refined on the wire's two edges (tube radius
    ``rho`` fixed), readings within ``SAME_MM`` / ``SAME_DEG`` merged (the better kept).

    Bounded (the cost above): ``previous`` (the last frame's readings, while a border stretch continues) are
    refined first, in ``PREVIOUS_ROUNDS`` rounds, and when ``decides`` (the caller's rule, called on the readings
    so far) holds for two or more of them the family is not searched; the family's starts stop as soon as
    ``decides`` holds for two or more readings.  ``profile``: the wire's profile (``wire_profile``) when the caller
    measured it already (measured here otherwise)."""
    out: list[ArcReading] = []

    def add(ef, score: float) -> bool:
        if ef is not None:
            new = ArcReading(ef.pose, float(ef.rms_px), score)
            dup = [k for k, o in enumerate(out) if same(o.pose, new.pose)]
            if not dup:
                out.append(new)
            elif new.rms_px < out[dup[0]].rms_px:
                out[dup[0]] = new
            out.sort(key=lambda o: o.rms_px)
        return decides is not None and len(out) >= 2 and bool(decides(out))

    for p in previous:
        if add(edge_pose(green, fit, p, lens, needle, rho=rho, rounds=PREVIOUS_ROUNDS), math.nan):
            return out
    if profile is None:
        profile = wire_profile(green, lens, fit, mask_width_px)
    if profile is None:
        return out
    centres, normals, score = plane_family(profile, lens.K, needle.radius, rho)
    starts: list[int] = []
    for g in np.argsort(score):
        if not np.isfinite(score[g]) or len(starts) >= STARTS:
            break
        if all(normal_angle(normals[g], normals[k]) > DISTINCT for k in starts):
            starts.append(int(g))
    for g in starts:
        ef = edge_pose(green, fit, CirclePose(centres[g], normals[g], needle.radius), lens, needle, rho=rho)
        if add(ef, float(score[g])):
            break
    return out


def same(p: CirclePose, q: CirclePose) -> bool:
    """Two readings are one (within ``SAME_MM`` / ``SAME_DEG``)."""
    return np.linalg.norm(p.center - q.center) <= SAME_MM / 1e3 and \
        math.degrees(normal_angle(p.normal, q.normal)) <= SAME_DEG
