"""SE(3) helpers used everywhere: build, invert, compose, convert, compare, align, average, interpolate.

Convention: ``T_a_b`` is a 4x4 homogeneous float64 matrix mapping coordinates in frame b into frame a,
so ``T_a_c = compose(T_a_b, T_b_c)``.  SI units (metres, radians).  Rotations go through
``scipy.spatial.transform.Rotation``.  Hand-written, each for a stated reason: the closed-form rigid inverse
(exact), a vectorised quaternion slerp (scipy's ``Slerp`` is rebuilt per key pair), and the per-sample
hot path of the frame registry — validation, matrix->quaternion and quaternion->matrix on Python floats or
plain numpy, because scipy's ``Rotation`` constructors cost ~20-40 us per call.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import reduce
from typing import Iterable, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from surgapp.errors import SurgappError

__all__ = [
    "FrameError", "Alignment", "make_T", "invert", "compose", "T_from_rvec_tvec", "rvec_tvec_from_T",
    "rotation_error_deg", "translation_error", "umeyama", "umeyama_fit", "mean_rotation", "mean_T",
    "interpolate", "validate_T", "validate_R", "orthonormalize", "T_from_quat_t", "quat_t_from_T",
    "slerp_quat", "apply", "quat_from_R", "R_from_quat",
]

ORTHO_TOL = 1e-5
_METRIC_TOL = 1e-3  # looser than validate_T: estimates (float32 PnP, averaged rotations) are still rotations
"""Largest accepted ``max|R^T R - I|``: float32 sources (trackers, OpenIGTLink) stay near 1e-7."""


class FrameError(ValueError, SurgappError):
    """A transform, a frame name or a frame-tree operation is invalid (re-exported by ``surgapp.frames``)."""


@dataclass(frozen=True)
class Alignment:
    """Result of :func:`umeyama_fit`: ``dst ~= scale * R @ src + t``; ``T`` holds ``scale * R`` and ``t``."""

    T: np.ndarray
    R: np.ndarray
    t: np.ndarray
    scale: float
    rms: float


# ---------------------------------------------------------------------------------------------- validation

def validate_R(R, name: str = "R", *, tol: float = ORTHO_TOL) -> np.ndarray:
    """Return ``R`` as a float64 3x3 copy, or raise :class:`FrameError` if it is not a proper rotation."""
    R = _as_float_array(R, name)
    if R.shape != (3, 3):
        raise FrameError(f"{name} must be a 3x3 rotation matrix, got shape {R.shape}")
    _check_rotation(R, name, tol)
    return R


def validate_T(T, name: str = "T", *, tol: float = ORTHO_TOL) -> np.ndarray:
    """Return ``T`` as a float64 4x4 copy, or raise :class:`FrameError` saying what is wrong and how to fix it.

    Checks: shape 4x4, all entries finite, bottom row ``[0, 0, 0, 1]``, rotation block orthonormal within
    ``tol`` and with determinant +1 (no reflection, no scale).  Runs on Python floats: it is on every
    ``FrameRegistry.set`` and numpy's per-call overhead would dominate a 4x4.
    """
    T = _as_float_array(T, name)
    if T.shape != (4, 4):
        raise FrameError(f"{name} must be a 4x4 homogeneous transform, got shape {T.shape}; "
                         f"build one with geometry.make_T(R, t)")
    (a, b, c, x), (d, e, f, y), (g, h, i, z), bottom = T.tolist()
    if not all(map(math.isfinite, (a, b, c, x, d, e, f, y, g, h, i, z, *bottom))):
        raise FrameError(f"{name} contains NaN or infinite values; a pose source lost tracking or "
                         f"divided by zero — skip the sample instead of storing it")
    if max(abs(bottom[0]), abs(bottom[1]), abs(bottom[2]), abs(bottom[3] - 1.0)) > tol:
        raise FrameError(f"{name} bottom row is {bottom}, expected [0, 0, 0, 1]: "
                         f"not a homogeneous rigid transform (a projection or a transposed matrix?)")
    err = max(abs(a * a + d * d + g * g - 1.0), abs(b * b + e * e + h * h - 1.0), abs(c * c + f * f + i * i - 1.0),
              abs(a * b + d * e + g * h), abs(a * c + d * f + g * i), abs(b * c + e * f + h * i))
    if err > tol:
        _check_rotation(T[:3, :3], name, tol)          # raises with the full message
    if a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g) < 0:
        _check_rotation(T[:3, :3], name, tol)
    return T


def _as_float_array(a, name: str) -> np.ndarray:
    try:
        return np.array(a, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise FrameError(f"{name} is not a numeric array ({type(a).__name__}): {exc}") from None


def _check_rotation(R: np.ndarray, name: str, tol: float) -> None:
    if not np.isfinite(R).all():
        raise FrameError(f"{name} rotation contains NaN or infinite values")
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > tol:
        raise FrameError(f"{name} rotation is not orthonormal (max |R^T R - I| = {err:.3g} > {tol:g}): it "
                         f"contains scale or shear; check the units or project it with geometry.orthonormalize")
    det = float(np.linalg.det(R))
    if det < 0:
        raise FrameError(f"{name} rotation has determinant {det:.3g}: a reflection (a left-handed frame "
                         f"or a flipped axis), not a rotation; fix the axis convention of its source")


def orthonormalize(R) -> np.ndarray:
    """The rotation nearest to a slightly non-orthonormal 3x3 ``R`` (scipy's ``Rotation.from_matrix``)."""
    R = _as_float_array(R, "R")
    if R.shape != (3, 3) or not np.isfinite(R).all() or np.linalg.det(R) <= 0:
        raise FrameError(f"cannot orthonormalize R of shape {R.shape}: need a finite 3x3 with det > 0")
    return Rotation.from_matrix(R).as_matrix()


# ------------------------------------------------------------------------------------------- construction

def make_T(R=None, t=None) -> np.ndarray:
    """4x4 transform from a rotation (3x3 matrix or ``Rotation``; default identity) and a translation (3,)."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R.as_matrix() if isinstance(R, Rotation) else validate_R(R)
    if t is not None:
        t = _as_float_array(t, "t").reshape(-1)
        if t.shape != (3,) or not np.isfinite(t).all():
            raise FrameError(f"t must be 3 finite numbers, got {t.tolist()}")
        T[:3, 3] = t
    return T


def invert(T) -> np.ndarray:
    """Closed-form rigid inverse ``[R^T, -R^T t]`` (exact and faster than a general inverse); batches ok."""
    T = np.asarray(T, dtype=np.float64)
    out = np.zeros_like(T)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -(Rt @ T[..., :3, 3, None])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def compose(*Ts) -> np.ndarray:
    """Product ``Ts[0] @ Ts[1] @ ...``: ``compose(T_a_b, T_b_c) == T_a_c``.  No argument gives identity."""
    if not Ts:
        return np.eye(4)
    return reduce(np.matmul, (np.asarray(T, dtype=np.float64) for T in Ts))


def apply(T, points) -> np.ndarray:
    """Map points (N, 3) or (3,) from T's source frame into its target frame."""
    T = np.asarray(T, dtype=np.float64)
    p = np.asarray(points, dtype=np.float64)
    return p @ T[:3, :3].T + T[:3, 3]


def T_from_rvec_tvec(rvec, tvec) -> np.ndarray:
    """4x4 from OpenCV's Rodrigues rotation vector and translation (any of shapes (3,), (3, 1), (1, 3))."""
    rvec = _as_float_array(rvec, "rvec").reshape(-1)
    tvec = _as_float_array(tvec, "tvec").reshape(-1)
    if rvec.shape != (3,) or tvec.shape != (3,):
        raise FrameError(f"rvec and tvec must each hold 3 numbers, got {rvec.size} and {tvec.size}")
    if not (np.isfinite(rvec).all() and np.isfinite(tvec).all()):
        raise FrameError("rvec/tvec contain NaN or infinite values (a failed solvePnP?)")
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rvec).as_matrix()
    T[:3, 3] = tvec
    return T


