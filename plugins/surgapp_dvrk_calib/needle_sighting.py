"""The needle for the grasp trials (paper 004 V-C), found on the endoscope image and published to the registry.

The paper locates the needle with a needle tracker (its ref. [3]); here the same steps on the core's circle
geometry (``surgapp.vision.circle_pose``): the green wire's pixels (HSV threshold, the largest component),
undistorted, one ellipse, the closed form's two circle poses.  The image alone cannot tell the two apart,
so each is scored by how much of its circle the wire's pixels cover (a known arc, 180 degrees for the sim's
needle: the wrong circle maps the same pixels to another span).  The grasp point is chosen where the two
solutions nearly agree: the wire point nearest an end of the ellipse's major axis (both circles contain
that diameter, up to perspective), at least ``margin`` from the wire's ends.  The pose is published as the
frame ``needle_seen`` under the camera frame C, so the grasp reads g_P,needle = lookup("P", "needle_seen").
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from surgapp.vision.circle_pose import CirclePose, circle_poses, fit_ellipse, plane_basis

from surgapp_dvrk_calib import frames as F

NEEDLE = "needle_seen"  # the sighting (a world body may be called "needle")
#: HSV bounds of the needle's green (OpenCV hue 0-180).
GREEN_LO, GREEN_HI = (40, 90, 40), (85, 255, 255)


@dataclass(frozen=True)
class NeedleSighting:
    """The needle in the camera frame C: T_C_needle (origin at the circle's centre, z the plane normal toward
    the camera, x toward the grasp point), the other solution's grasp point and how far the two disagree."""

    T_C_needle: np.ndarray
    other_grasp_C: np.ndarray
    ambiguity_mm: float
    rms_px: tuple[float, float]  # how well the chosen / the other solution explains the wire's centre line
    pixels: int
    radius: float

    @property
    def grasp_C(self) -> np.ndarray:
        return self.T_C_needle[:3, 3] + self.radius * self.T_C_needle[:3, 0]


def wire_pixels(image: np.ndarray, min_pixels: int = 40) -> np.ndarray | str:
    """(N, 2) pixel coordinates (x, y) of the largest green component, or why there is none."""
    hsv = cv2.cvtColor(image, cv2.COLOR_RGB2HSV)
    mask = cv2.inRange(hsv, GREEN_LO, GREEN_HI)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if n < 2:
        return "no green needle in the image"
    k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    if stats[k, cv2.CC_STAT_AREA] < min_pixels:
        return f"the needle's largest green blob has {stats[k, cv2.CC_STAT_AREA]} pixels (< {min_pixels})"
    ys, xs = np.nonzero(labels == k)
    return np.column_stack([xs, ys]).astype(np.float64)


def locate(image: np.ndarray, calib, radius: float, arc: float, *, wire: float = 0.001, right: tuple | None = None,
           margin: float = math.radians(30.0)) -> NeedleSighting | str:
    """The needle's pose in the camera frame from one image, or the reason it was not found.

    ``right`` = (image, calibration, T_left_right) of the stereo endoscope's other channel: the pose is then
    fitted to both images at once (a 5 mm baseline pins the depth a single 20-pixel arc leaves loose)."""
    px = wire_pixels(image)
    if isinstance(px, str):
        return px
    skeleton = _skeleton(px, image.shape[:2])
    views = [_View(skeleton, image.shape[:2], calib, np.eye(4))]
    if right is not None:
        px_r = wire_pixels(right[0])
        if isinstance(px_r, str):
            return f"right image: {px_r}"
        views.append(_View(_skeleton(px_r, right[0].shape[:2]), right[0].shape[:2], right[1],
                           np.linalg.inv(np.asarray(right[2], float))))
    K = np.asarray(calib.K, float)
    norm = calib.undistort_points(skeleton)
    und = norm @ K[:2, :2].T + K[:2, 2]
    try:
        ellipse = fit_ellipse(und)
        poses = circle_poses(ellipse, K, radius)
    except ValueError as err:
        return f"no circle fits the needle's pixels ({err})"
    rays = np.column_stack([norm, np.ones(len(norm))])
    fits = [_refine(_start(p, rays), views, radius, arc, wire) for p in poses]
    best = int(np.argmin([f[1] for f in fits]))
    T = fits[best][0]
    pose = CirclePose(T[:3, 3], T[:3, 2] if T[:3, 2] @ T[:3, 3] < 0 else -T[:3, 2], radius)
    u = T[:3, 0]
    lo, hi = -arc / 2, arc / 2
    if pose.normal @ T[:3, 2] < 0:  # the normal flipped: angles about u run the other way
        lo, hi = -hi, -lo
    phi = _grasp_angle(pose, u, lo, hi, _major_axis_ray(ellipse, K), margin)
    grasp = _on_circle(pose, u, phi)
    T_other = fits[1 - best][0]
    other = CirclePose(T_other[:3, 3], T_other[:3, 2], radius)
    other_grasp = _ray_plane(grasp / np.linalg.norm(grasp), other)
    x = (grasp - pose.center) / radius
    out = np.eye(4)
    out[:3, :3] = np.column_stack([x, np.cross(pose.normal, x), pose.normal])
    out[:3, 3] = pose.center
    costs = (fits[best][1], fits[1 - best][1])
    return NeedleSighting(out, other_grasp, 1000 * float(np.linalg.norm(other_grasp - grasp)), costs, len(px), radius)


