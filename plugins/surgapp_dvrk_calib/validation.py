"""Validation (paper 004 V): reaching board corners seen by the camera, and the gripper's angle to the board.

Reaching: the camera finds the board's corners (g_CD), g_PC maps them into P, the PSM goes there through IK
with its (identified) kinematics; the error is the distance from the true tool tip to the true corner, with
its components in the board frame D (the paper's X/Y from carbon paper, Z from the foil descent).
Rotation: the gripper is commanded at 90, 60 or 30 degrees to the board plane (seen by the camera) at a
corner; the error is the commanded angle minus the true angle between the jaw axis and the true board.
A target IK cannot reach is refused before any motion and counted.  Truth comes from ``staging.truth``
(the simulator); a real setup measures on the board instead.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from surgapp.errors import MotionRefused
from surgapp.kinematics.fits import fit_plane
from surgapp.kinematics.psm import PsmKinematics

from surgapp_dvrk_calib.board_view import BoardPose


@dataclass(frozen=True)
class Truth:
    tip: str  # registry frame of the true tool tip
    grid: str  # registry frame of the true board frame D of the validation board


@dataclass(frozen=True)
class Reach:
    pose: int
    point: int
    error_D_mm: tuple[float, float, float]
    error_mm: float


@dataclass(frozen=True)
class Turn:
    pose: int
    commanded_deg: float
    true_deg: float

    @property
    def error_deg(self) -> float:
        return abs(self.commanded_deg - self.true_deg)


def straight_target(kin: PsmKinematics, p_P: np.ndarray) -> np.ndarray:
    """A tool-tip pose at p with the wrist straight (always reachable when the position is)."""
    T = np.eye(4)
    T[:3, 3] = p_P
    q = np.concatenate([kin.rcm_guess(T), np.zeros(3)])
    out = kin.fk(q)
    out[:3, 3] = p_P
    return out


def angled_target(p_P: np.ndarray, n_out_P: np.ndarray, angle_deg: float) -> np.ndarray:
    """A tool-tip pose at p whose jaw axis (tip z) meets the board plane at ``angle_deg``, tilted away from the
    RCM (P's origin) so the wrist bends the least."""
    n = n_out_P / np.linalg.norm(n_out_P)
    away = p_P - (p_P @ n) * n
    s = away / np.linalg.norm(away) if np.linalg.norm(away) > 1e-6 else np.cross(n, [1.0, 0.0, 0.0])
    s /= np.linalg.norm(s)
    th = math.radians(angle_deg)
    z = -math.sin(th) * n + math.cos(th) * s
    x = np.cross(n, z) if np.linalg.norm(np.cross(n, z)) > 1e-6 else np.cross(s, z)
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, np.cross(z, x), z])
    T[:3, 3] = p_P
    return T


def pick_points(ids: np.ndarray, n: int) -> np.ndarray:
    """``n`` of the detected corner indices, spread evenly over them (all when fewer)."""
    order = np.argsort(ids)
    if len(order) <= n:
        return order
    return order[np.round(np.linspace(0, len(order) - 1, n)).astype(int)]


class Validator:
    """Runs reaching and rotation trials against one hand-eye g_PC with the robot's current model."""

    def __init__(self, robot: Any, kin: PsmKinematics, truth: Truth, staging: Any, *, speed: float = 1.0) -> None:
        self.robot, self.kin, self.truth, self.staging, self.speed = robot, kin, truth, staging, speed
        self.refused = 0

    def _go(self, T_P_tip: np.ndarray) -> bool:
        try:
            q = self.robot.ik(T_P_tip)
            self.robot.move_joints(q, speed=self.speed)
        except MotionRefused:
            self.refused += 1
            return False
        return True

    def reach(self, k: int, board: BoardPose, T_P_C: np.ndarray, n_points: int) -> list[Reach]:
        T_w_D = self.staging.truth(self.truth.grid)
        out = []
        for i in pick_points(board.ids, n_points):
            obj = board.object_points[i]
            p_P = (T_P_C @ np.append(board.corner_C(i), 1.0))[:3]
            if not self._go(straight_target(self.kin, p_P)):
                continue
            tip = self.staging.truth(self.truth.tip)[:3, 3]
            corner = (T_w_D @ np.append(obj, 1.0))[:3]
            e = T_w_D[:3, :3].T @ (tip - corner)
            out.append(Reach(k, int(board.ids[i]), tuple(float(v) * 1000 for v in e), float(np.linalg.norm(e)) * 1000))
        return out

    def turn(self, k: int, board: BoardPose, T_P_C: np.ndarray, angles: list[float],
             pick: Callable[[int], int]) -> list[Turn]:
        """One trial per angle at a corner ``pick`` chooses (an index into the board's detected corners)."""
        n_out = -(T_P_C @ board.T_C_D)[:3, 2]  # the board frame's z points into the board, away from the camera
        if board.points_C is not None:  # stereo: the plane through the triangulated corners
            n = fit_plane(board.points_C).normal
            n_out = T_P_C[:3, :3] @ (n if n @ board.points_C.mean(axis=0) < 0 else -n)
        out = []
        for angle in angles:
            p_P = (T_P_C @ np.append(board.corner_C(pick(len(board.ids))), 1.0))[:3]
            if not self._go(angled_target(p_P, n_out, angle)):
                continue
            z = self.staging.truth(self.truth.tip)[:3, 2]
            n_true = -self.staging.truth(self.truth.grid)[:3, 2]
            true = math.degrees(math.asin(min(1.0, abs(float(z @ n_true)))))
            out.append(Turn(k, float(angle), true))
        return out


def reaching_summary(reaches: list[Reach]) -> dict:
    if not reaches:
        return {"points": 0}
    e = np.array([r.error_mm for r in reaches])
    comp = np.abs(np.array([r.error_D_mm for r in reaches]))
    return {"points": len(reaches), "rms_mm": float(np.sqrt(np.mean(e ** 2))), "mean_mm": float(e.mean()),
            "std_mm": float(e.std(ddof=1)) if len(e) > 1 else 0.0, "max_mm": float(e.max()),
            "mean_x_mm": float(comp[:, 0].mean()), "mean_y_mm": float(comp[:, 1].mean()),
            "mean_z_mm": float(comp[:, 2].mean()), "max_x_mm": float(comp[:, 0].max()),
            "max_y_mm": float(comp[:, 1].max()), "max_z_mm": float(comp[:, 2].max())}


def rotation_summary(turns: list[Turn]) -> dict:
    if not turns:
        return {"trials": 0}
    e = np.array([t.error_deg for t in turns])
    per = {}
    for a in sorted({t.commanded_deg for t in turns}, reverse=True):
        ea = np.array([t.error_deg for t in turns if t.commanded_deg == a])
        per[f"{a:g}"] = {"trials": len(ea), "mean_deg": float(ea.mean()), "max_deg": float(ea.max())}
    return {"trials": len(turns), "mean_deg": float(e.mean()), "std_deg": float(e.std(ddof=1)) if len(e) > 1 else 0.0,
            "max_deg": float(e.max()), "per_angle": per}
