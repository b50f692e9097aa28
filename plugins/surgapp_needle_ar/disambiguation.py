"""Which of the two circle poses is the needle (paper 003, "Needle tracking" and Fig. 5-7).

``paper``: the centre whose projection is nearest the ellipse centre; the normal from Zhang's planar
homography between five points of the needle model (tail, tip, centre and two virtual points on the arc)
and the image, falling back to the normal that continues the prior motion when the homography's scale
factors differ by more than ``lambda_ratio`` (lambda1 > 10 lambda2 or the reverse).

``ours``: how badly each candidate explains the image (``image_cost``) -- its back-projected arc must not be
longer than the needle's arc (the angle between the seen ends), the wire's apparent width along the arc must
fall off with the candidate's depth as 1/Z; ``continuity.TwoHypotheses`` accumulates these costs over frames
along both readings of the ambiguity.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import cv2
import numpy as np

from surgapp.vision.circle_pose import CirclePose, cross3, normal_angle, plane_basis, project_center
from surgapp_needle_ar.arc_angles import largest_gap, sorted_anomalies, unwrapped_span
from surgapp_needle_ar.ellipse import ArcFit, ellipse_angles, ellipse_point, median

#: The width profile's weight beside the arc's span: its log-likelihood ratio is overconfident (the mask is wider
#: over dark background than over the bright organ); measured on two seeds' frames, each cue alone picks the
#: right candidate in 88-99 % (span) / 86-100 % (width) of the frames, this weight 95 %.
WIDTH_WEIGHT = 0.2


@dataclass(frozen=True)
class NeedleGeometry:
    """The needle model (m, rad); ``grasp``: where the gripper holds it, as a fraction of the arc from the
    tail (0: no gripper cue); ``ring``: a coloured ring's place, the same way (0: none)."""

    radius: float
    wire: float
    arc: float
    grasp: float = 0.0
    ring: float = 0.0


@dataclass(frozen=True)
class Choice:
    """The chosen pose, how it was chosen ("homography", "motion", "image", "first") and the evidence."""

    pose: CirclePose
    index: int
    reason: str
    lambdas: tuple[float, float] = (math.nan, math.nan)
    costs: tuple[float, float] = (math.nan, math.nan)


# ---------------------------------------------------------------------------------------------- paper

def choose_paper(fit: ArcFit, poses: tuple[CirclePose, CirclePose], K: np.ndarray, needle: NeedleGeometry,
                 history: list[np.ndarray], *, lambda_ratio: float = 10.0) -> Choice:
    """The paper's choice: the centre by reprojection distance, the normal by the homography's lambda test."""
    d = [np.linalg.norm(project_center(p, K) - fit.ellipse.center) for p in poses]
    centre = poses[int(np.argmin(d))]
    n_h, lambdas = homography_normal(fit, centre, K, needle)
    reliable = n_h is not None and not (lambdas[0] > lambda_ratio * lambdas[1] or lambdas[1] > lambda_ratio * lambdas[0])
    if reliable:
        j, reason = int(np.argmin([normal_angle(p.normal, n_h) for p in poses])), "homography"
    elif len(history) >= 1:
        j, reason = _most_consistent(poses, history), "motion"
    else:
        j, reason = 0, "first"
    return Choice(CirclePose(centre.center, poses[j].normal, centre.radius), j, reason, lambdas)


def homography_normal(fit: ArcFit, centre: CirclePose, K: np.ndarray, needle: NeedleGeometry
                      ) -> tuple[np.ndarray | None, tuple[float, float]]:
    """The plane normal from the model-to-image homography (Zhang): r3 = r1 x r2 with r_i = lambda_i K^-1 h_i;
    also the two scale factors lambda_i = 1 / |K^-1 h_i|."""
    e = fit.ellipse
    psi_ends = ellipse_angles(e, fit.ends)[0]
    start = psi_ends[0]
    span = (psi_ends[1] - psi_ends[0]) % (2 * math.pi)
    virtual = ellipse_point(e, start + span * np.array([1 / 3, 2 / 3]))
    image = np.vstack([fit.ends[0], fit.ends[1], project_center(centre, K), virtual])
    a = needle.arc
    phi = np.array([-a / 2, a / 2, math.nan, -a / 2 + a / 3, -a / 2 + 2 * a / 3])
    model = np.column_stack([np.cos(phi), np.sin(phi)]) * needle.radius
    model[2] = 0.0
    H, _ = cv2.findHomography(model, image, 0)
    if H is None or not np.all(np.isfinite(H)):
        return None, (math.nan, math.nan)
    M = np.linalg.inv(K) @ H
    l1, l2 = 1.0 / np.linalg.norm(M[:, 0]), 1.0 / np.linalg.norm(M[:, 1])
    n = np.cross(M[:, 0] * l1, M[:, 1] * l2)
    return n / np.linalg.norm(n), (float(l1), float(l2))


