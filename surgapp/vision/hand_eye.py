"""Hand-eye calibration (AX = XB) with OpenCV: every ``cv2.calibrateHandEye`` method and both
``cv2.calibrateRobotWorldHandEye`` methods on one pose set, with their consistency residuals, and a check
that the pose set constrains the problem.

Names follow the registry (``T_a_b`` maps b into a).  The "hand" is whatever carries the camera (or the
board) and is measured: a robot's flange (``T_base_flange`` from kinematics) or a tracked tool
(``T_tracker_tool``); the pose lists name it ``T_base_hand``.

- ``eye_in_hand``: the camera rides on the hand, the board is fixed in the world; the result is
  ``T_hand_camera`` (``T_flange_camera``), and the robot-world methods also give ``T_base_board``.
- ``eye_to_hand``: the camera is fixed, the board rides on the hand; the result is ``T_base_camera``
  (OpenCV solves it when given the inverse hand poses), robot-world also ``T_hand_board``.

A pose set is degenerate when the relative rotations between poses are small or all about parallel
axes (one rotation axis leaves the translation along it unobservable: Tsai & Lenz 1989); ``pose_spread``
measures both and ``spread_warning`` says so with the numbers.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from surgapp.errors import ConfigError
from surgapp.geometry import invert

HAND_EYE_METHODS = {"tsai": cv2.CALIB_HAND_EYE_TSAI, "park": cv2.CALIB_HAND_EYE_PARK,
                    "horaud": cv2.CALIB_HAND_EYE_HORAUD, "andreff": cv2.CALIB_HAND_EYE_ANDREFF,
                    "daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS}
ROBOT_WORLD_METHODS = {"shah": cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH, "li": cv2.CALIB_ROBOT_WORLD_HAND_EYE_LI}
SETUPS = ("eye_in_hand", "eye_to_hand")
MIN_POSES = 3
#: Below these the pose set is reported as degenerate.
MIN_ROTATION_DEG = 10.0  # largest relative rotation between two poses
MIN_AXIS_SPREAD = 0.15  # second singular value / first of the relative rotation axes


@dataclass(frozen=True)
class HandEyeSolution:
    """One method's answer: ``T`` (the mount: T_hand_camera or T_base_camera), for robot-world methods also
    ``T_other`` (T_base_board or T_hand_board), and the AX = XB residual RMS over all pose pairs."""

    method: str
    T: np.ndarray
    T_other: np.ndarray | None
    residual_rotation_deg: float
    residual_translation_m: float


@dataclass(frozen=True)
class PoseSpread:
    """How well a pose set constrains hand-eye: largest relative rotation and spread of its axes."""

    max_rotation_deg: float
    axis_spread: float  # 0: all relative rotations about one axis; 1: axes spread in a plane or more
    poses: int

    @property
    def degenerate(self) -> bool:
        return self.poses < MIN_POSES or self.max_rotation_deg < MIN_ROTATION_DEG or self.axis_spread < MIN_AXIS_SPREAD


def solve_hand_eye(T_base_hand: Sequence[np.ndarray], T_camera_board: Sequence[np.ndarray], *,
                   setup: str = "eye_in_hand") -> dict[str, HandEyeSolution]:
    """Every method's solution, by name (HAND_EYE_METHODS then ROBOT_WORLD_METHODS); ConfigError when the poses
    cannot be solved (too few, or OpenCV refuses them)."""
    if setup not in SETUPS:
        raise ConfigError(f"hand-eye setup {setup!r} is not one of {', '.join(SETUPS)}")
    A = [np.asarray(T, dtype=np.float64) for T in T_base_hand]
    B = [np.asarray(T, dtype=np.float64) for T in T_camera_board]
    if len(A) != len(B):
        raise ValueError("T_base_hand and T_camera_board must have one pose each per station")
    if len(A) < MIN_POSES:
        raise ConfigError(f"hand-eye needs at least {MIN_POSES} poses with the board seen, got {len(A)}")
    hands = A if setup == "eye_in_hand" else [invert(T) for T in A]  # OpenCV's eye-to-hand trick
    R_h, t_h = [T[:3, :3] for T in hands], [T[:3, 3].reshape(3, 1) for T in hands]
    R_c, t_c = [T[:3, :3] for T in B], [T[:3, 3].reshape(3, 1) for T in B]
    out: dict[str, HandEyeSolution] = {}
    for name, flag in HAND_EYE_METHODS.items():
        try:
            R, t = cv2.calibrateHandEye(R_h, t_h, R_c, t_c, method=flag)
        except cv2.error as exc:
            raise ConfigError(f"cv2.calibrateHandEye ({name}) refused the {len(A)} poses: "
                              f"{str(exc).strip().splitlines()[-1][:120]}") from None
        X = _T(R, t)
        out[name] = HandEyeSolution(name, X, None, *residuals(A, B, X, setup))
    inv_h = [invert(T) for T in hands]  # robot-world wants base -> gripper
    for name, flag in ROBOT_WORLD_METHODS.items():
        try:
            R_bw, t_bw, R_gc, t_gc = cv2.calibrateRobotWorldHandEye(
                R_c, t_c, [T[:3, :3] for T in inv_h], [T[:3, 3].reshape(3, 1) for T in inv_h], method=flag)
        except cv2.error as exc:
            raise ConfigError(f"cv2.calibrateRobotWorldHandEye ({name}) refused the {len(A)} poses: "
                              f"{str(exc).strip().splitlines()[-1][:120]}") from None
        X = invert(_T(R_gc, t_gc))  # T_gripper_camera
        Z = _T(R_bw, t_bw)  # base (of the hand poses given) -> world (the board): T_board_base
        out[name] = HandEyeSolution(name, X, invert(Z), *residuals(A, B, X, setup))
    return out


def residuals(T_base_hand: Sequence[np.ndarray], T_camera_board: Sequence[np.ndarray], X: np.ndarray,
              setup: str = "eye_in_hand") -> tuple[float, float]:
    """RMS rotation (deg) and translation (m) of A_ij X - X B_ij over every pose pair (i < j)."""
    hands = list(T_base_hand) if setup == "eye_in_hand" else [invert(T) for T in T_base_hand]
    rot, trans = [], []
    for i in range(len(hands)):
        for j in range(i + 1, len(hands)):
            A = invert(hands[i]) @ hands[j]
            B = T_camera_board[i] @ invert(T_camera_board[j])
            D = invert(A @ X) @ (X @ B)
            rot.append(np.degrees(Rotation.from_matrix(D[:3, :3]).magnitude()))
            trans.append(np.linalg.norm((A @ X)[:3, 3] - (X @ B)[:3, 3]))
    if not rot:
        return 0.0, 0.0
    return float(np.sqrt(np.mean(np.square(rot)))), float(np.sqrt(np.mean(np.square(trans))))


def pose_spread(T_base_hand: Sequence[np.ndarray]) -> PoseSpread:
    """Largest relative rotation between any two poses and the spread of the relative rotation axes."""
    Rs = [np.asarray(T, dtype=np.float64)[:3, :3] for T in T_base_hand]
    vecs = [Rotation.from_matrix(Rs[i].T @ Rs[j]).as_rotvec() for i in range(len(Rs)) for j in range(i + 1, len(Rs))]
    if not vecs:
        return PoseSpread(0.0, 0.0, len(Rs))
    V = np.asarray(vecs)
    angles = np.linalg.norm(V, axis=1)
    big = V[angles > np.radians(1.0)]
    spread = 0.0
    if len(big) >= 2:
        axes = big / np.linalg.norm(big, axis=1, keepdims=True)
        axes *= np.sign(axes @ axes[0])[:, None]  # an axis and its negative are the same axis
        s = np.linalg.svd(axes, compute_uv=False)
        spread = float(s[1] / s[0]) if s[0] > 0 else 0.0
    return PoseSpread(float(np.degrees(angles.max())), spread, len(Rs))


def spread_warning(spread: PoseSpread) -> str | None:
    """The user-facing warning for a degenerate pose set, or None."""
    if not spread.degenerate:
        return None
    if spread.poses < MIN_POSES:
        return f"only {spread.poses} poses: hand-eye needs at least {MIN_POSES}"
    return (f"the pose set is degenerate for hand-eye (largest relative rotation {spread.max_rotation_deg:.1f} deg, "
            f"need >= {MIN_ROTATION_DEG:g}; rotation-axis spread {spread.axis_spread:.2f}, need >= "
            f"{MIN_AXIS_SPREAD:g}): rotate the hand about at least two different axes by 15-30 degrees")


def _T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=np.float64)
    T[:3, 3] = np.asarray(t, dtype=np.float64).ravel()
    return T
