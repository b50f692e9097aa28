"""Scripted body motions advanced with the simulation clock: sinusoids and waypoint paths.

A motion maps a time t (s) to a 4x4 ``T_world_body(t)``, given the body's start pose ``T0``.
Offsets are applied in the world frame (``T(t) = D(t) @ T0`` with D a translation, or a rotation
about the body's own origin), so an axis in the session file means a world direction.

Session-file forms (lengths in metres, angles in degrees, frequencies in Hz)::

    motion = {kind = "sine", axis = [1, 0, 0], amplitude = 0.02, frequency = 0.5, phase = 0}
    motion = {kind = "rotate", axis = [0, 0, 1], amplitude = 20, frequency = 0.2}    # sinusoidal rotation
    motion = {kind = "spin", axis = [0, 0, 1], speed = 30}                           # deg/s, constant
    motion = {kind = "path", times = [0, 1, 2], xyz = [[...], ...], rpy = [[...], ...], loop = true}

``motion`` may also be a list of these; they compose left to right.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from surgapp.errors import ConfigError
from surgapp.sim.params import boolean, matrix, number, vector
from surgapp.validation import nearest

_KEYS = {
    "sine": {"kind", "axis", "amplitude", "frequency", "phase"},
    "rotate": {"kind", "axis", "amplitude", "frequency", "phase"},
    "spin": {"kind", "axis", "speed"},
    "path": {"kind", "times", "xyz", "rpy", "loop"},
}


def _rot_about_origin(T0: np.ndarray, R: np.ndarray) -> np.ndarray:
    T = T0.copy()
    T[:3, :3] = R @ T0[:3, :3]
    return T


@dataclass(frozen=True)
class Sine:
    axis: np.ndarray
    amplitude: float  # m
    frequency: float
    phase: float  # rad

    def __call__(self, t: float, T0: np.ndarray) -> np.ndarray:
        T = T0.copy()
        T[:3, 3] += self.axis * self.amplitude * np.sin(2 * np.pi * self.frequency * t + self.phase)
        return T


@dataclass(frozen=True)
class Rotate:
    axis: np.ndarray
    amplitude: float  # rad
    frequency: float
    phase: float

    def __call__(self, t: float, T0: np.ndarray) -> np.ndarray:
        angle = self.amplitude * np.sin(2 * np.pi * self.frequency * t + self.phase)
        return _rot_about_origin(T0, Rotation.from_rotvec(self.axis * angle).as_matrix())


@dataclass(frozen=True)
class Spin:
    axis: np.ndarray
    speed: float  # rad/s

    def __call__(self, t: float, T0: np.ndarray) -> np.ndarray:
        return _rot_about_origin(T0, Rotation.from_rotvec(self.axis * self.speed * t).as_matrix())


@dataclass(frozen=True)
class Path:
    """Piecewise-linear positions and slerped orientations through absolute world waypoints."""

    times: np.ndarray
    xyz: np.ndarray
    rotations: Rotation
    loop: bool

    def __call__(self, t: float, T0: np.ndarray) -> np.ndarray:
        t0, t1 = self.times[0], self.times[-1]
        if self.loop and t1 > t0:
            t = t0 + (t - t0) % (t1 - t0)
        t = float(np.clip(t, t0, t1))
        T = np.eye(4)
        T[:3, 3] = [np.interp(t, self.times, self.xyz[:, k]) for k in range(3)]
        T[:3, :3] = Slerp(self.times, self.rotations)([t]).as_matrix()[0]
        return T


def _axis(spec: dict, where: str) -> np.ndarray:
    a = vector(f"{where}.axis", spec.get("axis", [1, 0, 0]), 3)
    if np.linalg.norm(a) == 0:
        raise ConfigError(f"{where}.axis: expected a non-zero [x, y, z], got {spec.get('axis')!r}")
    return a / np.linalg.norm(a)


def parse_motion(spec: Any, where: str) -> list:
    """The motion callables for a ``motion`` value (table or list of tables); ConfigError naming the key."""
    if spec is None:
        return []
    specs = spec if isinstance(spec, list) else [spec]
    out = []
    for i, s in enumerate(specs):
        w = f"{where}[{i}]" if isinstance(spec, list) else where
        if not isinstance(s, dict):
            raise ConfigError(f"{w}: a motion must be a table like {{kind = \"sine\", ...}}")
        kind = s.get("kind")
        if kind not in _KEYS:
            raise ConfigError(f"{w}.kind: unknown motion {kind!r}{nearest(str(kind), list(_KEYS))}; "
                              f"valid: {', '.join(_KEYS)}")
        for k in s:
            if k not in _KEYS[kind]:
                raise ConfigError(f"{w}.{k}: unknown key for a {kind!r} motion{nearest(k, sorted(_KEYS[kind]))}; "
                                  f"valid: {', '.join(sorted(_KEYS[kind]))}")
        def num(k: str, default: float, **bounds) -> float:
            return number(f"{w}.{k}", s.get(k, default), **bounds)
        if kind == "sine":
            out.append(Sine(_axis(s, w), num("amplitude", 0.01), num("frequency", 0.5, lo=0),
                            np.radians(num("phase", 0.0))))
        elif kind == "rotate":
            out.append(Rotate(_axis(s, w), np.radians(num("amplitude", 10.0)), num("frequency", 0.5, lo=0),
                              np.radians(num("phase", 0.0))))
        elif kind == "spin":
            out.append(Spin(_axis(s, w), np.radians(num("speed", 30.0))))
        else:
            out.append(_path(s, w))
    return out


def _path(s: dict, w: str) -> Path:
    times = vector(f"{w}.times", s.get("times", []), None)
    if len(times) < 2 or np.any(np.diff(times) <= 0):
        raise ConfigError(f"{w}.times: need at least two strictly increasing times (s), got {s.get('times')!r}")
    n = len(times)
    xyz = matrix(f"{w}.xyz", s.get("xyz", []), n, 3)  # one [x, y, z] (m) per time
    rpy = matrix(f"{w}.rpy", s.get("rpy", [[0.0] * 3] * n), n, 3)  # one [roll, pitch, yaw] (deg) per time
    return Path(times, xyz, Rotation.from_euler("xyz", rpy, degrees=True), boolean(f"{w}.loop", s.get("loop", False)))


def apply_motions(motions: list, t: float, T0: np.ndarray) -> np.ndarray:
    """``T_world_body(t)`` from the start pose and the composed motions."""
    T = T0
    for m in motions:
        T = m(t, T)
    return T
