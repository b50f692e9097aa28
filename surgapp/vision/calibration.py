"""The one camera calibration type, its files (JSON or OpenCV YAML/XML) and its checks.

A ``CameraCalibration`` is the 3x3 camera matrix K, the distortion coefficients (OpenCV order k1, k2, p1,
p2[, k3[, k4, k5, k6[, s1..s4[, tx, ty]]]]; ``cv2.fisheye``'s k1..k4 for ``model = "fisheye"``), the image
size it was measured at, and how it was obtained (RMS, per-view errors, standard deviations of the
intrinsics, the board, date, device).  Every camera backend carries one as ``camera.calibration``; the
simulated camera's estimate is one too.

Files: ``.json`` (our keys, below) or OpenCV FileStorage ``.yaml``/``.yml``/``.xml`` with the names OpenCV's
calibration sample writes (``camera_matrix``, ``distortion_coefficients``, ``image_width``,
``image_height``, ``avg_reprojection_error``, ``per_view_reprojection_errors``, ``fisheye_model``,
``calibration_time``), so either program reads the other's files.

Values are checked against what a real camera can have, so a typo or a file from another program fails
with the file and key named instead of giving wrong poses: fx, fy in (0, 1e6) px (a 1e6 px focal length
is a 100x telephoto on a 12 MP sensor); the principal point at most half an image outside the image (a
real lens is centred within a few percent; further out means another resolution or crop); distortion
finite with every |k| < 1e3 (the rational model's k1..k6 are at most tens in practice, and 1e3 already
bends a point at the image edge by orders of magnitude); image sides 1..65536 px; RMS a number >= 0.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from surgapp.errors import ConfigError
from surgapp.results.fileio import atomic_write_json, atomic_write_text

log = logging.getLogger(__name__)

MODELS = ("pinhole", "rational", "fisheye")
JSON_SUFFIXES = (".json",)
STORAGE_SUFFIXES = (".yaml", ".yml", ".xml")
_DIST_SIZES = {"pinhole": (4, 5), "rational": (8, 12, 14), "fisheye": (4,)}
MAX_FOCAL_PX = 1e6
MAX_DIST_COEFF = 1e3
MAX_SIDE_PX = 65536
_STD_KEYS = ("fx", "fy", "cx", "cy")
_ZERO3 = np.zeros((3, 1))  # ``project``'s rotation and translation (read-only: shared by every call)
_ZERO3.flags.writeable = False


class CalibrationError(ConfigError):
    """A calibration file is missing, unreadable or holds values no camera has."""


@dataclass(frozen=True)
class CameraCalibration:
    """Intrinsics K (3x3, px), distortion (OpenCV order), image size (width, height) and how they were measured."""

    K: np.ndarray
    dist: np.ndarray
    size: tuple[int, int]
    model: str = ""  # "pinhole" | "rational" | "fisheye"; "" = from the number of coefficients
    rms_px: float | None = None  # the calibration's RMS reprojection error
    per_view_rms_px: tuple[float, ...] = ()
    std_intrinsics: dict | None = None  # standard deviations {fx, fy, cx, cy} (px)
    board: dict | None = None  # the board table it was calibrated with
    date: str = ""  # ISO 8601, UTC
    device: str = ""  # what camera (backend, index, serial)
    approximate: bool = False  # K guessed from the image size, not measured
    source: str = ""  # where it came from (a file path, "simulated", ...)
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        where = _label(self.source)
        K = _matrix(self.K, where)
        dist = _coefficients(self.dist, where)
        model = self.model or ("rational" if dist.size > 5 else "pinhole")
        if model not in MODELS:
            raise CalibrationError(f"{where}: model {model!r} is not one of {', '.join(MODELS)}")
        if dist.size == 0:
            dist = np.zeros(4 if model == "fisheye" else 5)
        if dist.size not in _DIST_SIZES[model]:
            raise CalibrationError(f"{where}: distortion_coefficients: a {model} model has "
                                   f"{' or '.join(map(str, _DIST_SIZES[model]))} coefficients, got {dist.size}")
        size = _size(self.size, where)
        _check_ranges(K, dist, size, where)
        rms = _optional_number(self.rms_px, "rms_px", where)
        per_view = tuple(_number(v, f"per_view_rms_px[{i}]", where) for i, v in enumerate(_seq(self.per_view_rms_px,
                                                                                                "per_view_rms_px", where)))
        std = None if self.std_intrinsics is None else _std(self.std_intrinsics, where)
        for key in ("board", "meta"):
            value = getattr(self, key)
            if value is not None and not isinstance(value, dict):
                raise CalibrationError(f"{where}: {key}: expected a table, got {type(value).__name__}")
        for key in ("date", "device", "source"):
            if not isinstance(getattr(self, key), str):
                raise CalibrationError(f"{where}: {key}: expected a string, got {getattr(self, key)!r}")
        if not isinstance(self.approximate, (bool, np.bool_)):
            raise CalibrationError(f"{where}: approximate: expected true or false, got {self.approximate!r}")
        for name, value in (("K", K), ("dist", dist), ("size", size), ("model", model), ("rms_px", rms),
                            ("per_view_rms_px", per_view), ("std_intrinsics", std),
                            ("approximate", bool(self.approximate))):
            object.__setattr__(self, name, value)
        K.setflags(write=False)
        dist.setflags(write=False)

    @property
    def fisheye(self) -> bool:
        return self.model == "fisheye"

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
        K = np.diag([sx, sy, 1.0]) @ self.K
        # Pixel centres: x' + 0.5 = s (x + 0.5).
        K[0, 2] = sx * (self.K[0, 2] + 0.5) - 0.5
        K[1, 2] = sy * (self.K[1, 2] + 0.5) - 0.5
        log.warning("%s: calibration for %sx%s scaled to %sx%s", self.source or "calibration", *self.size, *size)
        std = None if self.std_intrinsics is None else {
            "fx": self.std_intrinsics["fx"] * sx, "fy": self.std_intrinsics["fy"] * sy,
            "cx": self.std_intrinsics["cx"] * sx, "cy": self.std_intrinsics["cy"] * sy}
        per_view = tuple(v * sx for v in self.per_view_rms_px)
        return dataclasses.replace(self, K=K, size=size, std_intrinsics=std, per_view_rms_px=per_view,
                                   rms_px=None if self.rms_px is None else self.rms_px * sx,
                                   meta={**self.meta, "scaled_from": list(self.size)})

    def project(self, points_camera: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) of points (N, 3) given in the camera frame (z forward), through this lens model."""
        pts = np.asarray(points_camera, dtype=np.float64).reshape(-1, 1, 3)
        if self.fisheye:
            return cv2.fisheye.projectPoints(pts, _ZERO3, _ZERO3, self.K, self.dist)[0].reshape(-1, 2)
        return cv2.projectPoints(pts, _ZERO3, _ZERO3, self.K, self.dist)[0].reshape(-1, 2)

    def undistort_points(self, px: np.ndarray) -> np.ndarray:
        """Normalized image coordinates (N, 2) (x/z, y/z in the camera frame) of distorted pixels (N, 2).

        Iterates to convergence (OpenCV's default of 5 iterations leaves ~0.1 px at a strong lens's edge).
        """
        pts = np.asarray(px, dtype=np.float64).reshape(-1, 1, 2)
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
        if self.fisheye:
            return cv2.fisheye.undistortPoints(pts, self.K, self.dist, criteria=criteria).reshape(-1, 2)
        return cv2.undistortPoints(pts, self.K, self.dist, criteria=criteria).reshape(-1, 2)

    def to_dict(self) -> dict:
        """The JSON form (what ``save_calibration`` writes and ``calibration_from_dict`` reads)."""
        out: dict[str, Any] = {"camera_matrix": self.K.tolist(), "distortion_coefficients": self.dist.tolist(),
                               "image_width": self.size[0], "image_height": self.size[1], "model": self.model}
        if self.rms_px is not None:
            out["rms_px"] = self.rms_px
        if self.per_view_rms_px:
            out["per_view_rms_px"] = list(self.per_view_rms_px)
        if self.std_intrinsics is not None:
            out["std_intrinsics"] = dict(self.std_intrinsics)
        for key in ("board", "date", "device"):
            if getattr(self, key):
                out[key] = getattr(self, key)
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


