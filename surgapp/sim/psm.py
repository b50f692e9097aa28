"""Simulated da Vinci PSM (backend ``sim-psm``): a DH-table arm with a nominal and a true model.

The arm is the dVRK PSM (:func:`surgapp.kinematics.dh.psm_nominal_table`, modified DH, base frame at the
remote centre of motion): outer yaw, outer pitch, insertion, tool roll, wrist pitch, wrist yaw, plus
the jaw (7 joints in ``joint_names``; the jaw is not part of the DH chain).

Two models, used explicitly (``model="nominal" | "true"`` or any DHTable):

* ``nominal`` is what the robot *believes*: ``fk()``, ``ik()``, ``move_to_pose`` and the reported
  link frames ``<prefix><link>`` (e.g. ``psm_tool_tip``) use it, like the real dVRK controller.
* ``true`` (nominal + offsets of the size paper 004 Table I measured, seeded, configurable) is what
  pybullet renders and what the tracker sees: the ground-truth frames ``<prefix>true_<link>`` and the
  tool-tip marker mount ``<prefix>tip_marker`` (on ``<prefix>true_tool_tip``) hang off it.  A second
  marker, ``<prefix>base_marker``, is fixed to the base (paper 004's base marker).  Point the tracker
  at these marker frames, never at ``<prefix>tool_tip`` (that is the robot's nominal belief).

All frames are published under the base frame ``<prefix>base``; ``T_world_<prefix>base`` is static.
"""

from __future__ import annotations

import math
import tempfile
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from surgapp.devices.factory import DeviceEnv, check_params
from surgapp.devices.safety import MotionGuard, WorkspaceBox
from surgapp.errors import ConfigError, MotionRefused
from surgapp.kinematics.dh import (DH_FIELDS, OFFSET_PRESETS, PSM_JAW_LIMITS, PSM_L_RCC, PSM_TOOL_LENGTH, DHTable,
                            psm_nominal_table, psm_true_offsets, psm_urdf)
from surgapp.sim.robot_base import (POS_TOL, ROT_TOL_DEG, SimRobot, T_from_param, arm_settings, axis_angle,
                                    body_indices, pose_error, projected_lm, time_ik)

JAW = "jaw"
HOME_Q = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
JAW_MAX_VELOCITY = math.radians(180)
#: T_base_basemarker default: 8 cm / 5 cm / 12 cm from the RCM, tilted (x, y, z, rotation vector rad).
DEFAULT_BASE_MARKER = (0.08, 0.05, 0.12, 0.3, -0.2, 0.1)


