"""Synthetic measurements with known truth (no world): board samples for step 1 and sweep samples for step 2,
read by a Polaris-like tracker.  For the benchmark and the tests; the simulation proper is the session."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from surgapp.kinematics.dh import DHTable

from surgapp_dvrk_calib.frames import eq1
from surgapp_dvrk_calib.step1_camera_marker import BoardSample
from surgapp_dvrk_calib.step2_kinematics import SweepSample, plan_sweeps

PAPER_G_MDD = np.array([[0, 0, -1, 0], [-1, 0, 0, -0.08], [0, 1, 0, 0], [0, 0, 0, 1.0]])


def pose(rotvec, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


def noisy(rng: np.random.Generator, T: np.ndarray, sigma_m: float = 0.00025, sigma_rad: float = 0.005) -> np.ndarray:
    """A Polaris-like reading: 3D RMS sigma_m in position, sigma_rad in orientation."""
    out = T.copy()
    out[:3, 3] += rng.normal(0, sigma_m / np.sqrt(3), 3)
    out[:3, :3] = Rotation.from_rotvec(rng.normal(0, sigma_rad / np.sqrt(3), 3)).as_matrix() @ T[:3, :3]
    return out


def board_samples(rng: np.random.Generator, T_Mc_C: np.ndarray, n: int, outliers: int = 0) -> list[BoardSample]:
    """Board poses in view 12 cm from the camera; PnP noise 0.1 mm / 0.05 deg; the first ``outliers`` 2 cm off."""
    T_N_Mc = pose([0.1, 2.5, 0.2], [0.2, 0.1, 1.3])
    out = []
    for i in range(n):
        T_C_D = pose(rng.normal(0, 0.3, 3) + [np.pi, 0, 0], [rng.normal(0, 0.02), rng.normal(0, 0.02), 0.12])
        T_N_Md = T_N_Mc @ T_Mc_C @ T_C_D @ np.linalg.inv(PAPER_G_MDD)
        T_D_C = np.linalg.inv(noisy(rng, T_C_D, 1e-4, np.radians(0.05)))
        if i < outliers:  # a corner mix-up
            T_D_C = T_D_C @ pose([0, 0, 0], [0.02, 0, 0])
        out.append(BoardSample(T_D_C, eq1(noisy(rng, T_N_Md), noisy(rng, T_N_Mc)), float(i), 0.2, 20))
    return out


def sweep_samples(rng: np.random.Generator, true: DHTable, T_N_P: np.ndarray, T_tip_Mt: np.ndarray,
                  T_P_Mp: np.ndarray, *, drop: tuple[str, ...] = (), seed: int = 0) -> list[SweepSample]:
    """The default sweep plan run on the ``true`` arm, Mt and Mp read by the tracker."""
    stops = plan_sweeps(np.vstack([true.limits, [[-0.3, 1.4]]]), seed=seed)
    T_N_Mp = T_N_P @ T_P_Mp
    return [SweepSample(s.sweep, s.q[:6], noisy(rng, T_N_P @ true.fk(s.q[:6]) @ T_tip_Mt), noisy(rng, T_N_Mp))
            for s in stops if s.sweep not in drop]