def _most_consistent(poses: tuple[CirclePose, CirclePose], history: list[np.ndarray]) -> int:
    """The candidate nearest the normal predicted by continuing the last rotation of the normal."""
    n1 = history[-1]
    pred = n1
    if len(history) >= 2:
        n0 = history[-2] if history[-2] @ n1 >= 0 else -history[-2]
        axis = np.cross(n0, n1)
        s = np.linalg.norm(axis)
        if s > 1e-9:
            ang = math.atan2(s, n0 @ n1)
            k = axis / s
            pred = n1 * math.cos(ang) + np.cross(k, n1) * math.sin(ang) + k * (k @ n1) * (1 - math.cos(ang))
    return int(np.argmin([normal_angle(p.normal, pred) for p in poses]))


# ---------------------------------------------------------------------------------------------- ours

def image_cost(fit: ArcFit, pose: CirclePose, K: np.ndarray, needle: NeedleGeometry, project=None, *,
               extra: tuple[tuple[np.ndarray, float], ...] = (), whole: bool = True) -> float:
    """How badly a candidate explains the image: its arc longer than the needle's (and, for a ``whole`` arc,
    not as long), the wire's widths not following its projected diameter along the arc (through the lens model
    ``project`` when given), and the ``extra`` points seen ((undistorted px, fraction of the arc from the tail):
    the gripper's grasp, a ring) away from where the candidate puts them."""
    return float(image_costs(fit, (pose,), K, needle, project, extra=extra, whole=whole)[0])


def image_costs(fit: ArcFit, poses: tuple[CirclePose, ...], K: np.ndarray, needle: NeedleGeometry, project=None, *,
                extra: tuple[tuple[np.ndarray, float], ...] = (), whole: bool = True) -> np.ndarray:
    """``image_cost`` of each of ``poses`` (a frame's two candidates), the same values: their predicted widths in
    one batch (one lens projection of all their diameters' ends: the per-call costs, not the points', were most of
    it) and each extra point's rays once for all of them."""
    geometry = _seen_geometries(fit, poses, K, needle, project)
    out = np.empty(len(poses))
    for i, (pose, (X, widths)) in enumerate(zip(poses, geometry)):
        out[i] = _span_cost(X, pose, needle, whole, seen_angles(fit, pose, K)) + \
            WIDTH_WEIGHT * _width_cost(fit.widths, widths)
    if extra:
        # (summed as ``cost + sum(...)`` was: the extra points' costs first, from 0)
        out += sum((extra_point_costs(fit, poses, K, needle, px, f) for px, f in extra), np.zeros(len(poses)))
    return out


def width_scale(fit: ArcFit, pose: CirclePose, K: np.ndarray, needle: NeedleGeometry, project=None) -> float:
    """The seen wire's width over the width a pose predicts for the wire (median over the bins; nan without
    widths): near 1 for the right pose (0.75-1.25 on two seeds' sim frames: threshold and blur), off by the
    depth ratio for a circle at the wrong depth (the ill-conditioned ellipses of short or cut arcs)."""
    if len(fit.widths) < 6:
        return math.nan
    return float(median(fit.widths) / median(_seen_geometry(fit, pose, K, needle, project)[1]))


_SEEN = threading.local()  # per thread: ``_seen``'s memo, {geometry key: {"X": points, (wire, project): widths}}
_SEEN_KEEP = 4  # geometry keys remembered (a frame asks about its two candidates and the refined pose)


def _seen(fit: ArcFit, pose: CirclePose, K: np.ndarray) -> dict:
    """The memo entry of the centre line seen on a candidate: keyed by the values it depends on (the centre line's
    points, the circle, K, as bytes), so an entry can never be stale (a changed array is another key) and no
    identity is trusted; one memo per thread (trackers in other threads do not share it).  The arrays stored are
    read-only (a caller writing into one raises instead of corrupting the memo)."""
    K = np.asarray(K, dtype=float)
    key = (fit.points.tobytes(), np.asarray(pose.center, dtype=float).tobytes(),
           np.asarray(pose.normal, dtype=float).tobytes(), float(pose.radius), K.tobytes())
    return _remembered(_SEEN, key, lambda: {"X": _read_only(backproject(fit.points, pose, K))})