def _jaw_blades(T_tip: np.ndarray, jaw: float) -> tuple[np.ndarray, np.ndarray]:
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
        out["jaw_left"], out["jaw_right"] = _jaw_blades(Ts[-1], jaw)
        return out

    def fk(self, q: Sequence[float], model: str | DHTable = "nominal") -> np.ndarray:
        """T_base_tooltip."""
        return self.table(model).fk(np.asarray(q, float).reshape(-1)[:self.nominal.n])

    @staticmethod
    def fk_jacobian(table: DHTable, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(T_base_tip, 6 x n Jacobian): joint i moves about/along z of DH frame i (modified DH)."""
        Ts = table.frames(q)
        tip = Ts[-1]
        J = np.zeros((6, table.n))
        for i, (joint, F) in enumerate(zip(table.joints, Ts[:-1])):
            z = F[:3, 2]
            if joint.kind == "prismatic":
                J[:3, i] = z
            else:
                J[:3, i] = np.cross(z, tip[:3, 3] - F[:3, 3])
                J[3:, i] = z
        return tip, J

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
            q = projected_lm(lambda x: self.fk_jacobian(table, x), T, np.clip(seed, lo, hi), limits)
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


class SimPsm(SimRobot):
    """The PSM in the session's pybullet world (see the module docstring)."""

    backend = "sim-psm"

    def __init__(self, role: str, *, world: Any, frames: Any, clock: Any, prefix: str = "psm_",
                 nominal: DHTable | None = None, true: DHTable | None = None,
                 T_world_base: np.ndarray | None = None, T_tip_marker: np.ndarray | None = None,
                 marker_frame: str | None = None, T_base_marker: np.ndarray | None = None,
                 workspace: WorkspaceBox | None = None,
                 max_age: float | None = 0.5, home_q: Sequence[float] = HOME_Q, seed: int = 0,
                 control_dt: float = 0.02) -> None:
        self.kin = PsmKinematics(nominal, true, seed=seed)
        self.prefix = prefix
        self.base_frame = f"{prefix}base"
        self.joint_names = [f"{prefix}{n}" for n in self.kin.dh_names] + [f"{prefix}{JAW}"]
        limits = np.vstack([self.kin.nominal.limits, [PSM_JAW_LIMITS]])
        self.joint_limits = limits
        self.tool_link = f"{prefix}tool_tip"
        self.marker_frame = marker_frame or f"{prefix}tip_marker"
        self.T_tip_marker = np.eye(4) if T_tip_marker is None else np.asarray(T_tip_marker, float)
        # paper 004's second marker, fixed to the arm's base at an offset the calibration must find
        self.base_marker_frame = f"{prefix}base_marker"
        self.T_base_marker = T_from_param(DEFAULT_BASE_MARKER, "base_marker_offset") if T_base_marker is None \
            else np.asarray(T_base_marker, float)
        vmax = np.array([j.max_velocity for j in self.kin.nominal.joints] + [JAW_MAX_VELOCITY])
        kinds = [j.kind for j in self.kin.nominal.joints] + ["revolute"]
        guard = MotionGuard(role, self.joint_names, limits, vmax, kinds, workspace=workspace, max_age=max_age,
                            requires_permission=False, allow_motion=True, frames=frames, clock=clock)
        home = np.asarray(home_q, float)
        super().__init__(role, world=world, frames=frames, clock=clock, guard=guard, home_q=home,
                         T_world_base=np.eye(4) if T_world_base is None else T_world_base, control_dt=control_dt)
        guard.check_joints(home, "home pose")
        self._tmp: tempfile.TemporaryDirectory | None = None
        self._world_index: dict[str, int] = {}
        self.model: DHTable = self.kin.nominal  # what the controller believes (see set_model)

    def set_model(self, model: str | DHTable) -> None:
        """The kinematic model the robot *believes* from now on ("nominal", "true" or an identified DHTable).

        It drives ``fk()``'s default, ``ik()``/``move_to_pose`` and the reported ``<prefix><link>``
        frames, like loading a calibrated kinematics file into the dVRK; the world stays the true arm.
        """
        table = self.kin.table(model)
        if table.n != self.kin.nominal.n:
            raise ConfigError(f"robot {self.role!r}: a PSM model needs {self.kin.nominal.n} DH joints, got {table.n}")
        self.model = table
        if self._opened:
            self.publish()

    @property
    def nominal(self) -> DHTable:
        return self.kin.nominal

    @property
    def true(self) -> DHTable:
        return self.kin.true

    def _load(self) -> int:
        text, _, _ = psm_urdf(self.kin.true, self.prefix)  # the world renders the TRUE arm
        self._tmp = tempfile.TemporaryDirectory(prefix="surgapp-psm-")
        path = Path(self._tmp.name) / f"{self.prefix.rstrip('_') or 'psm'}.urdf"
        path.write_text(text)  # a scratch file pybullet reads once (primitives only, no meshes)
        try:
            body = self.world.load_urdf(str(path), self.T_world_base, self.prefix.rstrip("_") or "psm")
        finally:
            self._tmp.cleanup()
            self._tmp = None
        self._world_index, _ = body_indices(self.world.client, body)
        return body

    def _static_mounts(self):
        return [(f"{self.prefix}true_tool_tip", self.marker_frame, self.T_tip_marker),
                (self.base_frame, self.base_marker_frame, self.T_base_marker)]

    def _world_joint_targets(self, q: np.ndarray) -> Mapping[int, float]:
        p = self.prefix
        targets = {self._world_index[f"{p}{n}_joint"]: float(v) for n, v in zip(self.kin.dh_names, q[:6])}
        for blade in ("jaw_left", "jaw_right"):
            targets[self._world_index[f"{p}{blade}_joint"]] = float(q[6]) / 2
        return targets

    def fk(self, q: np.ndarray | None = None, model: str | DHTable | None = None) -> dict[str, np.ndarray]:
        """T_<base>_<link> keyed by the *reported* frame names (``<prefix><link>``) for any model.

        Default: the robot's own model (nominal unless ``set_model`` changed it), its estimate;
        ``model="true"`` is the ground truth (published as ``<prefix>true_<link>``), same keys so the
        two compare directly.  With q None: the current joints, and the poses are (re)published.
        """
        if q is None:
            q = self.joint_positions()
            if self._opened:
                self._publish(q)
        q = np.asarray(q, float)
        return {f"{self.prefix}{k}": T for k, T in self.kin.frames(q, model or self.model).items()}

    def tool_positions(self, Q: np.ndarray, link: str | None = None) -> np.ndarray:
        return np.array([self.kin.fk(q, self.model)[:3, 3] for q in np.atleast_2d(Q)])

    def _published_poses(self, q: np.ndarray) -> Mapping[str, np.ndarray]:
        out = {f"{self.prefix}{k}": T for k, T in self.kin.frames(q, self.model).items()}
        out.update({f"{self.prefix}true_{k}": T for k, T in self.kin.frames(q, "true").items()})
        return out

    def ik(self, T_base_target: np.ndarray, link: str | None = None,
           model: str | DHTable | None = None) -> np.ndarray:
        """All 7 joints (jaw kept) putting the tool tip at the target under ``model`` (default: the robot's)."""
        if link not in (None, self.tool_link, "tool_tip"):
            raise MotionRefused(f"PSM IK positions the tool tip only ({self.tool_link}), not {link!r}")
        q_now = self.joint_positions()
        q = self.kin.ik(T_base_target, model or self.model, q_seed=q_now)
        return np.concatenate([q, q_now[6:]])

    def move_jaw(self, angle: float, *, speed: float = 0.5, timeout: float = 10.0) -> None:
        """Open/close the jaw (rad) keeping the other joints."""
        q = self.joint_positions()
        q[6] = float(angle)
        self.move_joints(q, speed=speed, timeout=timeout)


PARAMS: dict[str, type] = {
    "prefix": str, "base_pose": list, "dh_offsets": dict, "offsets": str, "offset_scale": float,
    "marker_offset": list, "marker_frame": str, "base_marker_offset": list, "workspace": list, "max_age": float,
    "home": list,
    "control_dt": float, "realtime": float, "allow_motion": bool,
}


def _explicit_offsets(value: dict, role: str) -> dict[int, dict[str, float]]:
    out: dict[int, dict[str, float]] = {}
    for key, row in value.items():
        try:
            j = int(key)
        except ValueError:
            raise ConfigError(f"devices.{role}.dh_offsets: keys are joint numbers 1..6, got {key!r}") from None
        if not 1 <= j <= 6 or not isinstance(row, dict):
            raise ConfigError(f"devices.{role}.dh_offsets.{key}: expected a table {{alpha, a, theta, d}} "
                              f"for joint 1..6")
        bad = set(row) - set(DH_FIELDS)
        if bad:
            raise ConfigError(f"devices.{role}.dh_offsets.{key}: unknown field(s) {sorted(bad)}; "
                              f"valid: {', '.join(DH_FIELDS)}")
        out[j] = {f: float(v) for f, v in row.items()}
    return out


def open_sim_psm(role: str, params: dict, env: DeviceEnv) -> SimPsm:
    """Factory for ``backend = "sim-psm"``.

    Parameters: ``prefix`` (default "psm_"), ``base_pose`` (T_world_base), ``offsets`` (true-table preset:
    paper | random | none, default paper; seeded by the session seed), ``offset_scale``, ``dh_offsets``
    (explicit ``{"2": {alpha=, a=, theta=, d=}}`` in m/rad, replacing the preset for those joints),
    ``marker_offset`` (T_tip_marker: [x, y, z(, rx, ry, rz)]), ``marker_frame``, ``base_marker_offset``
    (T_base_basemarker, the marker fixed to the arm's base, frame ``<prefix>base_marker``), ``workspace`` (box in the
    base frame, m), ``max_age`` (s), ``home`` (7 joints), ``control_dt`` (s), ``realtime`` (wall-time pacing).
    """
    check_params(role, params, PARAMS)
    preset = params.get("offsets", "paper")
    if preset not in OFFSET_PRESETS:
        raise ConfigError(f"devices.{role}.offsets: unknown preset {preset!r}; valid: {', '.join(OFFSET_PRESETS)}")
    offsets = psm_true_offsets(preset, seed=env.seed, scale=params.get("offset_scale", 1.0))
    offsets.update(_explicit_offsets(params.get("dh_offsets", {}), role))
    nominal = psm_nominal_table()
    arm = arm_settings(role, params, default_workspace=WorkspaceBox((-0.25, -0.25, -0.30), (0.25, 0.25, 0.05)),
                       n_home=7)
    robot = SimPsm(
        role, world=env.world(), frames=env.frames, clock=env.clock, prefix=params.get("prefix", "psm_"),
        nominal=nominal, true=nominal.with_offsets(offsets), T_world_base=arm.T_world_base,
        T_tip_marker=T_from_param(params["marker_offset"], f"devices.{role}.marker_offset")
        if "marker_offset" in params else None,
        marker_frame=params.get("marker_frame"),
        T_base_marker=T_from_param(params["base_marker_offset"], f"devices.{role}.base_marker_offset")
        if "base_marker_offset" in params else None,
        workspace=arm.workspace, max_age=arm.max_age, home_q=arm.home or HOME_Q, seed=env.seed,
        control_dt=params.get("control_dt", 0.02))
    robot.realtime = arm.realtime
    return robot


def ik_time(n: int = 50, seed: int = 0) -> dict[str, float]:
    """Time PSM IK (nominal model) on ``n`` reachable targets: mean/median ms, success rate, worst residual."""
    kin = PsmKinematics(seed=seed)
    return time_ik(kin.nominal.limits, kin.fk, kin.ik, n, seed)
