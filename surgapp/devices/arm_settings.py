"""What every robot backend (simulated or real) reads from its ``[devices.<role>]`` table alike:
workspace box, pose age, motion permission, base pose, home joints, pacing; checked once, ConfigError
naming the key and the fix."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from surgapp.devices.safety import WorkspaceBox


def T_from_param(value: Any, what: str) -> np.ndarray:
    """A 4x4 from a session value: a 4x4 nested list, or [x, y, z] / [x, y, z, rx, ry, rz] (m, rotation vector rad)."""
    from scipy.spatial.transform import Rotation

    from surgapp.errors import ConfigError

    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        arr = np.zeros(0)
    if not np.all(np.isfinite(arr)):
        raise ConfigError(f"{what}: every value must be a finite number, got {value!r}")
    if arr.shape == (4, 4):
        R = arr[:3, :3]
        if np.abs(R.T @ R - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0 or np.any(arr[3] != [0, 0, 0, 1]):
            raise ConfigError(f"{what}: a 4x4 pose needs a rotation matrix in its upper-left 3x3 and a last row "
                              f"of [0, 0, 0, 1], got {value!r}")
        return arr.copy()
    if arr.shape in ((3,), (6,)):
        T = np.eye(4)
        T[:3, 3] = arr[:3]
        if arr.size == 6:
            T[:3, :3] = Rotation.from_rotvec(arr[3:]).as_matrix()
        return T
    raise ConfigError(f"{what}: expected a 4x4 matrix, [x, y, z] or [x, y, z, rx, ry, rz] (metres, rotation vector "
                      f"in radians), got {value!r}")



@dataclass(frozen=True)
class ArmSettings:
    """What every robot backend (simulated or real) reads from its ``[devices.<role>]`` table alike."""

    workspace: WorkspaceBox
    max_age: float
    allow_motion: bool  # the table's ``allow_motion`` or the session's top-level switch
    T_world_base: np.ndarray | None  # ``base_pose``; None when not given
    home: tuple[float, ...] | None  # ``home``; None when not given
    realtime: float  # sim pacing: 0 = as fast as possible, r > 0 = r x real time


def arm_settings(role: str, params: Mapping[str, Any], *, default_workspace: WorkspaceBox, n_home: int,
                 env_allow_motion: bool = False) -> ArmSettings:
    """The shared robot parameters checked once: ``workspace``, ``max_age``, ``allow_motion``, ``base_pose``,
    ``home`` (``n_home`` values) and ``realtime``; ConfigError naming the parameter and the fix."""
    from surgapp.errors import ConfigError

    home = params.get("home")
    if home is not None and (len(home) != n_home or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in home)):
        raise ConfigError(f"devices.{role}.home: expected {n_home} joint values (rad, or m for a prismatic "
                          f"joint), got {home!r}")
    max_age = float(params.get("max_age", 0.5))
    if not max_age > 0:
        raise ConfigError(f"devices.{role}.max_age: the oldest pose (s) a motion may be computed from must be "
                          f"positive, got {max_age}")
    realtime = float(params.get("realtime", 0.0))
    if realtime < 0:
        raise ConfigError(f"devices.{role}.realtime: 0 (as fast as possible) or a positive speed-up factor "
                          f"(1.0 = real time), got {realtime}")
    return ArmSettings(
        workspace=WorkspaceBox.from_param(params["workspace"], role) if "workspace" in params else default_workspace,
        max_age=max_age, allow_motion=bool(params.get("allow_motion", False) or env_allow_motion),
        T_world_base=T_from_param(params["base_pose"], f"devices.{role}.base_pose") if "base_pose" in params else None,
        home=None if home is None else tuple(float(v) for v in home), realtime=realtime)

