"""Camera intrinsics files: read and write JSON or OpenCV YAML/XML (cv2.FileStorage), atomically.

A calibration is the 3x3 camera matrix K, the distortion coefficients (OpenCV order k1, k2, p1, p2[, k3...])
and the image size it was measured at.  Both formats carry the same fields so a file written by OpenCV's
own calibration sample (``camera_matrix``, ``distortion_coefficients``, ``image_width``, ``image_height``)
loads unchanged.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from surgapp.errors import ConfigError
from surgapp.results.fileio import atomic_write_json, atomic_write_text

log = logging.getLogger(__name__)

JSON_SUFFIXES = (".json",)
STORAGE_SUFFIXES = (".yaml", ".yml", ".xml")


class CalibrationError(ConfigError):
    """A calibration file is missing, unreadable or inconsistent."""


@dataclass(frozen=True)
class CameraCalibration:
    """Pinhole intrinsics K (3x3, pixels), distortion (OpenCV order) and the image size (width, height)."""

    K: np.ndarray
    dist: np.ndarray
    size: tuple[int, int]
    rms: float | None = None  # reprojection RMS of the calibration (px), when known
    approximate: bool = False  # True when K was guessed from the image size, not measured
    source: str = ""
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        K = np.asarray(self.K, dtype=np.float64)
        dist = np.asarray(self.dist, dtype=np.float64).reshape(-1)
        where = self.source or "calibration"
        if K.shape != (3, 3) or not np.all(np.isfinite(K)):
            raise CalibrationError(f"{where}: camera matrix must be a finite 3x3 matrix, got shape {K.shape}")
        if K[0, 0] <= 0 or K[1, 1] <= 0 or abs(K[2, 2] - 1.0) > 1e-9 or K[1, 0] or K[2, 0] or K[2, 1]:
            raise CalibrationError(f"{where}: camera matrix is not of the form [[fx, s, cx], [0, fy, cy], [0, 0, 1]] "
                                   f"with fx, fy > 0: {K.tolist()}")
        if dist.size not in (0, 4, 5, 8, 12, 14) or not np.all(np.isfinite(dist)):
            raise CalibrationError(f"{where}: distortion must have 4, 5, 8, 12 or 14 finite coefficients, "
                                   f"got {dist.size}")
        w, h = (int(v) for v in self.size)
        if w <= 0 or h <= 0:
            raise CalibrationError(f"{where}: image size must be positive, got {self.size}")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", dist if dist.size else np.zeros(5))
        object.__setattr__(self, "size", (w, h))

    def scaled_to(self, size: tuple[int, int]) -> "CameraCalibration":
        """This calibration for images of ``size``: same when equal, K scaled when the aspect ratio matches.

        A camera opened at another resolution than it was calibrated at crops or bins its sensor; only a pure
        scaling (same aspect ratio) is safe to transfer, anything else needs a new calibration.
        """
        size = (int(size[0]), int(size[1]))
        if size == self.size:
            return self
        sx, sy = size[0] / self.size[0], size[1] / self.size[1]
        if not math.isclose(sx, sy, rel_tol=0.01):
            raise CalibrationError(
                f"{self.source or 'calibration'}: calibrated at {self.size[0]}x{self.size[1]} but the camera delivers "
                f"{size[0]}x{size[1]} (a different aspect ratio); calibrate at this resolution or request "
                f"width = {self.size[0]}, height = {self.size[1]}")
        S = np.diag([sx, sy, 1.0])
        K = S @ self.K
        # Pixel centres: x' + 0.5 = s (x + 0.5).
        K[0, 2] = sx * (self.K[0, 2] + 0.5) - 0.5
        K[1, 2] = sy * (self.K[1, 2] + 0.5) - 0.5
        log.warning("%s: calibration for %sx%s scaled to %sx%s", self.source or "calibration",
                    *self.size, *size)
        return CameraCalibration(K, self.dist, size, self.rms, self.approximate, self.source, dict(self.meta))

    def to_dict(self) -> dict:
        out: dict[str, Any] = {"camera_matrix": self.K.tolist(), "distortion_coefficients": self.dist.tolist(),
                               "image_width": self.size[0], "image_height": self.size[1]}
        if self.rms is not None:
            out["rms"] = float(self.rms)
        if self.approximate:
            out["approximate"] = True
        if self.meta:
            out["meta"] = self.meta
        return out


def approximate_calibration(size: tuple[int, int], hfov_deg: float = 60.0) -> CameraCalibration:
    """A guessed K for ``size``: centred principal point, square pixels, ``hfov_deg`` horizontal field, no distortion.

    Good enough to see detections and rough poses; metric results from it are wrong by the focal-length
    error, so callers must warn.
    """
    w, h = int(size[0]), int(size[1])
    f = (w / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
    K = np.array([[f, 0.0, (w - 1) / 2.0], [0.0, f, (h - 1) / 2.0], [0.0, 0.0, 1.0]])
    return CameraCalibration(K, np.zeros(5), (w, h), approximate=True, source=f"approximate ({hfov_deg:g} deg hfov)")


def load_calibration(path: str | Path) -> CameraCalibration:
    """Read a calibration from ``.json`` or OpenCV ``.yaml``/``.yml``/``.xml``; CalibrationError saying what is wrong."""
    path = Path(path).expanduser()
    if not path.is_file():
        raise CalibrationError(f"calibration file {path} does not exist; set the camera's `calibration` to the "
                               f"JSON/YAML file your calibration wrote")
    suffix = path.suffix.lower()
    if suffix in JSON_SUFFIXES:
        fields = _read_json(path)
    elif suffix in STORAGE_SUFFIXES:
        fields = _read_storage(path)
    else:
        raise CalibrationError(f"calibration file {path}: unknown format {suffix!r}; use one of "
                               f"{', '.join(JSON_SUFFIXES + STORAGE_SUFFIXES)}")
    return calibration_from_dict(fields, str(path))


def save_calibration(path: str | Path, calib: CameraCalibration, *, overwrite: bool = False) -> Path:
    """Write ``calib`` atomically as JSON or OpenCV YAML/XML (by suffix); an existing file is refused unless ``overwrite``."""
    path = Path(path).expanduser()
    suffix = path.suffix.lower()
    if suffix in JSON_SUFFIXES:
        return atomic_write_json(path, calib.to_dict(), overwrite=overwrite)
    if suffix in STORAGE_SUFFIXES:
        return atomic_write_text(path, _storage_text(calib, suffix), overwrite=overwrite)
    raise CalibrationError(f"cannot write calibration {path}: unknown format {suffix!r}; use one of "
                           f"{', '.join(JSON_SUFFIXES + STORAGE_SUFFIXES)}")


# Field aliases accepted on read (first one is what we write).
_K_KEYS = ("camera_matrix", "K", "cameraMatrix", "intrinsics")
_DIST_KEYS = ("distortion_coefficients", "dist", "dist_coeffs", "distCoeffs", "D")
_W_KEYS = ("image_width", "width")
_H_KEYS = ("image_height", "height")


def _read_json(path: Path) -> dict:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CalibrationError(f"calibration file {path} is not valid JSON: {exc}") from None
    if not isinstance(data, dict):
        raise CalibrationError(f"calibration file {path}: expected a JSON object with camera_matrix, "
                               f"distortion_coefficients, image_width, image_height")
    size = data.get("image_size") or data.get("size")
    if isinstance(size, (list, tuple)) and len(size) == 2:
        data.setdefault("image_width", size[0])
        data.setdefault("image_height", size[1])
    return data


def _read_storage(path: Path) -> dict:
    import cv2
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as exc:  # OpenCV's parser raises SystemError wrapping cv2.error
        detail = str(exc.__cause__ or exc).strip().splitlines()[-1]
        raise CalibrationError(f"calibration file {path} is not a readable OpenCV YAML/XML file: {detail}") from None
    try:
        if not fs.isOpened():
            raise CalibrationError(f"calibration file {path} could not be opened by cv2.FileStorage")
        out: dict[str, Any] = {}
        for key in _K_KEYS + _DIST_KEYS:
            node = fs.getNode(key)
            if not node.empty():
                out[key] = node.mat()
        for key in _W_KEYS + _H_KEYS + ("rms", "avg_reprojection_error", "approximate"):
            node = fs.getNode(key)
            if not node.empty() and (node.isInt() or node.isReal()):
                value = node.real()
                out[key] = int(value) if node.isInt() else value
        if "avg_reprojection_error" in out:
            out.setdefault("rms", out.pop("avg_reprojection_error"))
        return out
    finally:
        fs.release()


def _first(data: dict, keys: tuple[str, ...], what: str, where: str) -> Any:
    for k in keys:
        if k in data and data[k] is not None:
            return data[k]
    raise CalibrationError(f"calibration file {where}: no {what} (expected one of the keys {', '.join(keys)})")


def calibration_from_dict(data: dict, where: str = "calibration") -> CameraCalibration:
    """A calibration from the fields a calibration file holds (``CameraCalibration.to_dict`` output accepted)."""
    try:
        K = np.asarray(_first(data, _K_KEYS, "camera matrix", where), dtype=np.float64)
        dist = np.asarray(_first(data, _DIST_KEYS, "distortion coefficients", where), dtype=np.float64).reshape(-1)
        w = _first(data, _W_KEYS, "image width", where)
        h = _first(data, _H_KEYS, "image height", where)
    except (TypeError, ValueError) as exc:
        raise CalibrationError(f"calibration file {where}: a value is not numeric: {exc}") from None
    if K.size == 9:
        K = K.reshape(3, 3)
    if not all(isinstance(v, (int, float)) and float(v).is_integer() for v in (w, h)):
        raise CalibrationError(f"calibration file {where}: image_width/image_height must be whole numbers, "
                               f"got {w!r}, {h!r}")
    rms = data.get("rms")
    meta = data.get("meta") if isinstance(data.get("meta"), dict) else {}
    return CameraCalibration(K, dist, (int(w), int(h)), rms=None if rms is None else float(rms),
                             approximate=bool(data.get("approximate", False)), source=where, meta=meta)


def _storage_text(calib: CameraCalibration, suffix: str) -> str:
    import cv2
    fs = cv2.FileStorage(f"calibration{suffix}", cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY)
    fs.write("image_width", int(calib.size[0]))
    fs.write("image_height", int(calib.size[1]))
    fs.write("camera_matrix", calib.K)
    fs.write("distortion_coefficients", calib.dist.reshape(1, -1))
    if calib.rms is not None:
        fs.write("rms", float(calib.rms))
    if calib.approximate:
        fs.write("approximate", 1)
    return fs.releaseAndGetString()


def resolve_calibration(role: str, path: str | None, approximate: bool, size: tuple[int, int],
                        embedded: CameraCalibration | None = None) -> CameraCalibration:
    """The intrinsics a camera backend should report for images of ``size``.

    Order: the ``calibration`` file when given, else one embedded in the source (a recording), else an
    approximate K only when the session explicitly allows it; otherwise a ConfigError saying how to fix it.
    """
    if path:
        return load_calibration(path).scaled_to(size)
    if embedded is not None:
        if embedded.approximate:
            log.warning("devices.%s: the recording's intrinsics are APPROXIMATE (guessed from the image size); "
                        "poses and sizes are not metric", role)
        return embedded.scaled_to(size)
    if approximate:
        calib = approximate_calibration(size)
        log.warning("devices.%s: no calibration file; using an APPROXIMATE K from the image size %dx%d "
                    "(60 deg field of view, no distortion). Poses and sizes will be wrong by the focal-length "
                    "error: calibrate the camera for metric results.", role, *size)
        return calib
    raise CalibrationError(f"devices.{role}: no camera calibration. Set calibration = \"path/to/camera.json\" "
                           f"(JSON or OpenCV YAML with camera_matrix, distortion_coefficients, image_width, "
                           f"image_height); marker and board poses need it. For a quick look only, set "
                           f"approximate_intrinsics = true (K guessed from the image size, poses not metric).")
