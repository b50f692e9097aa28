"""Forward and inverse kinematics of the da Vinci PSM for any pair of DH tables (nominal and true),
used alike by the simulated arm (``sim-psm``), the real dVRK adapter and the dvrk_calib plugin.

FK is the modified-DH chain of :mod:`surgapp.kinematics.dh`; IK is numeric (projected
Levenberg-Marquardt, :func:`surgapp.kinematics.ik.projected_lm`) from a closed-form RCM first guess,
verified by FK.  Any DHTable (e.g. an identified one) can stand in for ``model``.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from surgapp.errors import MotionRefused
from surgapp.kinematics.dh import PSM_L_RCC, PSM_TOOL_LENGTH, DHTable, psm_nominal_table
from surgapp.kinematics.fk import axis_angle, dh_jacobian
from surgapp.kinematics.ik import POS_TOL, ROT_TOL_DEG, pose_error, projected_lm


def jaw_blades(T_tip: np.ndarray, jaw: float) -> tuple[np.ndarray, np.ndarray]:
    """The two blade frames, each opened by jaw/2 about the tip's x axis (in opposite senses)."""
    out = []
    for sign in (1.0, -1.0):
        M = np.eye(4)
        M[:3, :3] = axis_angle(np.array([sign, 0.0, 0.0]), jaw / 2)
        out.append(T_tip @ M)
    return out[0], out[1]


