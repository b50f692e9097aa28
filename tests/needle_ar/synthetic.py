"""Synthetic needle images drawn with OpenCV's projection (the oracle): a 1 mm green wire on a red background,
supersampled so its width follows 1/Z, through a real lens model."""

from __future__ import annotations

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

K = np.array([[477.0, 0, 399.5], [0, 477.0, 299.5], [0, 0, 1]])
DIST = np.array([-0.28, 0.08, 0.0, 0.0, 0.0])
SIZE = (800, 600)


def needle_pose(centre, tilt_deg, axis_deg, spin_deg=0.0) -> np.ndarray:
    """T_cam_needle: plane facing the camera, tilted by ``tilt_deg`` about an in-image axis at ``axis_deg``."""
    a = np.radians(axis_deg)
    R = (Rotation.from_rotvec(np.radians(tilt_deg) * np.array([np.cos(a), np.sin(a), 0.0]))
         * Rotation.from_euler("x", 180, degrees=True) * Rotation.from_euler("z", spin_deg, degrees=True))
    T = np.eye(4)
    T[:3, :3] = R.as_matrix()
    T[:3, 3] = centre
    return T


def draw(T_cam_needle: np.ndarray, *, radius=0.0085, wire=0.001, arc_deg=180.0, ss=4, seed=0) -> np.ndarray:
    """The BGR image of the needle at ``T_cam_needle`` (mild noise, seeded)."""
    w, h = SIZE
    img = np.zeros((h * ss, w * ss, 3), np.uint8)
    img[:] = (45, 50, 150)
    phi = np.radians(np.linspace(-arc_deg / 2, arc_deg / 2, 400))
    P = np.column_stack([radius * np.cos(phi), radius * np.sin(phi), np.zeros_like(phi)])
    Pc = P @ T_cam_needle[:3, :3].T + T_cam_needle[:3, 3]
    px = cv2.projectPoints(Pc, np.zeros(3), np.zeros(3), K, DIST)[0].reshape(-1, 2)
    # the local lens scale: the image of a small offset across the wire
    for k in range(len(px) - 1):
        z = Pc[k, 2]
        thick = max(1, int(round(ss * K[0, 0] * wire / z * _lens_scale(Pc[k]))))
        a = tuple(np.round((px[k] + 0.5) * ss - 0.5).astype(int))
        b = tuple(np.round((px[k + 1] + 0.5) * ss - 0.5).astype(int))
        cv2.line(img, a, b, (60, 170, 40), thick, cv2.LINE_AA)
    small = cv2.resize(img, SIZE, interpolation=cv2.INTER_AREA).astype(np.float32)
    small += np.random.default_rng(seed).normal(scale=1.5, size=small.shape)
    return np.clip(small, 0, 255).astype(np.uint8)


def _lens_scale(Xc: np.ndarray) -> float:
    """The lens's local magnification (distorted / pinhole) at a point, averaged over two directions."""
    d = 1e-4
    pts = np.array([Xc, Xc + [d, 0, 0], Xc + [0, d, 0]])
    dist = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K, DIST)[0].reshape(-1, 2)
    pin = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K, None)[0].reshape(-1, 2)
    return float((np.linalg.norm(dist[1] - dist[0]) + np.linalg.norm(dist[2] - dist[0]))
                 / (np.linalg.norm(pin[1] - pin[0]) + np.linalg.norm(pin[2] - pin[0])))


def sphere_trace(origin: np.ndarray, rays: np.ndarray, distance, start: np.ndarray, far: float,
                 steps: int = 300, eps: float = 1e-8) -> np.ndarray:
    """Which of the unit ``rays`` (N, 3) from ``origin`` hit the surface whose signed distance is
    ``distance(points (M, 3)) -> (M,)``: sphere tracing from ``start`` (N,) along each ray, only the rays still
    live each step, until every ray has hit (< ``eps``) or passed ``far``.  Grazing rays converge slowly (80
    steps left some of a 1 mm wire's edge rays missing, the wire drawn thinner): run to convergence."""
    s = np.array(start, dtype=np.float64)
    hit = np.zeros(len(rays), bool)
    live = np.arange(len(rays))
    for _ in range(steps):
        d = distance(origin + s[live, None] * rays[live])
        hit[live[d < eps]] = True
        s[live] += np.maximum(d, 0.0)
        live = live[(d >= eps) & (s[live] < far)]
        if not len(live):
            break
    return hit


def pixel_rays(xs: np.ndarray, ys: np.ndarray, K: np.ndarray, ss: int) -> np.ndarray:
    """Unit rays (len(xs) * ss * ss, 3) in the camera frame through an ss x ss grid of sub-pixel points of each
    pixel (xs, ys) of a pinhole ``K``, pixel by pixel: a pixel's coverage is the mean of its ss * ss hits."""
    sub = (np.arange(ss) + 0.5) / ss - 0.5
    X = (xs[:, None, None] + sub[None, None, :]) + 0 * sub[None, :, None]
    Y = (ys[:, None, None] + sub[None, :, None]) + 0 * sub[None, None, :]
    d = np.stack([(X - K[0, 2]) / K[0, 0], (Y - K[1, 2]) / K[1, 1], np.ones_like(X)], axis=-1).reshape(-1, 3)
    return d / np.linalg.norm(d, axis=1, keepdims=True)
