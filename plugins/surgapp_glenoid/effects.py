"""Image-space effects of a dataset's conditions on a rendered view (lamp glare, sheet, fluid, instrument).

Why image space: pybullet's EGL renderer honours only the light direction (no specular, colour or
transparency; see notes/glenoid-sim.md), so the examination lamp's highlight, the semi-opaque plastic
sheet and the fluid are drawn here, placed by the true camera pose so they stay fixed on the target
while the camera moves.  The highlight sits at the lamp's mirror point on the target plane: it moves
across the target with the camera, which is what makes some workspace positions bad.  The wound's edge,
tissue standing above the target on one side, hides by parallax a part of the target that depends on the
camera's direction and distance; it is drawn here too, not as a pybullet body, because the sheet and
glare drawn here lie beneath it.

Scene effects act on the ideal (undistorted) render; camera effects (exposure gain, defocus, motion
blur, noise, JPEG) act afterwards, in the order a real camera applies them.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .datasets import Dataset


@dataclass(frozen=True)
class Layout:
    """Where a dataset's fixed obscurations lie, in the approach frame (target centre, metres, z up)."""

    sheet: np.ndarray            # (N, 2) convex polygon of the plastic sheet on the target plane
    sheet_tint: float            # grey level of the sheet
    fluid: tuple[tuple[float, float, float, float, float], ...]  # (x, y, a, b, angle_rad) ellipses


def make_layout(ds: Dataset, height_m: float, rng: np.random.Generator) -> Layout:
    """Draw the sheet and fluid placement once per dataset (the same for every frame and position)."""
    w, h = ds.width_m, height_m
    target = np.array([[-w / 2, -h / 2], [w / 2, -h / 2], [w / 2, h / 2], [-w / 2, h / 2]])
    sheet = np.zeros((0, 2))
    if ds.haze_alpha > 0 and ds.haze_coverage > 0:
        angle = rng.uniform(0, 2 * np.pi)
        normal = np.array([np.cos(angle), np.sin(angle)])
        # offset of the sheet's straight edge so that it covers ``haze_coverage`` of the target area
        grid = np.stack(np.meshgrid(np.linspace(-w / 2, w / 2, 60), np.linspace(-h / 2, h / 2, 60)), -1).reshape(-1, 2)
        edge = float(np.quantile(grid @ normal, 1.0 - ds.haze_coverage))
        big = 2.0 * max(w, h)
        along = np.array([-normal[1], normal[0]])
        half_plane = np.array([edge * normal - big * along, edge * normal + big * along,
                               (edge + big) * normal + big * along, (edge + big) * normal - big * along])
        margin = 1.3 * target  # the sheet extends past the target edge onto the drape
        area, poly = cv2.intersectConvexConvex(half_plane.astype(np.float32), margin.astype(np.float32))
        sheet = poly.reshape(-1, 2).astype(float) if area > 0 else sheet
    fluid = []
    for _ in range(ds.fluid_patches):
        fluid.append((float(rng.uniform(-0.4, 0.4) * w), float(rng.uniform(-0.4, 0.4) * h),
                      float(rng.uniform(0.06, 0.16) * w), float(rng.uniform(0.04, 0.10) * w),
                      float(rng.uniform(0, np.pi))))
    return Layout(sheet=sheet, sheet_tint=float(rng.uniform(200, 235)), fluid=tuple(fluid))


def _plane_coords(K: np.ndarray, T_cam_A: np.ndarray, size: tuple[int, int], z: float = 0.0) -> np.ndarray:
    """(H, W, 2) approach-frame (x, y) of the point on the plane at height ``z`` (0: the target plane) seen by
    each pixel; NaN where the pixel's ray meets that plane behind the camera."""
    W, Hh = size
    origin = T_cam_A[:3, 2] * z + T_cam_A[:3, 3]
    H = K @ np.column_stack([T_cam_A[:3, 0], T_cam_A[:3, 1], origin])  # plane -> image homography
    Hinv = np.linalg.inv(H)
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(Hh, dtype=np.float64))
    pts = np.stack([u, v, np.ones_like(u)], -1) @ Hinv.T
    with np.errstate(divide="ignore", invalid="ignore"):
        xy = pts[..., :2] / pts[..., 2:3]
    behind = pts[..., 2] <= 0  # rays that never meet the plane in front of the camera
    xy[behind] = np.nan
    return xy


