"""A small, fixed, position-dependent error field of an optical tracker (its residual calibration error).

An NDI Polaris is calibrated to 0.25 mm RMS over its volume; what remains is systematic: a smooth
displacement field d(p) that the same marker at the same place always gets.  Here each axis is a sum of
three seeded plane waves, d_i(p) = m / sqrt(3) * sum_k sin(2 pi w_ik . p / L + phi_ik) * sqrt(2 / 3), so
its RMS over the volume is ``magnitude`` (m) and it varies over ``wavelength`` (m).  A marker is a rigid
cluster of spheres, each displaced by the field, so its fitted orientation turns by half the curl of d
(computed by central differences).  Session file: ``distortion = {magnitude = 0.0002, wavelength = 0.6}``
in ``[devices.tracker]``.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from surgapp.errors import ConfigError
from surgapp.sim import params as V


class TrackerDistortion:
    def __init__(self, magnitude: float, wavelength: float, seed: int) -> None:
        self.magnitude, self.wavelength = float(magnitude), float(wavelength)
        rng = np.random.default_rng([int(seed), 0x7D15])
        w = rng.normal(size=(3, 3, 3))
        self._w = w / np.linalg.norm(w, axis=2, keepdims=True) * (2 * math.pi / self.wavelength)  # axis, wave, xyz
        self._phi = rng.uniform(0, 2 * math.pi, size=(3, 3))
        self._amp = self.magnitude / math.sqrt(3) * math.sqrt(2 / 3)

    @classmethod
    def from_param(cls, value: dict | None, where: str, seed: int) -> "TrackerDistortion | None":
        if value is None:
            return None
        if not isinstance(value, dict) or set(value) - {"magnitude", "wavelength"}:
            raise ConfigError(f"{where}: expected {{magnitude = 0.0002, wavelength = 0.6}} (m), got {value!r}")
        mag = V.number(f"{where}.magnitude", value.get("magnitude", 0.0002), lo=0)
        wl = V.number(f"{where}.wavelength", value.get("wavelength", 0.6), lo=0, lo_open=True)
        return cls(mag, wl, seed) if mag > 0 else None

    def displacement(self, p: np.ndarray) -> np.ndarray:
        """d(p) (3,) in m at the point p (tracker frame, m)."""
        return self._amp * np.sin(self._w @ np.asarray(p, float) + self._phi).sum(axis=1)

    def apply(self, T: np.ndarray) -> np.ndarray:
        """The pose a marker at T (tracker frame) is measured at: shifted by d, turned by curl(d) / 2."""
        p = T[:3, 3]
        h = 1e-3
        J = np.column_stack([(self.displacement(p + h * e) - self.displacement(p - h * e)) / (2 * h) for e in np.eye(3)])
        curl = np.array([J[2, 1] - J[1, 2], J[0, 2] - J[2, 0], J[1, 0] - J[0, 1]])
        out = T.copy()
        out[:3, :3] = Rotation.from_rotvec(curl / 2).as_matrix() @ T[:3, :3]
        out[:3, 3] = p + self.displacement(p)
        return out