def _skeleton(px: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """The wire's centre line: its mask thinned, each point moved to the centroid of the mask around it
    (5 x 5 pixels: sub-pixel across the wire)."""
    mask = np.zeros(shape, np.uint8)
    mask[px[:, 1].astype(int), px[:, 0].astype(int)] = 255
    thin = cv2.ximgproc.thinning(mask)
    ys, xs = np.nonzero(thin)
    if len(xs) < 5:
        return px
    w = (mask > 0).astype(np.float32)
    gy, gx = np.mgrid[0:shape[0], 0:shape[1]].astype(np.float32)
    sw, sx, sy = (cv2.boxFilter(a, -1, (5, 5), normalize=False) for a in (w, w * gx, w * gy))
    return np.column_stack([sx[ys, xs] / sw[ys, xs], sy[ys, xs] / sw[ys, xs]]).astype(np.float64)


def _start(pose: CirclePose, rays: np.ndarray) -> np.ndarray:
    """T_C_needle from one circle solution: x toward the middle of the arc the pixels cover."""
    lo, hi, u = _covered(pose, rays)
    x = _on_circle(pose, u, (lo + hi) / 2) - pose.center
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, np.cross(pose.normal, x), pose.normal])
    T[:3, 3] = pose.center
    return T


class _View:
    """One camera's evidence: the skeleton, its distance transform, the calibration, T_view_C."""

    def __init__(self, skeleton: np.ndarray, shape: tuple[int, int], calib, T_view_C: np.ndarray) -> None:
        img = np.full(shape, 255, np.uint8)
        img[np.round(skeleton[:, 1]).astype(int), np.round(skeleton[:, 0]).astype(int)] = 0
        self.skeleton, self.shape = skeleton, shape
        self.dt = cv2.distanceTransform(img, cv2.DIST_L2, 5)
        self.K, self.dist = np.asarray(calib.K, float), np.asarray(calib.dist, float)
        self.T_view_C = T_view_C