def _project_polygon(poly_xy: np.ndarray, K: np.ndarray, T_cam_A: np.ndarray) -> np.ndarray | None:
    pts = np.column_stack([poly_xy, np.zeros(len(poly_xy))])
    cam = pts @ T_cam_A[:3, :3].T + T_cam_A[:3, 3]
    if np.any(cam[:, 2] <= 1e-3):
        return None
    uv = cam @ K.T
    return (uv[:, :2] / uv[:, 2:3]).astype(np.float32)


def _downscaled(K: np.ndarray, size: tuple[int, int], step: int) -> tuple[np.ndarray, tuple[int, int]]:
    """K and image size for evaluating a smooth effect every ``step`` pixels (pixel centres kept aligned)."""
    Ks = K.copy()
    Ks[:2] /= step
    Ks[:2, 2] = (K[:2, 2] + 0.5) / step - 0.5
    return Ks, (-(-size[0] // step), -(-size[1] // step))


def lamp_mirror_point(lamp: np.ndarray, camera: np.ndarray) -> np.ndarray:
    """Where the lamp's specular reflection on the plane z = 0 reaches the camera (approach frame)."""
    mirrored = np.array([camera[0], camera[1], -camera[2]])
    t = lamp[2] / (lamp[2] - mirrored[2])
    return (lamp + t * (mirrored - lamp))[:2]


def scene_effects(image: np.ndarray, ds: Dataset, layout: Layout, K: np.ndarray, T_cam_A: np.ndarray,
                  rng: np.random.Generator) -> np.ndarray:
    """Sheet, fluid, lamp glare and instrument over an ideal render (BGR uint8 in and out)."""
    H, W = image.shape[:2]
    img = np.ascontiguousarray(image)
    if len(layout.sheet) >= 3:
        poly = _project_polygon(layout.sheet, K, T_cam_A)
        if poly is not None:
            mask = np.zeros((H, W), np.float32)
            cv2.fillPoly(mask, [np.round(poly).astype(np.int32)], 1.0)
            mask = cv2.GaussianBlur(mask, (0, 0), 2.0)
            if ds.haze_blur_px > 0:  # what is seen through the sheet is diffused
                img = cv2.blendLinear(cv2.GaussianBlur(img, (0, 0), ds.haze_blur_px), img, mask, 1 - mask)
            # wrinkles: a smooth per-frame variation of the sheet's opacity
            wr = cv2.resize(rng.uniform(-0.15, 0.15, (6, 8)).astype(np.float32), (W, H), interpolation=cv2.INTER_CUBIC)
            alpha = np.clip(ds.haze_alpha + wr, 0, 0.95) * mask
            tint = np.full_like(img, int(layout.sheet_tint))
            img = cv2.blendLinear(img, tint, 1 - alpha, alpha)
    if layout.fluid:
        fmask = np.zeros((H, W), np.float32)
        for (x, y, a, b, ang) in layout.fluid:
            t = np.linspace(0, 2 * np.pi, 40)
            pts = np.column_stack([x + a * np.cos(t) * np.cos(ang) - b * np.sin(t) * np.sin(ang),
                                   y + a * np.cos(t) * np.sin(ang) + b * np.sin(t) * np.cos(ang)])
            poly = _project_polygon(pts, K, T_cam_A)
            if poly is not None:
                cv2.fillPoly(fmask, [np.round(poly).astype(np.int32)], 1.0)
        if fmask.any():
            fmask = cv2.GaussianBlur(fmask, (0, 0), 3.0) * np.float32(ds.fluid_alpha)
            # blood-tinted, diffused view through the fluid (BGR: keep red, darken blue/green)
            tint = np.array([[0.35, 0, 0, 10], [0, 0.35, 0, 10], [0, 0, 0.8, 60]], np.float32)
            fluid = cv2.transform(cv2.GaussianBlur(img, (0, 0), 2.5), tint)
            img = cv2.blendLinear(img, fluid, 1 - fmask, fmask)
    if ds.glare_strength > 0:
        g = np.clip(_glare(ds, K, T_cam_A, (W, H), rng), 0, 255).astype(np.uint8)
        img = cv2.add(img, cv2.merge([g, g, g]))
    if ds.wound_edge_height_m > 0:
        img = _wound_edge(img, ds, K, T_cam_A)
    if ds.occluder_probability > 0 and rng.random() < ds.occluder_probability:
        img = _instrument(img, rng)
    return img


def wound_edge_mask(ds: Dataset, K: np.ndarray, T_cam_A: np.ndarray, size: tuple[int, int],
                    step: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) coverage in [0, 1] of the wound's edge and (H, W) depth of each covered pixel into the tissue (m).

    The tissue is the half-plane beyond the edge line at the margin's height; a pixel is covered when its ray
    crosses that plane inside the half-plane before reaching the target, so how much of the target the edge
    hides depends on the camera's direction (parallax) and grows as the camera comes closer."""
    W, H = size
    Ks, small = _downscaled(K, size, step)
    xy = _plane_coords(Ks, T_cam_A, small, z=ds.wound_edge_height_m)
    az = np.deg2rad(ds.wound_edge_azimuth_deg)
    depth = np.nan_to_num(xy[..., 0] * np.cos(az) + xy[..., 1] * np.sin(az) - ds.wound_edge_offset_m, nan=-1.0)
    cover = (depth > 0).astype(np.float32)
    return (cv2.resize(cover, (W, H), interpolation=cv2.INTER_LINEAR),
            cv2.resize(depth.astype(np.float32), (W, H), interpolation=cv2.INTER_LINEAR))


def wound_edge_outline(ds: Dataset, reach_m: float = 0.15) -> np.ndarray:
    """(5, 3) closed outline, in the approach frame, of the tissue beyond the wound's edge: the edge line
    across the target and ``reach_m`` of tissue behind it (for the 3D view; the tissue itself is unbounded)."""
    az = np.deg2rad(ds.wound_edge_azimuth_deg)
    n, along = np.array([np.cos(az), np.sin(az)]), np.array([-np.sin(az), np.cos(az)])
    half = 0.75 * ds.width_m
    e = ds.wound_edge_offset_m
    corners = [e * n - half * along, e * n + half * along, (e + reach_m) * n + half * along,
               (e + reach_m) * n - half * along]
    xy = np.array(corners + corners[:1])
    return np.column_stack([xy, np.full(len(xy), ds.wound_edge_height_m)])


def _wound_edge(img: np.ndarray, ds: Dataset, K: np.ndarray, T_cam_A: np.ndarray) -> np.ndarray:
    """Retracted tissue over the image where :func:`wound_edge_mask` covers it: smooth wet-tissue colour,
    darker toward its rim (the wound wall), without texture that could match the target's features."""
    H, W = img.shape[:2]
    cover, depth = wound_edge_mask(ds, K, T_cam_A, (W, H))
    if not cover.any():
        return img
    alpha = cv2.GaussianBlur(cover, (0, 0), 1.0)
    x, y, w, h = cv2.boundingRect((alpha > 0).astype(np.uint8))  # blend only where the tissue reaches
    alpha, depth = alpha[y:y + h, x:x + w, None], depth[y:y + h, x:x + w]
    shade = 0.55 + 0.45 * np.clip(depth / 0.015, 0.0, 1.0)  # shadowed wall at the rim
    tissue = np.stack([95.0 * shade, 100.0 * shade, 170.0 * shade], -1).astype(np.float32)  # BGR, pink-red
    out = img.copy()
    out[y:y + h, x:x + w] = np.clip(img[y:y + h, x:x + w].astype(np.float32) * (1.0 - alpha) + tissue * alpha,
                                    0, 255).astype(np.uint8)
    return out


def _glare(ds: Dataset, K: np.ndarray, T_cam_A: np.ndarray, size: tuple[int, int],
           rng: np.random.Generator, step: int = 2) -> np.ndarray:
    """(H, W) added brightness of the lamp's highlight and wet-surface spots, evaluated every ``step``
    pixels (the highlight is smooth) and interpolated up."""
    W, H = size
    Ks, small = _downscaled(K, size, step)
    xy = _plane_coords(Ks, T_cam_A, small).astype(np.float32)
    cam = -T_cam_A[:3, :3].T @ T_cam_A[:3, 3]
    centre = lamp_mirror_point(np.asarray(ds.lamp_position_m, float), cam)
    blobs = [(centre, ds.glare_radius_m, ds.glare_strength * rng.uniform(0.85, 1.15))]
    for _ in range(int(rng.integers(ds.glare_spots[0], ds.glare_spots[1] + 1))):
        blobs.append((centre + rng.normal(0, 2.5 * ds.glare_radius_m, 2), ds.glare_radius_m / 4,
                      ds.glare_strength * 1.5))
    glare = np.zeros(xy.shape[:2], np.float32)
    for c, r, s in blobs:
        d2 = (xy[..., 0] - np.float32(c[0])) ** 2 + (xy[..., 1] - np.float32(c[1])) ** 2
        glare += np.float32(s * 255.0) * np.exp(np.float32(-0.5 / r ** 2) * np.nan_to_num(d2, nan=1e9))
    return cv2.resize(glare, (W, H), interpolation=cv2.INTER_LINEAR)


def _instrument(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A metallic shaft entering from an image edge toward the centre (a retractor or drill guide)."""
    H, W = img.shape[:2]
    side = rng.integers(4)
    start = [(rng.uniform(0, W), 0), (W, rng.uniform(0, H)), (rng.uniform(0, W), H), (0, rng.uniform(0, H))][side]
    end = (W / 2 + rng.normal(0, W / 8), H / 2 + rng.normal(0, H / 8))
    width = int(rng.uniform(0.05, 0.12) * W)
    mask = np.zeros((H, W), np.float32)
    cv2.line(mask, tuple(int(v) for v in start), tuple(int(v) for v in end), 1.0, width)
    mask = cv2.GaussianBlur(mask, (0, 0), 1.5)
    metal = np.full_like(img, int(rng.uniform(60, 140)))
    return cv2.blendLinear(img, metal, 1 - mask, mask)


def camera_effects(image: np.ndarray, ds: Dataset, rng: np.random.Generator) -> np.ndarray:
    """Exposure gain, defocus, motion blur, sensor noise and JPEG, drawn per frame from the dataset's ranges."""
    img = image.astype(np.float32) * np.float32(rng.uniform(*ds.gain))  # float32: one rounding at the end
    sigma = rng.uniform(*ds.blur_sigma_px)
    if sigma > 0.05:
        img = cv2.GaussianBlur(img, (0, 0), sigma)
    length = rng.uniform(*ds.motion_blur_px)
    if length >= 1.0:
        k = int(np.ceil(length)) | 1
        kernel = np.zeros((k, k), np.float32)
        kernel[k // 2, :] = 1.0
        rot = cv2.getRotationMatrix2D((k / 2 - 0.5, k / 2 - 0.5), float(rng.uniform(0, 180)), 1.0)
        kernel = cv2.warpAffine(kernel, rot, (k, k))
        img = cv2.filter2D(img, -1, kernel / max(kernel.sum(), 1e-6))
    noise = rng.uniform(*ds.noise_sigma)
    if noise > 0:
        img = img + rng.standard_normal(img.shape, dtype=np.float32) * np.float32(noise)
    out = np.clip(img, 0, 255).astype(np.uint8)
    q = int(rng.integers(ds.jpeg_quality[0], ds.jpeg_quality[1] + 1))
    if q < 100:
        ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, q])
        out = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    return out
