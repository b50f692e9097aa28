"""Needle grasps (paper 004 V-C): a needle placed at random in view is located on the endoscope image, mapped
into the PSM's base through the calibration, and grasped.

One trial: the staging places the needle (on one of several backgrounds), the arm goes home (out of the
view), the camera's image gives the needle's pose (``needle_sighting``, published as C -> needle_seen), the
registry gives it in P (g_P,needle: eq. 3's chain and the sighting), and the PSM comes down on the grasp
point with its jaws open across the wire (jaw axis z into the needle's plane, closing along the radius),
from 1 cm above; then closes.  Whether the jaws closed around the wire is the staging's call: in the
simulation, pybullet's contacts between each blade and the needle's wire (both blades, not one; a blade that
touches the wire on the way in has hit it).  The robot never sees the truth.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from surgapp.errors import MotionRefused
from surgapp.kinematics.dh import JAW_LENGTH

from surgapp_dvrk_calib import frames as F
from surgapp_dvrk_calib import needle_sighting

JAW_OPEN = math.radians(60.0)
#: where the wire sits along the blades (from the pivot): their outer quarter stays free
GRASP_DEPTH = 0.75 * JAW_LENGTH
APPROACH = 0.01


@dataclass(frozen=True)
class GraspTrial:
    trial: int
    background: str
    success: bool
    outcome: str  # grasped | missed | hit on the way in | hit, not grasped | not found: ... | refused: ...
    ambiguity_mm: float | None = None  # how far the two circle solutions put the grasp point apart
    aim_error_mm: float | None = None  # simulation: planned grasp point to the true wire (graded only)

    def row(self) -> dict:
        return {k: getattr(self, k) for k in ("trial", "background", "success", "outcome", "ambiguity_mm",
                                               "aim_error_mm")}


#: approach tilts (about the wire's tangent) tried in turn when the wrist cannot point straight into the plane
TILTS_DEG = (0.0, 25.0, -25.0, 45.0, -45.0)
#: then grasp points moved along the wire (the sighting's point keeps 30 degrees from the wire's ends)
SHIFTS_DEG = (0.0, 20.0, -20.0)


def grasp_poses(T_P_needle: np.ndarray, radius: float) -> list[np.ndarray]:
    """Tool-tip (jaw pivot) poses grasping the wire at the needle frame's +x point, the wire along tip x
    (across the jaws) at ``GRASP_DEPTH`` along tip z: first with z into the needle's plane (against its
    normal, which faces the camera) and the jaws closing (tip y) along the radius, then tilted about the wire
    by ``TILTS_DEG``; each in the two rolls 180 degrees apart; then the same at the points ``SHIFTS_DEG``
    along the wire."""
    out = []
    for shift in np.radians(SHIFTS_DEG):
        Rz = np.eye(4)
        Rz[:2, :2] = [[math.cos(shift), -math.sin(shift)], [math.sin(shift), math.cos(shift)]]
        out += _poses_at(T_P_needle @ Rz, radius)
    return out


def _poses_at(T_P_needle: np.ndarray, radius: float) -> list[np.ndarray]:
    x_n, z_n = T_P_needle[:3, 0], T_P_needle[:3, 2]
    p = T_P_needle[:3, 3] + radius * x_n
    out = []
    for tilt in np.radians(TILTS_DEG):
        for sign in (1.0, -1.0):
            z0, y0 = -z_n, sign * x_n
            x = np.cross(y0, z0)
            y = math.cos(tilt) * y0 + math.sin(tilt) * z0  # turned about x: the wire stays across the jaws
            z = np.cross(x, y)
            T = np.eye(4)
            T[:3, :3] = np.column_stack([x, y, z])
            T[:3, 3] = p - GRASP_DEPTH * z
            out.append(T)
    return out


class Grasper:
    """Runs grasp trials with the robot's current model against the calibration in the registry."""

    def __init__(self, robot: Any, camera: Any, calib: Any, frames: Any, staging: Any, *, radius: float, arc: float,
                 wire: float, right: tuple | None = None, speed: float = 1.0) -> None:
        """``right``: (the right channel's camera, its calibration, T_left_right) to locate the needle in both."""
        self.robot, self.camera, self.calib, self.frames, self.staging = robot, camera, calib, frames, staging
        self.radius, self.arc, self.wire, self.right, self.speed = radius, arc, wire, right, speed

    def trial(self, k: int) -> GraspTrial:
        background = self.staging.place_needle()
        self.robot.home(speed=self.speed)
        frame = self.camera.grab()
        right = None if self.right is None else (self.right[0].grab().image, *self.right[1:])
        seen = needle_sighting.locate(frame.image, self.calib, self.radius, self.arc, wire=self.wire, right=right)
        if isinstance(seen, str):
            return GraspTrial(k, background, False, f"not found: {seen}")
        needle_sighting.publish(self.frames, seen, frame.stamp)
        T_P_needle = self.frames.lookup(F.P, needle_sighting.NEEDLE)
        plan = self._plan(T_P_needle)
        if isinstance(plan, str):
            aim = self.staging.aim_error_mm(self.robot.base_frame, (T_P_needle @ [seen.radius, 0.0, 0.0, 1.0])[:3])
            return GraspTrial(k, background, False, f"refused: {plan}", seen.ambiguity_mm, aim)
        q_above, q_grasp, T = plan
        aim = self.staging.aim_error_mm(self.robot.base_frame, T[:3, 3] + GRASP_DEPTH * T[:3, 2])
        try:
            self.robot.move_joints(q_above, speed=self.speed)
            self.robot.move_joints(q_grasp, speed=self.speed)
            if self.staging.touches_needle(self.robot):
                outcome = "hit on the way in"
            else:
                outcome = "grasped" if self.staging.close_jaws(self.robot) else "missed or hit, not grasped"
            q = self.robot.joint_positions()
            q[6] = JAW_OPEN
            self.robot.move_joints(q, speed=self.speed)
            self.robot.move_joints(q_above, speed=self.speed)
        finally:
            self.robot.home(speed=self.speed)
        return GraspTrial(k, background, outcome == "grasped", outcome, seen.ambiguity_mm, aim)

    def _plan(self, T_P_needle: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray] | str:
        """Joint targets above the grasp and at it (jaws open) and the grasp pose, for the first of
        ``grasp_poses`` IK reaches; else why not."""
        why = ""
        for T in grasp_poses(T_P_needle, self.radius):
            above = T.copy()
            above[:3, 3] -= APPROACH * T[:3, 2]
            try:
                q_above = self.robot.ik(above)
                q_grasp = self.robot.ik(T)
            except MotionRefused as err:
                why = str(err)
                continue
            q_above[6] = q_grasp[6] = JAW_OPEN
            return q_above, q_grasp, T
        return why


def summary(trials: list[GraspTrial]) -> dict:
    out: dict[str, Any] = {"success": sum(t.success for t in trials), "trials": len(trials)}
    outcomes: dict[str, int] = {}
    for t in trials:
        key = t.outcome.split(":")[0]
        outcomes[key] = outcomes.get(key, 0) + 1
    out["outcomes"] = outcomes
    per_bg: dict[str, list[int]] = {}
    for t in trials:
        per_bg.setdefault(t.background, [0, 0])
        per_bg[t.background][0] += int(t.success)
        per_bg[t.background][1] += 1
    out["per_background"] = {k: {"success": v[0], "trials": v[1]} for k, v in per_bg.items()}
    aims = [t.aim_error_mm for t in trials if t.aim_error_mm is not None]
    if aims:
        out["aim_error_mm"] = {"mean": float(np.mean(aims)), "max": float(np.max(aims))}
    return out