def _refine(T0: np.ndarray, views: list[_View], radius: float, arc: float, wire: float
            ) -> tuple[np.ndarray, float]:
    """The needle pose (known radius and arc) whose projected centre line best explains the skeletons: both
    ways (the model's points to the nearest skeleton pixel by a distance transform, the skeleton's pixels to
    the nearest model point), so the arc's extent counts, which the ellipse alone leaves loose.  Least
    squares from one closed-form solution; the RMS residual (px)."""
    from scipy.ndimage import map_coordinates
    from scipy.optimize import least_squares
    from scipy.spatial.transform import Rotation

    end = wire / radius  # the thinned, centroided skeleton stops about a wire width short of each flat end
    phi = np.linspace(-arc / 2 + end, arc / 2 - end, 60)
    model = np.column_stack([radius * np.cos(phi), radius * np.sin(phi), np.zeros_like(phi)])
    r0 = Rotation.from_matrix(T0[:3, :3]).as_rotvec()

    def residuals(x: np.ndarray) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = Rotation.from_rotvec(x[:3]).as_matrix()
        T[:3, 3] = x[3:]
        out = []
        for v in views:
            M = v.T_view_C @ T
            p, _ = cv2.projectPoints(model, cv2.Rodrigues(M[:3, :3])[0], M[:3, 3], v.K, v.dist)
            p = p.reshape(-1, 2)
            out.append(map_coordinates(v.dt, [np.clip(p[:, 1], 0, v.shape[0] - 1), np.clip(p[:, 0], 0, v.shape[1] - 1)],
                                       order=1, mode="nearest"))
            out.append(np.linalg.norm(v.skeleton[:, None, :] - p[None, :, :], axis=2).min(axis=1))
        return np.concatenate(out)

    fit = least_squares(residuals, np.concatenate([r0, T0[:3, 3]]), method="lm", x_scale="jac", max_nfev=400)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(fit.x[:3]).as_matrix()
    T[:3, 3] = fit.x[3:]
    return T, float(np.sqrt(np.mean(fit.fun ** 2)))


def publish(frames, sighting: NeedleSighting, stamp: float) -> None:
    """The sighting as the latest C -> needle edge."""
    frames.set(F.C, NEEDLE, sighting.T_C_needle, stamp=stamp, source=f"{F.SOURCE} needle sighting")


def _ray_plane(ray: np.ndarray, pose: CirclePose) -> np.ndarray:
    return ray * float(pose.normal @ pose.center) / float(pose.normal @ ray)


def _covered(pose: CirclePose, rays: np.ndarray) -> tuple[float, float, np.ndarray]:
    """The arc (lo, hi rad, lo < hi) the pixels' rays cover on the circle, angles about u (a plane direction)."""
    u, v = plane_basis(pose.normal)
    P = rays * ((pose.normal @ pose.center) / (rays @ pose.normal))[:, None] - pose.center
    ang = np.sort(np.arctan2(P @ v, P @ u))
    gaps = np.diff(np.append(ang, ang[0] + 2 * math.pi))
    k = int(np.argmax(gaps))  # the arc is the circle minus its largest gap
    lo, hi = ang[(k + 1) % len(ang)], ang[k]
    if hi < lo:
        hi += 2 * math.pi
    return float(lo), float(hi), u


def _on_circle(pose: CirclePose, u: np.ndarray, phi: float) -> np.ndarray:
    v = np.cross(pose.normal, u)
    return pose.center + pose.radius * (math.cos(phi) * u + math.sin(phi) * v)


def _major_axis_ray(ellipse, K: np.ndarray) -> np.ndarray:
    """Two rays (2, 3) through the ends of the ellipse's major axis."""
    t = math.radians(ellipse.theta_deg)
    d = ellipse.a * np.array([math.cos(t), math.sin(t)])
    ends = np.array([ellipse.center + d, ellipse.center - d])
    h = np.linalg.solve(K, np.column_stack([ends, np.ones(2)]).T).T
    return h / np.linalg.norm(h, axis=1, keepdims=True)


def _grasp_angle(pose: CirclePose, u: np.ndarray, lo: float, hi: float, major: np.ndarray, margin: float) -> float:
    """The angle in [lo + margin, hi - margin] nearest a major-axis end (the middle of the arc when it is short)."""
    if hi - lo <= 2 * margin:
        return (lo + hi) / 2
    v = np.cross(pose.normal, u)
    best, best_d = (lo + hi) / 2, math.inf
    for ray in major:
        p = _ray_plane(ray, pose) - pose.center
        a = math.atan2(float(p @ v), float(p @ u))
        for cand in (a - 2 * math.pi, a, a + 2 * math.pi):
            c = min(max(cand, lo + margin), hi - margin)
            if abs(c - cand) < best_d:
                best, best_d = c, abs(c - cand)
    return best
