"""Numeric inverse kinematics shared by real and simulated robots: projected Levenberg-Marquardt on the
pose residual, the acceptance tolerances every IK is verified against, and a timing helper for bench/.
"""

from __future__ import annotations

import math
import time
from typing import Callable

import numpy as np

from surgapp.geometry import rotation_error_deg, translation_error


def pose_error(T: np.ndarray, T_target: np.ndarray) -> tuple[float, float]:
    """(position error in m, rotation error in deg) between two poses (a target that is not a rigid
    transform is a FrameError naming it)."""
    return translation_error(T, T_target), rotation_error_deg(T, T_target)


#: IK acceptance: the verified residual must be within these (spec: 1 mm / 0.5 deg).
POS_TOL, ROT_TOL_DEG = 1e-3, 0.5
#: Residual weight of rotation (m per rad) so 1 mm and 0.5 deg count the same.
ROT_WEIGHT = POS_TOL / math.radians(ROT_TOL_DEG)


def log_so3(R: np.ndarray) -> np.ndarray:
    """Rotation vector of R (axis * angle, rad)."""
    cos = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    angle = math.acos(cos)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if angle < 1e-8:
        return w / 2.0
    if math.pi - angle < 1e-6:  # near pi the antisymmetric part vanishes: use scipy's robust path
        from scipy.spatial.transform import Rotation
        return Rotation.from_matrix(R).as_rotvec()
    return w * (angle / (2.0 * math.sin(angle)))


def projected_lm(fk_jacobian: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]], T: np.ndarray,
                 q0: np.ndarray, limits: np.ndarray, *, iterations: int = 100) -> np.ndarray:
    """Damped least squares on [position error (m), ROT_WEIGHT x rotation vector] with clipping to limits.

    ``fk_jacobian(q)`` returns (T_base_link, 6 x n geometric Jacobian [linear; angular]).  For the
    Panda, pybullet's null-space IK alone met 1 mm / 0.5 deg on under 15 % of random targets here, so
    it is only the first guess and this does the work.  Hand-written because scipy's bounded
    ``least_squares`` spent ~0.6 ms of wrapper overhead per Jacobian call here, 10x the kinematics.
    """
    lo, hi = limits[:, 0], limits[:, 1]
    R_t_T = T[:3, :3].T

    def evaluate(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        F, J = fk_jacobian(q)
        r = np.concatenate([F[:3, 3] - T[:3, 3], ROT_WEIGHT * log_so3(R_t_T @ F[:3, :3])])
        return r, np.vstack([J[:3], ROT_WEIGHT * (R_t_T @ J[3:])])

    q = np.clip(np.asarray(q0, float), lo, hi)
    r, J = evaluate(q)
    cost, lam = float(r @ r), 1e-4
    eye = np.eye(q.size)
    stalled = 0
    for _ in range(iterations):
        if cost < (0.01 * POS_TOL) ** 2 or stalled >= 4:  # converged, or stuck in a local minimum
            break
        A = J.T @ J
        step = -np.linalg.solve(A + lam * (np.diag(np.diag(A)) + 1e-9 * eye), J.T @ r)
        q_new = np.clip(q + step, lo, hi)
        r_new, J_new = evaluate(q_new)
        cost_new = float(r_new @ r_new)
        if cost_new < cost:
            stalled = stalled + 1 if cost - cost_new < 1e-3 * cost else 0
            q, r, J, cost, lam = q_new, r_new, J_new, cost_new, max(lam / 3.0, 1e-9)
        else:
            lam *= 5.0
            if lam > 1e6:
                break
    return q



def time_ik(limits: np.ndarray, fk: Callable[[np.ndarray], np.ndarray], ik: Callable[[np.ndarray], np.ndarray],
            n: int = 50, seed: int = 0) -> dict[str, float]:
    """Time ``ik`` on ``n`` reachable targets (``fk`` of seeded random joints within ``limits``): for bench/.

    Returns mean and median ms per solve, the success rate and the worst verified residual (mm, deg).
    """
    from surgapp.errors import MotionRefused

    rng = np.random.default_rng(seed)
    times, worst_mm, worst_deg, ok = [], 0.0, 0.0, 0
    for _ in range(n):
        T = fk(rng.uniform(limits[:, 0], limits[:, 1]))
        t0 = time.perf_counter()
        try:
            q = ik(T)
            ok += 1
            mm, deg = pose_error(fk(q), T)
            worst_mm, worst_deg = max(worst_mm, mm * 1000), max(worst_deg, deg)
        except MotionRefused:
            pass
        times.append(time.perf_counter() - t0)
    return {"mean_ms": 1000 * float(np.mean(times)), "median_ms": 1000 * float(np.median(times)),
            "success": ok / max(n, 1), "worst_mm": worst_mm, "worst_deg": worst_deg, "n": n}