class PsmKinematics:
    """FK and IK of a PSM for a nominal and a true DH table (no world needed)."""

    def __init__(self, nominal: DHTable | None = None, true: DHTable | None = None, *, seed: int = 0,
                 restarts: int = 6) -> None:
        self.nominal = nominal or psm_nominal_table()
        self.true = true or self.nominal
        if self.true.n != self.nominal.n:
            raise ValueError("the nominal and true PSM tables must have the same joints")
        self.restarts = int(restarts)
        self._rng = np.random.default_rng(seed)

    @property
    def dh_names(self) -> list[str]:
        return self.nominal.names

    def table(self, model: str | DHTable = "nominal") -> DHTable:
        if isinstance(model, DHTable):
            return model
        if model == "nominal":
            return self.nominal
        if model == "true":
            return self.true
        raise ValueError(f"unknown PSM model {model!r}; use 'nominal', 'true' or a DHTable")

    def frames(self, q: Sequence[float], model: str | DHTable = "nominal") -> dict[str, np.ndarray]:
        """T_base_<link> (unprefixed link names: DH joints, ``tool_tip``, ``jaw_left``/``jaw_right``).

        ``q`` has the 6 DH joints, optionally followed by the jaw angle (rad).
        """
        q = np.asarray(q, dtype=float).reshape(-1)
        table = self.table(model)
        Ts = table.frames(q[:table.n])
        out = dict(zip(table.names + ["tool_tip"], Ts))
        jaw = float(q[table.n]) if q.size > table.n else 0.0
        out["jaw_left"], out["jaw_right"] = jaw_blades(Ts[-1], jaw)
        return out

    def fk(self, q: Sequence[float], model: str | DHTable = "nominal") -> np.ndarray:
        """T_base_tooltip."""
        return self.table(model).fk(np.asarray(q, float).reshape(-1)[:self.nominal.n])

    def rcm_guess(self, T_base_tip: np.ndarray) -> np.ndarray:
        """Outer yaw, pitch and insertion from the tip position (RCM geometry of the nominal arm).

        The shaft direction is u = (sin q1 cos q2, -sin q2, -cos q1 cos q2); the wrist point (pitch
        axis) lies q3 - (l_RCC - tool length) along it, about one pitch-to-yaw length behind the tip.
        """
        a6 = self.nominal.joints[-1].a
        p_w = T_base_tip[:3, 3] - a6 * T_base_tip[:3, 2]
        r = float(np.linalg.norm(p_w))
        u = p_w / r if r > 1e-9 else np.array([0.0, 0.0, -1.0])
        offset = PSM_L_RCC - PSM_TOOL_LENGTH
        # the wrist is below the RCM (along -z) for insertions beyond l_RCC - tool length
        q3 = r + offset if u[2] <= 0 else offset - r
        if u[2] > 0:
            u = -u
        return np.array([*self._yaw_pitch(u), q3])

    @staticmethod
    def _yaw_pitch(u: np.ndarray) -> tuple[float, float]:
        """Outer yaw and pitch that point the shaft along the unit vector u."""
        return math.atan2(u[0], -u[2]), -math.asin(float(np.clip(u[1], -1.0, 1.0)))

    def axis_guess(self, T_base_tip: np.ndarray) -> np.ndarray:
        """A second guess for a straight wrist: the shaft along the tip's z axis (robust near the RCM)."""
        u = T_base_tip[:3, 2] if T_base_tip[2, 2] <= 0 else -T_base_tip[:3, 2]
        a6 = self.nominal.joints[-1].a
        q3 = float(T_base_tip[:3, 3] @ u) - a6 + (PSM_L_RCC - PSM_TOOL_LENGTH)
        return np.array([*self._yaw_pitch(u), q3])

    def ik(self, T_base_tip: np.ndarray, model: str | DHTable = "nominal", *,
           q_seed: Sequence[float] | None = None) -> np.ndarray:
        """The 6 DH joints putting the tool tip at the target under ``model``; MotionRefused if none.

        Numeric (projected Levenberg-Marquardt within the limits) from an RCM-geometry first guess,
        the seed and a few seeded restarts; verified by FK against 1 mm / 0.5 deg.
        """
        T = np.asarray(T_base_tip, dtype=float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise MotionRefused(f"PSM IK: the target must be a finite 4x4 pose, got shape {np.shape(T)}")
        table = self.table(model)
        limits = table.limits
        guess = self.rcm_guess(T)
        # the position alone pins yaw/pitch/insertion only once the wrist is clear of the RCM
        far = np.linalg.norm(T[:3, 3]) > 0.03
        why = self._outer_reasons(guess, limits, table) if far else ""
        lo, hi = limits[:, 0], limits[:, 1]
        seeds = []
        if q_seed is not None:
            seeds.append(np.concatenate([guess, np.asarray(q_seed, float)[3:6]]))
            seeds.append(np.asarray(q_seed, float)[:6])
        for roll in (0.0, math.pi / 2, -math.pi / 2, math.pi):
            seeds.append(np.concatenate([guess, [roll, 0.0, 0.0]]))
        seeds.append(np.concatenate([self.axis_guess(T), [0.0, 0.0, 0.0]]))
        seeds += [np.concatenate([guess, self._rng.uniform(lo[3:], hi[3:])]) for _ in range(self.restarts)]
        seeds += [self._rng.uniform(lo, hi) for _ in range(self.restarts)]
        best, best_err = None, (math.inf, math.inf)
        for seed in seeds:
            q = projected_lm(lambda x: dh_jacobian(table, x), T, np.clip(seed, lo, hi), limits)
            err = pose_error(table.fk(q), T)
            if err[0] / POS_TOL + err[1] / ROT_TOL_DEG < best_err[0] / POS_TOL + best_err[1] / ROT_TOL_DEG:
                best, best_err = q, err
            if best_err[0] <= POS_TOL and best_err[1] <= ROT_TOL_DEG:
                return best
        p = T[:3, 3]
        label = "nominal" if table is self.nominal else "true" if table is self.true else "custom"
        raise MotionRefused(f"PSM IK ({label} model): no solution "
                            f"within the joint limits for the tool tip at ({p[0]:.4f}, {p[1]:.4f}, {p[2]:.4f}) m: "
                            f"best residual {best_err[0] * 1000:.2f} mm / {best_err[1]:.2f} deg after {len(seeds)} "
                            f"starts (tolerance {POS_TOL * 1000:.0f} mm / {ROT_TOL_DEG} deg)"
                            + (f"; {why}" if why else ""))

    @staticmethod
    def _outer_reasons(guess: np.ndarray, limits: np.ndarray, table: DHTable) -> str:
        """Which of yaw / pitch / insertion the target's position alone needs beyond its limits."""
        out = []
        for i in range(3):
            lo, hi = limits[i]
            if not lo - 1e-6 <= guess[i] <= hi + 1e-6:
                kind = table.joints[i].kind
                def fmt(v: float) -> str:
                    return f"{v * 1000:.1f} mm" if kind == "prismatic" else f"{math.degrees(v):.1f} deg"
                out.append(f"the position needs {table.joints[i].name} = {fmt(guess[i])}, "
                           f"outside [{fmt(lo)}, {fmt(hi)}]")
        return "; ".join(out)


