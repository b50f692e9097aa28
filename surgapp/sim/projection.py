"""OpenCV pinhole intrinsics -> the OpenGL projection and view matrices pybullet renders with.

Why by hand: pybullet's ``computeProjectionMatrixFOV`` assumes a centred principal point and
fx == fy; a calibrated camera has neither, and no library builds this matrix for pybullet.

Conventions
-----------
OpenCV camera frame: x right, y down, z forward (the viewing direction); a pixel's *centre* has
integer coordinates, so pixel (0, 0) spans [-0.5, 0.5] in u.  OpenGL eye frame: x right, y up,
z backward; window coordinates put pixel (0, 0)'s centre at (0.5, 0.5), rows counted from the
bottom (pybullet's ``getCameraImage`` hands the *top* row first, i.e. rows in OpenCV order).

View matrix (world -> OpenGL eye)::

    V = diag(1, -1, -1, 1) @ inv(T_world_cam)

Projection (OpenGL eye -> clip), with W, H the image size, n, f the clip planes::

    [ 2 fx / W   0          1 - 2 (cx + ox) / W      0               ]
    [ 0          2 fy / H   2 (cy + oy) / H - 1      0               ]
    [ 0          0          -(f + n) / (f - n)       -2 f n / (f - n) ]
    [ 0          0          -1                       0               ]

Derivation: a point (x, y, z) in the OpenCV camera frame is (x, -y, -z) in the eye frame, its
clip w is z, so NDC_x = 2 fx / W * x / z - P[0, 2] must equal 2 (u + ox) / W - 1 with
u = fx x / z + cx; the same for rows (NDC_y grows upward, v downward).  ``(ox, oy)`` is the
renderer's pixel-centre offset: (0.5, 0.5) for OpenGL/EGL (pixel centres at half-integers); the
TinyRenderer rasteriser samples at integer positions and measures (+0.5, -0.5) px off that,
so it uses (0.0, 1.0) (checked against ``cv2.projectPoints`` in tests/devices/test_sim_camera.py).

pybullet takes both matrices as 16 floats in column-major order: ``M.T.flatten()``.
"""

from __future__ import annotations

import numpy as np

#: Pixel-centre offsets (ox, oy) per renderer, see the module docstring.
RENDERER_OFFSETS: dict[str, tuple[float, float]] = {"egl": (0.5, 0.5), "tiny": (0.0, 1.0)}

_CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


def check_K(K: np.ndarray) -> np.ndarray:
    """K as a float64 3x3 upper-triangular intrinsics matrix; ValueError naming what is wrong."""
    K = np.asarray(K, dtype=float)
    if K.shape != (3, 3):
        raise ValueError(f"K must be 3x3, got shape {K.shape}")
    if not (K[0, 0] > 0 and K[1, 1] > 0) or not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0:
        raise ValueError(f"K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0; got {K.tolist()}")
    return K


def projection_matrix(K: np.ndarray, width: int, height: int, near: float = 0.01, far: float = 10.0,
                      offset: tuple[float, float] = RENDERER_OFFSETS["egl"]) -> np.ndarray:
    """The 4x4 OpenGL projection (row-major numpy) that renders exactly the pinhole ``K`` at (width, height)."""
    K = check_K(K)
    if not (0 < near < far):
        raise ValueError(f"clip planes need 0 < near < far, got near={near}, far={far}")
    fx, fy, s, cx, cy = K[0, 0], K[1, 1], K[0, 1], K[0, 2], K[1, 2]
    ox, oy = offset
    P = np.zeros((4, 4))
    P[0, 0] = 2 * fx / width
    P[0, 1] = -2 * s / width  # skew: u gains s*y/z with y = -y_gl
    P[0, 2] = 1 - 2 * (cx + ox) / width
    P[1, 1] = 2 * fy / height
    P[1, 2] = 2 * (cy + oy) / height - 1
    P[2, 2] = -(far + near) / (far - near)
    P[2, 3] = -2 * far * near / (far - near)
    P[3, 2] = -1.0
    return P


def view_matrix(T_world_cam: np.ndarray) -> np.ndarray:
    """The 4x4 OpenGL view matrix (world -> eye) for an OpenCV-convention camera pose ``T_world_cam``."""
    T = np.asarray(T_world_cam, dtype=float)
    if T.shape != (4, 4):
        raise ValueError(f"T_world_cam must be 4x4, got shape {T.shape}")
    R, t = T[:3, :3], T[:3, 3]
    T_cam_world = np.eye(4)
    T_cam_world[:3, :3] = R.T
    T_cam_world[:3, 3] = -R.T @ t
    return _CV_TO_GL @ T_cam_world


def to_gl(M: np.ndarray) -> list[float]:
    """A 4x4 row-major matrix as pybullet's 16 column-major floats."""
    return [float(v) for v in np.asarray(M, dtype=float).T.flatten()]


def linear_depth(depth_buffer: np.ndarray, near: float, far: float) -> np.ndarray:
    """pybullet's non-linear [0, 1] depth buffer -> metric depth along the camera z axis (m)."""
    d = np.asarray(depth_buffer, dtype=np.float64)
    return far * near / (far - (far - near) * d)
