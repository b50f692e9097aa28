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

from dataclasses import dataclass, field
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
    T: np.ndarray | None  # None when OpenCV failed on these poses (``failure`` says why)
    T_other: np.ndarray | None
    residual_rotation_deg: float
    residual_translation_m: float
    failure: str = ""
    reprojection_rms_px: float | None = None  # the reprojection refinement's RMS over every corner
    meta: dict = field(default_factory=dict)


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
                   setup: str = "eye_in_hand", methods: Sequence[str] | None = None) -> dict[str, HandEyeSolution]:
    """Each method's solution by name (all of HAND_EYE_METHODS and ROBOT_WORLD_METHODS unless ``methods``); a method
    OpenCV fails on comes back with ``T`` None and the reason; ConfigError when there are too few poses or every
    method failed."""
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
    wanted = list(methods) if methods is not None else [*HAND_EYE_METHODS, *ROBOT_WORLD_METHODS]
    out: dict[str, HandEyeSolution] = {}
    inv_h = [invert(T) for T in hands]  # robot-world wants base -> gripper
    for name in wanted:
        try:
            if name in HAND_EYE_METHODS:
                R, t = cv2.calibrateHandEye(R_h, t_h, R_c, t_c, method=HAND_EYE_METHODS[name])
                X, other = _T(R, t), None
            else:
                R_bw, t_bw, R_gc, t_gc = cv2.calibrateRobotWorldHandEye(
                    R_c, t_c, [T[:3, :3] for T in inv_h], [T[:3, 3].reshape(3, 1) for T in inv_h],
                    method=ROBOT_WORLD_METHODS[name])
                X = invert(_T(R_gc, t_gc))  # T_gripper_camera
                other = invert(_T(R_bw, t_bw))  # base2world is T_board_base (world = the board)
        except cv2.error as exc:
            out[name] = HandEyeSolution(name, None, None, float("nan"), float("nan"),
                                        str(exc).strip().splitlines()[-1][:160])
            continue
        if not np.all(np.isfinite(X)):
            out[name] = HandEyeSolution(name, None, None, float("nan"), float("nan"), "non-finite solution")
            continue
        out[name] = HandEyeSolution(name, X, other, *residuals(A, B, X, setup))
    if all(s.T is None for s in out.values()):
        raise ConfigError(f"hand-eye: every method failed on these {len(A)} poses ({out[wanted[0]].failure}); "
                          f"rotate the hand about at least two axes between poses")
    return out


def refine_reprojection(T_base_hand: Sequence[np.ndarray], object_points: Sequence[np.ndarray],
                        image_points: Sequence[np.ndarray], K: np.ndarray, dist: np.ndarray, X0: np.ndarray,
                        other0: np.ndarray, *, setup: str = "eye_in_hand",
                        T_camera_board: Sequence[np.ndarray] | None = None,
                        refine_intrinsics: bool = False) -> HandEyeSolution:
    """The mount and the board pose that minimise the re-projection error of every board corner in every view.

    Written here because OpenCV's hand-eye methods fit pose residuals (AX = XB), where each board pose's
    orientation error (a small board at arm's length: ~0.1 deg) becomes millimetres of relative translation;
    fitting the corners themselves through the robot's poses (as Strobl & Hirzinger 2006 do) averages those out.
    ``X0`` / ``other0``: a starting solution (a robot-world method's ``T`` and ``T_other``); the AX = XB residuals
    are computed against the measured ``T_camera_board`` when given (else NaN).  With ``refine_intrinsics``
    fx and fy are estimated too (principal point and distortion kept: the principal point trades off against
    the mount's rotation in this fit): the robot's known motions fix the scale a board-only
    calibration leaves to the focal length; the refined K is in ``meta["K"]``.  Eye-in-hand:
    T_camera_board_i = (T_base_hand_i X)^-1 T_base_board; eye-to-hand: X^-1 T_base_hand_i T_hand_board.
    """
    from scipy.optimize import least_squares

    hands = [np.asarray(T, dtype=np.float64) for T in T_base_hand]
    objs = [np.asarray(o, dtype=np.float64).reshape(-1, 3) for o in object_points]
    imgs = [np.asarray(i, dtype=np.float64).reshape(-1, 2) for i in image_points]

    K0 = np.asarray(K, dtype=np.float64)

    def unpack(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return (_T(Rotation.from_rotvec(x[:3]).as_matrix(), x[3:6]),
                _T(Rotation.from_rotvec(x[6:9]).as_matrix(), x[9:12]))

    def intrinsics(x: np.ndarray) -> np.ndarray:
        if not refine_intrinsics:
            return K0
        Kx = K0.copy()
        Kx[0, 0], Kx[1, 1] = x[12:14]
        return Kx

    def camera_board(X: np.ndarray, Z: np.ndarray, H: np.ndarray) -> np.ndarray:
        return invert(H @ X) @ Z if setup == "eye_in_hand" else invert(X) @ H @ Z

    def fun(x: np.ndarray) -> np.ndarray:
        X, Z = unpack(x)
        Kx = intrinsics(x)
        out = []
        for H, o, i in zip(hands, objs, imgs):
            T = camera_board(X, Z, H)
            rvec, _ = cv2.Rodrigues(T[:3, :3])
            out.append((cv2.projectPoints(o, rvec, T[:3, 3], Kx, dist)[0].reshape(-1, 2) - i).ravel())
        return np.concatenate(out)

    x0 = np.concatenate([Rotation.from_matrix(X0[:3, :3]).as_rotvec(), X0[:3, 3],
                         Rotation.from_matrix(other0[:3, :3]).as_rotvec(), other0[:3, 3]])
    if refine_intrinsics:
        x0 = np.concatenate([x0, [K0[0, 0], K0[1, 1]]])
    sol = least_squares(fun, x0, method="lm", x_scale="jac")
    X, Z = unpack(sol.x)
    rms = float(np.sqrt(np.mean(np.sum(sol.fun.reshape(-1, 2) ** 2, axis=1))))
    rot, trans = (float("nan"), float("nan")) if T_camera_board is None else \
        residuals(hands, list(T_camera_board), X, setup)
    meta = {"K": intrinsics(sol.x).tolist()} if refine_intrinsics else {}
    return HandEyeSolution("reprojection", X, Z, rot, trans, reprojection_rms_px=rms, meta=meta)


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