def _remembered(store: threading.local, key: tuple, make):
    """What ``make()`` gives for ``key``, made once and kept in this thread's memo ``store`` with the last
    ``_SEEN_KEEP`` keys (the oldest forgotten first)."""
    memo = getattr(store, "memo", None)
    if memo is None:
        memo = store.memo = {}
    value = memo.get(key)
    if value is None:
        if len(memo) >= _SEEN_KEEP:
            del memo[next(iter(memo))]  # the oldest
        value = memo[key] = make()
    return value


def _read_only(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


def _seen_geometry(fit: ArcFit, pose: CirclePose, K: np.ndarray, needle: NeedleGeometry, project
                   ) -> tuple[np.ndarray, np.ndarray]:
    """The centre line back-projected on a candidate and the wire widths it predicts there (``backproject``,
    ``predicted_widths``), remembered (``_seen``): a frame's chosen candidate is asked again by ``width_scale``."""
    return _seen_geometries(fit, (pose,), K, needle, project)[0]


def _seen_geometries(fit: ArcFit, poses: tuple[CirclePose, ...], K: np.ndarray, needle: NeedleGeometry, project
                     ) -> list[tuple[np.ndarray, np.ndarray]]:
    """``_seen_geometry`` of each of ``poses``, the widths not yet remembered computed in one batch."""
    entries = [_seen(fit, p, K) for p in poses]
    wkey = (float(needle.wire), project)
    todo = [i for i, e in enumerate(entries) if e.get(wkey) is None]
    if todo:
        widths = _predicted_widths(np.stack([entries[i]["X"] for i in todo]), [poses[i] for i in todo], needle,
                                   np.asarray(K, dtype=float), project)
        for i, w in zip(todo, widths):
            w.flags.writeable = False
            entries[i][wkey] = w
    return [(e["X"], e[wkey]) for e in entries]


def seen_points(fit: ArcFit, pose: CirclePose, K: np.ndarray) -> np.ndarray:
    """``backproject(fit.points, pose, K)`` (read-only), remembered (``_seen``): the edge refinement of the chosen
    candidate asks for the points its image cost back-projected."""
    return _seen(fit, pose, K)["X"]


def predicted_widths(X: np.ndarray, pose: CirclePose, needle: NeedleGeometry, K: np.ndarray, project=None
                     ) -> np.ndarray:
    """The wire's apparent width (px) at points X of the candidate's circle: the image of its diameter across
    the line of sight and the wire's tangent."""
    return _predicted_widths(np.asarray(X, dtype=float)[None], [pose], needle, np.asarray(K, dtype=float), project)[0]


def _predicted_widths(X: np.ndarray, poses: list[CirclePose], needle: NeedleGeometry, K: np.ndarray, project=None
                      ) -> np.ndarray:
    """``predicted_widths`` of B poses at their points X (B, n, 3): (B, n), each row the same values as its pose's
    alone (the same element-wise operations; the pinhole products, a BLAS call, one pose at a time)."""
    C = np.array([p.center for p in poses], dtype=float)[:, None, :]
    N = np.array([p.normal for p in poses], dtype=float)[:, None, :]
    tangent = cross3(N, X - C)
    across = cross3(tangent, X)
    across /= np.sqrt(np.add.reduce(across * across, axis=2, keepdims=True))  # (np.linalg.norm's arithmetic)
    half = 0.5 * needle.wire * across
    b, n = X.shape[:2]
    ab = np.empty((b, 2, n, 3))  # each pose's diameters' + ends, then its - ends
    np.add(X, half, out=ab[:, 0])
    np.subtract(X, half, out=ab[:, 1])
    if project is None:
        p = np.empty((b, 2 * n, 2))
        for k, rows in enumerate(ab.reshape(b, 2 * n, 3)):
            h = rows @ K.T
            p[k] = h[:, :2] / h[:, 2:]
    else:
        p = project(ab.reshape(-1, 3))
    p = p.reshape(b, 2, n, 2)
    g = p[:, 0] - p[:, 1]
    return np.sqrt(np.add.reduce(g * g, axis=2))


def backproject(points_px: np.ndarray, pose: CirclePose, K: np.ndarray) -> np.ndarray:
    """Camera-frame points (N, 3) where the rays of undistorted pixels meet the candidate's plane."""
    rays = _rays(points_px, K)
    t = (pose.normal @ pose.center) / (rays @ pose.normal)
    return rays * t[:, None]


_RAYS = threading.local()  # per thread: ``_rays``' memo, {(points, K) as bytes: rays}, the last ``_SEEN_KEEP``


def _rays(points_px: np.ndarray, K: np.ndarray) -> np.ndarray:
    """The rays (N, 3, z = 1) of undistorted pixels, read-only, remembered by value as ``_seen``'s entries are: a frame
    back-projects its centre line on both candidates and the refined pose, its ends and grasp on both candidates."""
    pts = np.asarray(points_px, dtype=float)
    K = np.asarray(K, dtype=float)

    def make() -> np.ndarray:
        h = np.empty((len(pts), 3))
        h[:, :2], h[:, 2] = pts, 1.0
        return _read_only(h @ k_inverse(K).T)
    return _remembered(_RAYS, (pts.shape, pts.tobytes(), K.tobytes()), make)


_KINV = threading.local()  # per thread: ``k_inverse``'s last answer and the K it inverted (as bytes)


def k_inverse(K: np.ndarray) -> np.ndarray:
    """The inverse of a camera matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]] in closed form (``np.linalg.inv``
    costs ~40 us a call, and the candidates' costs call it a dozen times a frame); any other 3x3 by inv.  Read-only,
    the last one remembered by K's value (a tracker's K is fixed)."""
    K = np.asarray(K, dtype=float)
    key = (K.shape, K.tobytes())
    last = getattr(_KINV, "last", None)
    if last is not None and last[0] == key:
        return last[1]
    if K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
        out = np.linalg.inv(K)
    else:
        fx, s, cx, fy, cy = K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]
        out = np.array([[1 / fx, -s / (fx * fy), (s * cy - cx * fy) / (fx * fy)], [0.0, 1 / fy, -cy / fy],
                        [0.0, 0.0, 1.0]])
    out.flags.writeable = False
    _KINV.last = (key, out)
    return out


