"""Paper 004's frames (IV-A) as registry edges, and its equations 1, 3 and 4 as registry lookups.

Frames: C (camera optical frame), Mc (marker on the camera), P (PSM base at the RCM), Mp (marker on the
PSM base), D (calibration board), Md (marker on the board), Mt (marker on the tooltip), N (the tracker).
The tracker publishes the measured edges N -> Mc, Mp, Md, Mt (its tool names are the paper's marker
names); the calibration adds the static edges Mc -> C (step 1), Mp -> P (step 2) and Md -> D (eq. 2, the
board's machined offset).  Then every transform the paper names is a lookup: ``lookup(X, Y)`` = g_XY.
"""

from __future__ import annotations

from typing import Any

import numpy as np

C, MC, P, MP, D, MD, MT, N = "C", "Mc", "P", "Mp", "D", "Md", "Mt", "N"
MARKERS = (MC, MP, MD, MT)
SOURCE = "dvrk_calib"


def g(frames: Any, a: str, b: str, stamp: float | None = None) -> np.ndarray:
    """g_ab = T_a_b from the registry (at ``stamp`` when given: interpolated between tracker samples)."""
    return frames.lookup(a, b) if stamp is None else frames.lookup(a, b, stamp=stamp)


def eq1(T_N_X: np.ndarray, T_N_Y: np.ndarray) -> np.ndarray:
    """Eq. 1: g_XY = inv(g_NX) g_NY from one tracker reading of two markers."""
    return np.linalg.solve(T_N_X, T_N_Y)


def eq3(T_Mp_P: np.ndarray, T_Mp_Mc: np.ndarray, T_Mc_C: np.ndarray) -> np.ndarray:
    """Eq. 3: g_PC = inv(g_MpP) g_MpMc g_McC."""
    return np.linalg.solve(T_Mp_P, T_Mp_Mc @ T_Mc_C)


def eq4(T_Md_Mc: np.ndarray, T_Md_D: np.ndarray, T_D_C: np.ndarray) -> np.ndarray:
    """Eq. 4: g_McC = inv(g_MdMc) g_MdD g_DC (one board sample)."""
    return np.linalg.solve(T_Md_Mc, T_Md_D @ T_D_C)


def set_board_offset(frames: Any, T_Md_D: np.ndarray) -> None:
    """Eq. 2: the board's machined marker-to-grid transform, static."""
    frames.set(MD, D, T_Md_D, static=True, source=f"{SOURCE} eq. 2")


def set_camera_marker(frames: Any, T_Mc_C: np.ndarray) -> None:
    """Step 1's result g_McC, static (valid while the marker stays on the camera)."""
    frames.set(MC, C, T_Mc_C, static=True, source=f"{SOURCE} step 1")


def set_base_marker(frames: Any, T_Mp_P: np.ndarray) -> None:
    """Step 2's result g_MpP, static (valid while the marker stays on the PSM base)."""
    frames.set(MP, P, T_Mp_P, static=True, source=f"{SOURCE} step 2")


def hand_eye(frames: Any) -> np.ndarray:
    """g_PC through the registry: eq. 3 with the latest g_NMc, g_NMp (step 3's snapshot)."""
    return frames.lookup(P, C)