# ------------------------------------------------------------------------------------------------ files

def load_calibration(path: str | Path) -> CameraCalibration:
    """Read a calibration from ``.json`` or OpenCV ``.yaml``/``.yml``/``.xml``; CalibrationError naming file and key."""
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
    """Write ``calib`` atomically as JSON or OpenCV YAML/XML (by suffix).

    An existing file is refused (FileExistsRefused) unless ``overwrite``; then the old one is kept as ``.bak``.
    """
    path = Path(path).expanduser()
    suffix = path.suffix.lower()
    if suffix in JSON_SUFFIXES:
        return atomic_write_json(path, calib.to_dict(), overwrite=overwrite)
    if suffix in STORAGE_SUFFIXES:
        return atomic_write_text(path, _storage_text(calib, suffix), overwrite=overwrite)
    raise CalibrationError(f"cannot write calibration {path}: unknown format {suffix!r}; use one of "
                           f"{', '.join(JSON_SUFFIXES + STORAGE_SUFFIXES)}")


# Field aliases accepted on read (the first is what we write).
_ALIASES = {
    "K": ("camera_matrix", "K", "cameraMatrix", "intrinsics"),
    "dist": ("distortion_coefficients", "dist", "dist_coeffs", "distCoeffs", "D"),
    "width": ("image_width", "width"),
    "height": ("image_height", "height"),
    "rms_px": ("rms_px", "rms", "avg_reprojection_error"),
    "per_view_rms_px": ("per_view_rms_px", "per_view_reprojection_errors"),
    "date": ("date", "calibration_time"),
}
_PLAIN = ("model", "std_intrinsics", "board", "device", "approximate", "meta")