def arc_angles(X: np.ndarray, pose: CirclePose) -> np.ndarray:
    """Angles (rad) of points about the circle's centre in its plane, unwrapped in the points' order."""
    u, v = plane_basis(pose.normal)
    d = X - pose.center
    return np.unwrap(np.arctan2(d @ v, d @ u))


def seen_arc(fit: ArcFit, pose: CirclePose, K: np.ndarray) -> float:
    """The angle (rad) the seen centre line covers on a candidate's circle (its points back-projected on it)."""
    return _arc_span(seen_points(fit, pose, K), pose, seen_angles(fit, pose, K))


def seen_angles(fit: ArcFit, pose: CirclePose, K: np.ndarray) -> np.ndarray:
    """The sorted angles (``_plane_angles``) of the centre line seen on a candidate, read-only, remembered with its
    points (``_seen``): the candidate's image cost and the edge refinement of the chosen one both ask."""
    entry = _seen(fit, pose, K)
    a = entry.get("angles")
    if a is None:
        a = entry["angles"] = _plane_angles(entry["X"], pose)
        a.sort()
        a.flags.writeable = False
    return a


def _arc_span(X: np.ndarray, pose: CirclePose, angles: np.ndarray | None = None) -> float:
    """The angle (rad) points X of a candidate's circle cover about its centre (``angles``: their sorted
    ``_plane_angles`` when the caller has them)."""
    if angles is None:
        angles = _plane_angles(X, pose)
        angles.sort()  # (in place: the angles are this call's own)
    # sorted from the largest gap and unwrapped (np.unwrap's values: ``arc_angles.unwrapped_from``): its extent
    return unwrapped_span(angles, largest_gap(angles))


def _span_cost(X: np.ndarray, pose: CirclePose, needle: NeedleGeometry, whole: bool = True,
               angles: np.ndarray | None = None) -> float:
    """The candidate's arc against the needle's: never longer (a 10 deg soft limit), and for a ``whole`` arc
    weakly (25 deg) as long (the tissue, the gripper or the image border may hide its ends); of an arc known to be
    cut, its length says nothing (it favoured the longer reading, a wrong one in synthetic 100 deg arcs)."""
    span = _arc_span(X, pose, angles)
    over = max(0.0, span - needle.arc) / math.radians(10.0)
    return over ** 2 + (((span - needle.arc) / math.radians(25.0)) ** 2 if whole else 0.0)


def arc_order(X: np.ndarray, pose: CirclePose) -> np.ndarray:
    """Order the points along the arc (by angle, starting after the largest gap)."""
    a = _plane_angles(X, pose)
    order = np.argsort(a)
    return np.roll(order, -(largest_gap(a[order]) + 1))


