"""SO(3) derivatives for the rotation-vector parametrisation (neither SciPy nor OpenCV exposes them).

``d(R(r) p)/dr = -R(r) [p]x Jr(r)`` with ``Jr`` the right Jacobian (``Jl(r) = Jr(r)^T``); used by analytic
Jacobians (bundle adjustment), covariance propagation (a tool tip) and the pose Kalman filter.
"""

from __future__ import annotations

import numpy as np


def skew(v: np.ndarray) -> np.ndarray:
    """[v]x for a vector (3,) or a stack (..., 3) -> (..., 3, 3)."""
    v = np.asarray(v, dtype=float)
    out = np.zeros(v.shape + (3,))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def right_jacobian(r: np.ndarray) -> np.ndarray:
    """SO(3)'s right Jacobian of rotation vectors (3,) or (n, 3) -> (3, 3) or (n, 3, 3)."""
    r = np.asarray(r, dtype=float)
    single = r.ndim == 1
    r = r.reshape(-1, 3)
    theta = np.linalg.norm(r, axis=1)[:, None, None]
    K = skew(r)
    small = theta < 1e-6
    t = np.where(small, 1.0, theta)
    a = np.where(small, 0.5, (1 - np.cos(t)) / t ** 2)
    b = np.where(small, 1 / 6, (t - np.sin(t)) / t ** 3)
    J = np.eye(3) - a * K + b * (K @ K)
    return J[0] if single else J