def calibration_from_dict(data: dict, where: str = "") -> CameraCalibration:
    """A calibration from the fields a calibration file holds (``CameraCalibration.to_dict`` output, OpenCV's
    sample's names, our older ``rms``); CalibrationError naming ``where`` (the file: it becomes ``source``)
    and the key."""
    source, where = where, _label(where)
    if not isinstance(data, dict):
        raise CalibrationError(f"{where}: expected a table with camera_matrix, distortion_coefficients, "
                               f"image_width, image_height")
    key_K, K = _first(data, "K", "camera matrix", where)
    key_d, dist = _first(data, "dist", "distortion coefficients", where)
    key_w, w = _first(data, "width", "image width", where)
    key_h, h = _first(data, "height", "image height", where)
    K = _array(K, key_K, where)
    if K.size == 9:
        K = K.reshape(3, 3)
    dist = _array(dist, key_d, where).reshape(-1)
    for key, v in ((key_w, w), (key_h, h)):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not float(v).is_integer():
            raise CalibrationError(f"{where}: {key}: expected a whole number of pixels, got {v!r}")
    kw: dict[str, Any] = {}
    for name in ("rms_px", "per_view_rms_px", "date"):
        found = [k for k in _ALIASES[name] if data.get(k) is not None]
        if found:
            kw[name] = data[found[0]]
            if name != "date":
                kw[name] = _number(kw[name], found[0], where) if name == "rms_px" else \
                    tuple(_number(v, f"{found[0]}[{i}]", where) for i, v in enumerate(_seq(kw[name], found[0], where)))
    for name in _PLAIN:
        if data.get(name) is not None:
            kw[name] = data[name]
    if "fisheye_model" in data and "model" not in kw:
        kw["model"] = "fisheye" if data["fisheye_model"] else ""
    if isinstance(data.get("meta_json"), str) and "meta" not in kw:
        try:
            kw["meta"] = json.loads(data["meta_json"])
        except json.JSONDecodeError:
            raise CalibrationError(f"{where}: meta_json: not valid JSON") from None
    if isinstance(kw.get("approximate"), (int, float)) and not isinstance(kw.get("approximate"), bool) \
            and kw["approximate"] in (0, 1):
        kw["approximate"] = bool(kw["approximate"])  # FileStorage has no booleans
    if not isinstance(kw.get("model", ""), str):
        raise CalibrationError(f"{where}: model: expected one of {', '.join(MODELS)}, got {kw['model']!r}")
    return CameraCalibration(K, dist, (int(w), int(h)), source=source, **kw)


