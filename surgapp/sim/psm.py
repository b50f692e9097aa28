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

import contextlib
import tempfile
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from surgapp.devices.arm_settings import T_from_param, arm_settings
from surgapp.devices.factory import DeviceEnv, check_params, takes
from surgapp.devices.safety import MotionGuard, WorkspaceBox
from surgapp.errors import ConfigError, MotionRefused
from surgapp.kinematics.dh import (DH_FIELDS, JAW_MAX_VELOCITY, OFFSET_PRESETS, PSM_JAW_LIMITS, DHTable,
                                   psm_nominal_table, psm_true_offsets, psm_urdf)
from surgapp.kinematics.fk import body_indices
from surgapp.kinematics.ik import time_ik
from surgapp.kinematics.psm import PsmKinematics
from surgapp.sim.robot_base import SimRobot

JAW = "jaw"
HOME_Q = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
#: T_base_basemarker default: 8 cm / 5 cm / 12 cm from the RCM, tilted (x, y, z, rotation vector rad).
DEFAULT_BASE_MARKER = (0.08, 0.05, 0.12, 0.3, -0.2, 0.1)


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

    def jaw_contacts(self, body: str) -> dict[str, list[tuple[np.ndarray, np.ndarray, float]]]:
        """Simulator truth: each blade's contact points with the world body ``body`` now, as (point on the
        body, unit normal from the body toward the blade, penetration depth >= 0 m) in world coordinates
        (pybullet's narrow phase on the collision shapes).  For grading grasps, never for control."""
        import pybullet as p

        self._require_open()
        other, client = self.world.body_id(body), self.world.client
        out: dict[str, list[tuple[np.ndarray, np.ndarray, float]]] = {}
        with getattr(self.world, "_lock", None) or contextlib.nullcontext():
            p.performCollisionDetection(physicsClientId=client)
            for blade in ("jaw_left", "jaw_right"):
                link = self._world_index[f"{self.prefix}{blade}_joint"]  # a joint index is its child link's
                pts = p.getContactPoints(self.body, other, linkIndexA=link, physicsClientId=client)
                # contact normal is from B (the body) to A (the blade)
                out[blade] = [(np.array(c[6]), np.array(c[7]), -float(c[8])) for c in pts if c[8] <= 0.0]
        return out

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


@takes(PARAMS)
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