def _plane_angles(X: np.ndarray, pose: CirclePose) -> np.ndarray:
    """Angles (rad) of points about the circle's centre in its ``plane_basis``."""
    u, v = plane_basis(pose.normal)
    d = X - pose.center
    return np.arctan2(d @ v, d @ u)


def _width_cost(widths: np.ndarray, predicted: np.ndarray) -> float:
    """How well the measured widths follow the predicted ones up to a scale (threshold and blur widen the
    mask): n/2 log(rss / n) over the best 80 % of the bins, so the candidates compare scale-free and a bin
    cut by a highlight, the gripper or an arc end does not decide."""
    keep = widths > 0.7 * median(widths) if len(widths) else widths > 0
    w, p = widths[keep], predicted[keep]
    if len(w) < 6:
        return 0.0
    s = float(w @ p / (p @ p))
    r2 = np.sort((w - s * p) ** 2)[: max(5, int(0.8 * len(w)))]
    return 0.5 * len(r2) * math.log(max(float(r2.sum()), 1e-9) / len(r2))


# ---------------------------------------------------------------------------------------------- extra points

def grasp_gap(fit: ArcFit, min_gap_px: float = 12.0) -> np.ndarray | None:
    """The gripper's grasp point (undistorted px) when seen: the middle of the widest gap *inside* the seen
    arc (between centre-line points, the ends' gap excluded) when it is at least ``min_gap_px`` long (the
    jaws hide ~2.6 mm of wire, the bins are 4 px); None otherwise."""
    e = fit.ellipse
    psi = sorted_anomalies(e, fit.points)  # (``ellipse_angles``' anomalies; the arc ends' sort, remembered)
    if len(psi) < 8:
        return None
    gaps = np.empty(len(psi))
    np.subtract(psi[1:], psi[:-1], out=gaps[:-1])
    gaps[-1] = psi[0] + 2 * math.pi - psi[-1]
    ends = int(np.argmax(gaps))
    gaps[ends] = 0.0
    g = int(np.argmax(gaps))
    p0, gap = float(psi[g]), float(gaps[g])
    a = ellipse_point(e, np.array([p0, p0 + gap, p0 + gap / 2]))  # the gap's two ends and its middle
    if math.hypot(*(a[1] - a[0]).tolist()) < min_gap_px:
        return None
    return a[2]


def extra_point_cost(fit: ArcFit, pose: CirclePose, K: np.ndarray, needle: NeedleGeometry, point_px: np.ndarray,
                     fraction: float, sigma_deg: float = 8.0) -> float:
    """How badly a candidate places a known point of the needle (at ``fraction`` of the arc from the tail:
    the gripper's grasp at 1/3, a coloured ring) seen at ``point_px`` (undistorted): the angles from it to
    the seen arc's two ends must be ``fraction`` and ``1 - fraction`` of the needle's arc (either end may be
    the tail).  Meaningful when both ends are the needle's (a whole arc)."""
    return float(extra_point_costs(fit, (pose,), K, needle, point_px, fraction, sigma_deg)[0])


def extra_point_costs(fit: ArcFit, poses: tuple[CirclePose, ...], K: np.ndarray, needle: NeedleGeometry,
                      point_px: np.ndarray, fraction: float, sigma_deg: float = 8.0) -> np.ndarray:
    """``extra_point_cost`` of each of ``poses``, the same values: the three points' rays found once."""
    rays = _rays(np.vstack([fit.ends, point_px[None]]), K)
    w0, w1 = fraction * needle.arc, (1.0 - fraction) * needle.arc
    out = np.empty(len(poses))
    for i, pose in enumerate(poses):
        X = rays * ((pose.normal @ pose.center) / (rays @ pose.normal))[:, None]  # (``backproject``)
        u, v = plane_basis(pose.normal)
        d = X - pose.center
        a0, a1, a2 = np.arctan2(d @ v, d @ u).tolist()
        # on Python floats (the same IEEE operations as numpy's on these three angles)
        t0, t1 = (abs((a - a2 + math.pi) % (2 * math.pi) - math.pi) for a in (a0, a1))
        miss = min((t0 - w0) * (t0 - w0) + (t1 - w1) * (t1 - w1), (t0 - w1) * (t0 - w1) + (t1 - w0) * (t1 - w0))
        out[i] = miss / math.radians(sigma_deg) ** 2
    return out