def _label(source: str) -> str:
    return f"calibration {source}" if source else "calibration"


def _first(data: dict, name: str, what: str, where: str) -> tuple[str, Any]:
    for k in _ALIASES[name]:
        if k in data and data[k] is not None:
            return k, data[k]
    raise CalibrationError(f"{where}: no {what} (expected one of the keys {', '.join(_ALIASES[name])})")


def _read_json(path: Path) -> dict:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        detail = "nested too deeply" if isinstance(exc, RecursionError) else str(exc)
        raise CalibrationError(f"calibration file {path} is not valid JSON: {detail}") from None
    if not isinstance(data, dict):
        raise CalibrationError(f"calibration file {path}: expected a JSON object with camera_matrix, "
                               f"distortion_coefficients, image_width, image_height")
    size = data.get("image_size") or data.get("size")
    if isinstance(size, (list, tuple)) and len(size) == 2:
        data.setdefault("image_width", size[0])
        data.setdefault("image_height", size[1])
    return data


def _read_storage(path: Path) -> dict:
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as exc:  # OpenCV's parser raises SystemError wrapping cv2.error
        detail = str(exc.__cause__ or exc).strip().splitlines()[-1]
        raise CalibrationError(f"calibration file {path} is not a readable OpenCV YAML/XML file: {detail}") from None
    try:
        if not fs.isOpened():
            raise CalibrationError(f"calibration file {path} could not be opened by cv2.FileStorage")
        return {key: _node_value(fs.getNode(key)) for key in fs.root().keys()}
    finally:
        fs.release()


def _node_value(node: cv2.FileNode) -> Any:
    """A FileStorage node as plain Python: matrices as arrays, maps as dicts, sequences as lists."""
    if node.isInt():
        return int(node.real())
    if node.isReal():
        return float(node.real())
    if node.isString():
        return node.string()
    if node.isSeq():
        return [_node_value(node.at(i)) for i in range(node.size())]
    if node.isMap():
        keys = set(node.keys())
        if {"dt", "data"} <= keys and ("rows" in keys or "sizes" in keys):  # an opencv-matrix / opencv-nd-matrix
            try:
                return node.mat()
            except cv2.error:
                return None
        return {k: _node_value(node.getNode(k)) for k in node.keys()}
    return None


def _storage_text(calib: CameraCalibration, suffix: str) -> str:
    fs = cv2.FileStorage(f"calibration{suffix}", cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY)
    fs.write("image_width", int(calib.size[0]))
    fs.write("image_height", int(calib.size[1]))
    fs.write("model", calib.model)
    if calib.fisheye:
        fs.write("fisheye_model", 1)
    fs.write("camera_matrix", calib.K)
    fs.write("distortion_coefficients", calib.dist.reshape(1, -1))
    if calib.rms_px is not None:
        fs.write("avg_reprojection_error", float(calib.rms_px))
    if calib.per_view_rms_px:
        fs.write("per_view_reprojection_errors", np.asarray(calib.per_view_rms_px, dtype=np.float64).reshape(-1, 1))
    for key, table in (("std_intrinsics", calib.std_intrinsics), ("board", calib.board)):
        if table:
            _write_map(fs, key, table)
    if calib.date:
        fs.write("calibration_time", calib.date)
    if calib.device:
        fs.write("device", calib.device)
    if calib.approximate:
        fs.write("approximate", 1)
    if calib.meta:
        fs.write("meta_json", json.dumps(calib.meta, default=str))
    return fs.releaseAndGetString()


def _write_map(fs: cv2.FileStorage, key: str, table: dict) -> None:
    fs.startWriteStruct(key, cv2.FileNode_MAP)
    for k, v in table.items():
        if isinstance(v, bool):
            fs.write(k, int(v))
        elif isinstance(v, (int, float, str)):
            fs.write(k, v)
        else:
            fs.write(k, json.dumps(v, default=str))
    fs.endWriteStruct()


# ------------------------------------------------------------------------------------------------ checks