def Ts_from_rvecs_tvecs(rvecs, tvecs) -> np.ndarray:
    """``T_from_rvec_tvec`` of N poses at once (N, 4, 4), e.g. a calibration's per-view extrinsics: one rotation
    call for all of them (scipy's ``Rotation`` costs ~20-40 us per call, whatever its length)."""
    r = _as_float_array(rvecs, "rvecs").reshape(-1, 3)
    t = _as_float_array(tvecs, "tvecs").reshape(-1, 3)
    if len(r) != len(t):
        raise FrameError(f"{len(r)} rotation vectors but {len(t)} translations")
    if not (np.isfinite(r).all() and np.isfinite(t).all()):
        raise FrameError("rvecs/tvecs contain NaN or infinite values (a failed solve?)")
    T = np.tile(np.eye(4), (len(r), 1, 1))
    T[:, :3, :3], T[:, :3, 3] = Rotation.from_rotvec(r).as_matrix(), t
    return T


def rvec_tvec_from_T(T) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV ``(rvec, tvec)``, each shape (3,) float64 (OpenCV functions accept that shape)."""
    T = validate_T(T)
    # validate_T checked the block is a rotation, so SciPy's re-orthonormalisation (5x the cost) is skipped
    return Rotation.from_matrix(T[:3, :3], assume_valid=True).as_rotvec(), T[:3, 3].copy()


def T_from_quat_t(q, t) -> np.ndarray:
    """4x4 from a scalar-last quaternion ``(x, y, z, w)`` (normalised here) and a translation."""
    q = _as_float_array(q, "q").reshape(-1)
    if q.shape != (4,) or not np.isfinite(q).all() or np.linalg.norm(q) < 1e-12:
        raise FrameError(f"q must be 4 finite numbers (x, y, z, w) with non-zero norm, got {q.tolist()}")
    return make_T(Rotation.from_quat(q), t)


def quat_t_from_T(T) -> tuple[np.ndarray, np.ndarray]:
    """Scalar-last unit quaternion ``(x, y, z, w)`` with ``w >= 0`` and translation of ``T``."""
    T = validate_T(T)
    q = Rotation.from_matrix(T[:3, :3]).as_quat(canonical=True)
    return q, T[:3, 3].copy()


# ------------------------------------------------------------------------------------------------- errors

def _rot_block(M, name: str = "R", *, check: bool = True) -> np.ndarray:
    """The rotation block of 3x3 rotations or 4x4 transforms (batches too); FrameError for anything that is
    not a rotation, so an error metric is never computed from garbage."""
    M = np.asarray(M, dtype=np.float64)
    if M.shape[-2:] == (4, 4):
        M = M[..., :3, :3]
    elif M.shape[-2:] != (3, 3):
        raise FrameError(f"expected a 3x3 rotation or a 4x4 transform, got shape {M.shape}")
    if not check:
        return M
    if not np.isfinite(M).all():
        raise FrameError(f"{name} contains NaN or infinite values")
    err = np.abs(np.swapaxes(M, -1, -2) @ M - np.eye(3)).max(initial=0.0)
    if err > _METRIC_TOL or (M.size and np.linalg.det(M).min() < 0):
        raise FrameError(f"{name} is not a rotation (max |R^T R - I| = {err:.3g}, or a reflection); "
                         f"pass rotation matrices or rigid 4x4 transforms")
    return M


def rotation_error_deg(R, R_gt):
    """Angle (degrees) of ``R^T R_gt`` as in the papers: ``arccos((tr(R^T R_gt) - 1) / 2)``, argument clipped
    to [-1, 1].  Accepts 3x3 rotations or 4x4 transforms, and batches (..., 3, 3) giving an array."""
    A, B = _rot_block(R, "R"), _rot_block(R_gt, "R_gt")
    tr = np.einsum("...ij,...ij->...", A, B)  # tr(A^T B) without forming the product
    ang = np.degrees(np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0)))
    return float(ang) if np.ndim(ang) == 0 else ang


def translation_error(t, t_gt):
    """Euclidean distance between two translations (3,) or between the translations of two 4x4s."""
    a, b = np.asarray(t, dtype=np.float64), np.asarray(t_gt, dtype=np.float64)
    if a.shape[-2:] == (4, 4):
        a = a[..., :3, 3]
    if b.shape[-2:] == (4, 4):
        b = b[..., :3, 3]
    if a.shape[-1:] != (3,) or b.shape[-1:] != (3,):
        raise FrameError(f"translation_error needs (..., 3) vectors or 4x4 transforms, got {a.shape}, {b.shape}")
    d = np.linalg.norm(a - b, axis=-1)
    return float(d) if np.ndim(d) == 0 else d


# ---------------------------------------------------------------------------------------------- alignment

def umeyama_fit(src, dst, scale: bool = False) -> Alignment:
    """Least-squares ``dst ~= s R src + t`` for corresponding points (N >= 3, not collinear) — Umeyama 1991.

    The rotation comes from scipy's ``Rotation.align_vectors`` on the centred points (the same SVD
    solution, reflection-safe); the optimal scale is ``sum(dst_c . R src_c) / sum |src_c|^2``.
    """
    P = _as_float_array(src, "src")
    Q = _as_float_array(dst, "dst")
    if P.ndim != 2 or P.shape[1] != 3 or P.shape != Q.shape:
        raise FrameError(f"umeyama needs two (N, 3) arrays of corresponding points, got {P.shape} and {Q.shape}")
    if len(P) < 3:
        raise FrameError(f"umeyama needs at least 3 point pairs, got {len(P)}")
    if not (np.isfinite(P).all() and np.isfinite(Q).all()):
        raise FrameError("umeyama input contains NaN or infinite points; drop those samples first")
    mp, mq = P.mean(axis=0), Q.mean(axis=0)
    Pc, Qc = P - mp, Q - mq
    for arr, nm in ((Pc, "src"), (Qc, "dst")):
        sv = np.linalg.svd(arr, compute_uv=False)
        if sv[0] == 0 or sv[1] <= 1e-9 * sv[0]:
            raise FrameError(f"umeyama: {nm} points are collinear or identical; the rotation about their "
                             f"line is undetermined — use a trajectory that turns")
    rot, _ = Rotation.align_vectors(Qc, Pc)
    R = rot.as_matrix()
    RP = Pc @ R.T
    s = float(np.sum(Qc * RP) / np.sum(Pc * Pc)) if scale else 1.0
    t = mq - s * (R @ mp)
    T = np.eye(4)
    T[:3, :3] = s * R
    T[:3, 3] = t
    rms = float(np.sqrt(np.mean(np.sum((Q - (s * P @ R.T + t)) ** 2, axis=1))))
    return Alignment(T=T, R=R, t=t, scale=s, rms=rms)


def umeyama(src, dst, scale: bool = False) -> np.ndarray:
    """4x4 mapping ``src`` points onto ``dst`` (``dst ~= T @ src``); rigid unless ``scale`` (then the upper
    3x3 is ``s R``).  Use :func:`umeyama_fit` for the scale, rotation and RMS residual separately."""
    return umeyama_fit(src, dst, scale).T


def mean_rotation(Rs, weights: Sequence[float] | None = None) -> np.ndarray:
    """Chordal L2 mean of rotations (N, 3, 3), transforms (N, 4, 4) or a ``Rotation`` (scipy ``mean``)."""
    if isinstance(Rs, Rotation):
        rot = Rs
    else:
        M = _rot_block(_as_float_array(Rs, "Rs"), check=False)  # checked one by one below
        if M.ndim != 3 or len(M) == 0:
            raise FrameError(f"mean_rotation needs a non-empty stack (N, 3, 3), got shape {M.shape}")
        for i, R in enumerate(M):
            _check_rotation(R, f"Rs[{i}]", ORTHO_TOL)
        rot = Rotation.from_matrix(M)
    return rot.mean(weights=weights).as_matrix()


def mean_T(Ts: Iterable, weights: Sequence[float] | None = None) -> np.ndarray:
    """Average pose of transforms (N, 4, 4): chordal mean rotation and (weighted) mean translation."""
    M = _as_float_array(list(Ts) if not isinstance(Ts, np.ndarray) else Ts, "Ts")
    if M.ndim != 3 or M.shape[1:] != (4, 4) or len(M) == 0:
        raise FrameError(f"mean_T needs a non-empty stack (N, 4, 4), got shape {M.shape}")
    out = np.eye(4)
    out[:3, :3] = mean_rotation(M, weights)
    out[:3, 3] = np.average(M[:, :3, 3], axis=0, weights=weights)
    return out


# ------------------------------------------------------------------------------------------ interpolation

def quat_from_R(R) -> tuple[float, float, float, float]:
    """Unit quaternion ``(x, y, z, w)`` of one rotation matrix (Shepperd's method on Python floats).

    Hand-written because ``Rotation.from_matrix`` costs ~40 us per call in scipy 1.17 and the registry
    converts every dynamic sample; :func:`quat_t_from_T` is the scipy-based general version.
    """
    (a, b, c), (d, e, f), (g, h, i) = np.asarray(R, dtype=np.float64)[:3, :3].tolist()
    tr = a + e + i
    if tr >= a and tr >= e and tr >= i:
        s = 2.0 * math.sqrt(max(1.0 + tr, 0.0))
        q = ((h - f) / s, (c - g) / s, (d - b) / s, 0.25 * s)
    elif a >= e and a >= i:
        s = 2.0 * math.sqrt(max(1.0 + a - e - i, 0.0))
        q = (0.25 * s, (b + d) / s, (c + g) / s, (h - f) / s)
    elif e >= i:
        s = 2.0 * math.sqrt(max(1.0 + e - a - i, 0.0))
        q = ((b + d) / s, 0.25 * s, (f + h) / s, (c - g) / s)
    else:
        s = 2.0 * math.sqrt(max(1.0 + i - a - e, 0.0))
        q = ((c + g) / s, (f + h) / s, 0.25 * s, (d - b) / s)
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return q[0] / n, q[1] / n, q[2] / n, q[3] / n


def R_from_quat(q) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of unit quaternions (..., 4) ``(x, y, z, w)``, vectorised numpy
    (scipy's ``Rotation.from_quat(...).as_matrix()`` has ~20 us fixed overhead per call)."""
    q = np.asarray(q, dtype=np.float64)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz, wx, wy, wz = x * y, x * z, y * z, w * x, w * y, w * z
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (yy + zz)
    R[..., 0, 1] = 2 * (xy - wz)
    R[..., 0, 2] = 2 * (xz + wy)
    R[..., 1, 0] = 2 * (xy + wz)
    R[..., 1, 1] = 1 - 2 * (xx + zz)
    R[..., 1, 2] = 2 * (yz - wx)
    R[..., 2, 0] = 2 * (xz - wy)
    R[..., 2, 1] = 2 * (yz + wx)
    R[..., 2, 2] = 1 - 2 * (xx + yy)
    return R


def slerp_quat(q0, q1, alpha) -> np.ndarray:
    """Vectorised shortest-arc slerp of scalar-last unit quaternions (..., 4) at fractions ``alpha`` (...)."""
    q0 = np.asarray(q0, dtype=np.float64)
    q1 = np.asarray(q1, dtype=np.float64)
    a = np.asarray(alpha, dtype=np.float64)[..., None]
    d = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(d < 0.0, -q1, q1)
    d = np.abs(d)
    theta = np.arccos(np.minimum(d, 1.0))
    sin_t = np.sin(theta)
    near = sin_t < 1e-9
    safe = np.where(near, 1.0, sin_t)
    w0 = np.where(near, 1.0 - a, np.sin((1.0 - a) * theta) / safe)
    w1 = np.where(near, a, np.sin(a * theta) / safe)
    q = w0 * q0 + w1 * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def interpolate(T0, T1, alpha: float) -> np.ndarray:
    """Pose between ``T0`` (alpha 0) and ``T1`` (alpha 1): rotation by slerp along the shortest arc,
    translation linearly.  alpha outside [0, 1] extrapolates along the same geodesic."""
    T0 = validate_T(T0, "T0")
    T1 = validate_T(T1, "T1")
    alpha = float(alpha)
    if not math.isfinite(alpha):
        raise FrameError(f"interpolation fraction must be finite, got {alpha}")
    r0 = Rotation.from_matrix(T0[:3, :3])
    r1 = Rotation.from_matrix(T1[:3, :3])
    out = np.eye(4)
    out[:3, :3] = (r0 * Rotation.from_rotvec(alpha * (r0.inv() * r1).as_rotvec())).as_matrix()
    out[:3, 3] = (1.0 - alpha) * T0[:3, 3] + alpha * T1[:3, 3]
    return out
