"""The peer: OpenCV's hand-eye calibration with the nominal kinematics, on the same sweep data.

The dVRK's own registration tool solves AX = XB with the robot's nominal forward kinematics.  Here the same
is done with OpenCV on step 2's samples (the tracker in the role of the static camera, the tooltip marker Mt
as the target the gripper carries): ``cv2.calibrateHandEye`` eye-to-hand (the FK inverted, so it returns
g_PN) with every method, and ``cv2.calibrateRobotWorldHandEye`` (g_NP and g_MtTip together).  Each gives a
g_PC = g_PN g_NMc g_McC with the same snapshot and step 1, so the comparison isolates what step 2's
identification buys; the robot then reaches with its nominal model.
"""

from __future__ import annotations

import cv2
import numpy as np

from surgapp.geometry import invert
from surgapp.kinematics.dh import DHTable

HAND_EYE = {"tsai": cv2.CALIB_HAND_EYE_TSAI, "park": cv2.CALIB_HAND_EYE_PARK, "horaud": cv2.CALIB_HAND_EYE_HORAUD,
            "andreff": cv2.CALIB_HAND_EYE_ANDREFF, "daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS}
ROBOT_WORLD = {"shah": cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH, "li": cv2.CALIB_ROBOT_WORLD_HAND_EYE_LI}


def _T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, np.asarray(t).reshape(3)
    return T


def _Rs(T: np.ndarray) -> list[np.ndarray]:
    return [np.ascontiguousarray(R) for R in T[:, :3, :3]]


def _ts(T: np.ndarray) -> list[np.ndarray]:
    return [np.ascontiguousarray(t.reshape(3, 1)) for t in T[:, :3, 3]]


def base_in_tracker(Q: np.ndarray, T_N_Mt: np.ndarray, nominal: DHTable, *, max_samples: int = 60) -> dict[str, np.ndarray]:
    """g_NP per OpenCV method from joint samples Q (n, 6) and the tracker's Mt poses (n, 4, 4).

    OpenCV's AX = XB solvers use every pair of poses (their time grows with n squared: 205 samples took
    3-9 s per method here), so at most ``max_samples`` evenly spaced samples of the sweeps are used.
    """
    if len(Q) > max_samples:
        pick = np.round(np.linspace(0, len(Q) - 1, max_samples)).astype(int)
        Q, T_N_Mt = Q[pick], T_N_Mt[pick]
    FK = np.array([nominal.fk(q) for q in Q])  # T_P_tip
    inv_FK = np.array([invert(T) for T in FK])  # T_tip_P: eye-to-hand passes these as "gripper2base"
    out = {}
    for name, method in HAND_EYE.items():
        R, t = cv2.calibrateHandEye(_Rs(inv_FK), _ts(inv_FK), _Rs(T_N_Mt), _ts(T_N_Mt), method=method)
        out[f"handeye_{name}"] = invert(_T(R, t))  # the result is g_PN
    inv_M = np.array([invert(T) for T in T_N_Mt])  # T_Mt_N: "world2cam" with Mt as the camera, N as the world
    for name, method in ROBOT_WORLD.items():
        R_bw, t_bw, _, _ = cv2.calibrateRobotWorldHandEye(_Rs(inv_M), _ts(inv_M), _Rs(inv_FK), _ts(inv_FK),
                                                          method=method)
        out[f"robotworld_{name}"] = _T(R_bw, t_bw)  # base2world = g_NP
    return out