def _array(value: Any, key: str, where: str) -> np.ndarray:
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise CalibrationError(f"{where}: {key}: expected numbers, got {value!r}"[:300]) from None


def _matrix(K: Any, where: str) -> np.ndarray:
    K = np.array(_array(K, "camera_matrix", where), dtype=np.float64)
    if K.size == 9:
        K = K.reshape(3, 3)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise CalibrationError(f"{where}: camera_matrix: expected a finite 3x3 matrix, got shape {K.shape}")
    if abs(K[2, 2] - 1.0) > 1e-9 or K[1, 0] or K[2, 0] or K[2, 1]:
        raise CalibrationError(f"{where}: camera_matrix is not of the form [[fx, s, cx], [0, fy, cy], [0, 0, 1]]: "
                               f"{K.tolist()}")
    return K


def _coefficients(dist: Any, where: str) -> np.ndarray:
    dist = np.array(_array(dist, "distortion_coefficients", where), dtype=np.float64).reshape(-1)
    if not np.all(np.isfinite(dist)):
        raise CalibrationError(f"{where}: distortion_coefficients: not finite: {dist.tolist()}")
    return dist


def _size(size: Any, where: str) -> tuple[int, int]:
    try:
        w, h = size
    except (TypeError, ValueError):
        raise CalibrationError(f"{where}: image size: expected (width, height), got {size!r}") from None
    for key, v in (("image_width", w), ("image_height", h)):
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or \
                not float(v).is_integer() or not 1 <= v <= MAX_SIDE_PX:
            raise CalibrationError(f"{where}: {key}: expected a whole number of pixels in 1..{MAX_SIDE_PX}, got {v!r}")
    return int(w), int(h)


def _check_ranges(K: np.ndarray, dist: np.ndarray, size: tuple[int, int], where: str) -> None:
    w, h = size
    for name, f in (("fx", K[0, 0]), ("fy", K[1, 1])):
        if not 0 < f < MAX_FOCAL_PX:
            raise CalibrationError(f"{where}: camera_matrix: {name} = {f:g} px is outside (0, {MAX_FOCAL_PX:g}); "
                                   f"check the file is a calibration of this camera")
    for name, c, side in (("cx", K[0, 2], w), ("cy", K[1, 2], h)):
        if not -side / 2 <= c <= 1.5 * side:
            raise CalibrationError(f"{where}: camera_matrix: {name} = {c:g} px lies more than half an image outside "
                                   f"the {w}x{h} image (allowed {-side / 2:g}..{1.5 * side:g}); was it calibrated at "
                                   f"another resolution?")
    if abs(K[0, 1]) > MAX_FOCAL_PX:
        raise CalibrationError(f"{where}: camera_matrix: skew {K[0, 1]:g} is not sensible (|s| < {MAX_FOCAL_PX:g})")
    big = np.flatnonzero(np.abs(dist) >= MAX_DIST_COEFF)
    if big.size:
        i = int(big[0])
        raise CalibrationError(f"{where}: distortion_coefficients[{i}] = {dist[i]:g}: every coefficient must be "
                               f"below {MAX_DIST_COEFF:g} in magnitude (no lens bends that much)")


def _number(value: Any, key: str, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) or \
            not math.isfinite(value) or value < 0:
        raise CalibrationError(f"{where}: {key}: expected a finite number of pixels >= 0, got {value!r}")
    return float(value)


def _optional_number(value: Any, key: str, where: str) -> float | None:
    return None if value is None else _number(value, key, where)


def _seq(value: Any, key: str, where: str) -> list:
    if isinstance(value, np.ndarray):
        return value.reshape(-1).tolist()
    if not isinstance(value, (list, tuple)):
        raise CalibrationError(f"{where}: {key}: expected a list of numbers, got {value!r}")
    return list(value)


def _std(value: Any, where: str) -> dict:
    if not isinstance(value, dict) or set(value) != set(_STD_KEYS):
        raise CalibrationError(f"{where}: std_intrinsics: expected a table with exactly {', '.join(_STD_KEYS)}, "
                               f"got {value!r}")
    return {k: _number(value[k], f"std_intrinsics.{k}", where) for k in _STD_KEYS}
