"""Playback backends: re-process recorded camera images and tracker poses in batch, deterministically.

Camera ``path`` may be a recording folder written by ``record = "DIR"`` (surgapp.devices.record), a plain
folder of images (sorted by name), or a video file; stamps come from the recording, a ``stamps`` file
(CSV with a ``stamp`` column, or JSON list / {"stamps": [...]}), or ``fps``.  Tracker ``path`` may be a
recording folder, a poses CSV in the recording's columns, or a JSON file
``{"frame", "tools", "units", "samples": [{"stamp", "tools": {name: {"T": 4x4, "quality"} | null}}]}``.
Every frame is delivered once, in order; after the last one ``grab``/``read`` raise EndOfStream.
With ``realtime = true`` a camera plays at its recorded pace instead, as a live camera would: ``grab``
waits for the next frame's time, skips (image folders and recordings) the frames whose time passed
while nobody grabbed, and stamps each frame with the session clock when it is delivered.
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from surgapp.devices.base import Camera, CameraFrame, ToolSample, Tracker, TrackerSample
from surgapp.devices.calibration_io import resolve_calibration
from surgapp.vision.calibration import CameraCalibration, calibration_from_dict
from surgapp.devices.factory import DeviceEnv, check_params, takes
from surgapp.devices.record import CAMERA_FORMAT, POSE_COLUMNS, TRACKER_FORMAT, read_json_header
from surgapp.errors import ConfigError, DeviceError, EndOfStream
from surgapp.validation import json_loads

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")

CAMERA_PARAMS: dict[str, Any] = {"path": str, "stamps": str, "fps": float, "calibration": str,
                                 "approximate_intrinsics": bool, "frame": str, "restamp": bool, "realtime": bool}
TRACKER_PARAMS: dict[str, Any] = {"path": str, "frame": str, "tools": list, "units": str, "restamp": bool}


@takes(CAMERA_PARAMS)
def open_playback_camera(role: str, params: dict, env: DeviceEnv) -> Camera:
    """Factory for ``backend = "playback"`` cameras (see the module docstring for ``path``)."""
    check_params(role, params, CAMERA_PARAMS)
    if "path" not in params:
        raise ConfigError(f"devices.{role}.path: missing; set it to a recording folder, an image folder or a video file")
    _check_exists(role, "path", params["path"], "a recording folder, an image folder or a video file")
    if params.get("stamps"):
        _check_exists(role, "stamps", params["stamps"], "a CSV or JSON file of frame stamps")
    if params.get("fps", 30.0) <= 0:
        raise ConfigError(f"devices.{role}.fps: the frame rate that stamps frames without recorded stamps must be "
                          f"positive, got {params['fps']!r}")
    cam = PlaybackCamera(role, params["path"], env, stamps=params.get("stamps"), fps=params.get("fps", 30.0),
                         calibration=params.get("calibration"),
                         approximate_intrinsics=params.get("approximate_intrinsics", False),
                         frame=params.get("frame"), restamp=params.get("restamp", False),
                         realtime=params.get("realtime", False))
    return cam


@takes(TRACKER_PARAMS)
def open_playback_tracker(role: str, params: dict, env: DeviceEnv) -> Tracker:
    """Factory for ``backend = "playback"`` trackers (see the module docstring for ``path``)."""
    check_params(role, params, TRACKER_PARAMS)
    if "path" not in params:
        raise ConfigError(f"devices.{role}.path: missing; set it to a tracker recording folder, CSV or JSON file")
    units = params.get("units", "m")
    if units not in ("m", "mm"):
        raise ConfigError(f"devices.{role}.units: {units!r} is not one of 'm', 'mm'")
    _check_exists(role, "path", params["path"], "a tracker recording folder, CSV or JSON file")
    tracker = PlaybackTracker(role, params["path"], env, frame=params.get("frame"), tools=params.get("tools"),
                              units=units, restamp=params.get("restamp", False))
    return tracker


def _check_exists(role: str, key: str, value: Any, what: str) -> None:
    """Bad input, found before the run starts: the session names a file that is not there."""
    if not isinstance(value, str) or not value.strip():
        raise ConfigError(f"devices.{role}.{key}: expected the path of {what}, got {value!r}")
    if not Path(value).expanduser().exists():
        raise ConfigError(f"devices.{role}.{key}: {value} does not exist; expected {what}")


# ----------------------------------------------------------------------------------------------- camera


class PlaybackCamera(Camera):
    """Frames from a recording, an image folder or a video file, in order, with their recorded stamps."""

    backend = "playback"

    def __init__(self, role: str, path: str | Path, env: DeviceEnv, *, stamps: str | None = None,
                 fps: float = 30.0, calibration: str | None = None, approximate_intrinsics: bool = False,
                 frame: str | None = None, restamp: bool = False, realtime: bool = False) -> None:
        super().__init__(role)
        self.path = Path(path).expanduser()
        self.env = env
        self._realtime = realtime
        self.live = realtime
        self._t_start: float | None = None  # host time of frame 0 when playing in real time
        self.skipped = 0  # frames skipped in real time because their time had passed
        self._stamps_path = stamps
        self._fps = float(fps)
        self._calibration_path = calibration
        self._approximate = approximate_intrinsics
        self._frame_override = frame
        self._restamp = restamp
        self._files: list[Path] | None = None
        self._stamps: list[float] | None = None
        self._cap: Any = None
        self._next = 0
        self._first: np.ndarray | None = None
        self.calibration: CameraCalibration | None = None

    # --- lifecycle

    def open(self) -> "PlaybackCamera":
        if not self.path.exists():
            raise DeviceError(f"devices.{self.role}.path: {self.path} does not exist")
        embedded: CameraCalibration | None = None
        self.frame = self._frame_override or self.role
        if self.path.is_dir():
            embedded = self._open_folder()
        else:
            self._open_video()
        if self._stamps_path:
            self._stamps = read_stamps(Path(self._stamps_path).expanduser())
        if self._stamps is not None and self._files is not None and len(self._stamps) != len(self._files):
            raise DeviceError(f"devices.{self.role}: {len(self._files)} images but {len(self._stamps)} stamps; "
                              f"the stamps file must list one stamp per image")
        self._first = self._load(0)
        h, w = self._first.shape[:2]
        self.size = (w, h)
        self.calibration = resolve_calibration(self.role, self._calibration_path, self._approximate, self.size,
                                               embedded)
        self.K, self.dist = self.calibration.K, self.calibration.dist
        return self

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    def grab(self, timeout: float = 5.0) -> CameraFrame:
        i = self._next
        if self._first is None:
            raise DeviceError(f"devices.{self.role}: grab() before open()")
        if self._realtime:
            i = self._skip_late(i)
        if self._at_end(i):
            raise EndOfStream(f"devices.{self.role}: end of stream after {i} frames of {self.path}")
        image = self._first if i == 0 else self._load(i)
        if self._realtime:
            self._wait_until_due(i)
        if image.shape[:2] != (self.size[1], self.size[0]):
            turned = image.shape[:2] == tuple(self.size)
            what = self._files[i] if self._files is not None else f"frame {i} of {self.path}"
            message = (f"{what} is {image.shape[1]}x{image.shape[0]}, the stream started at "
                       f"{self.size[0]}x{self.size[1]}"
                       + (" (its pixels are turned by 90 degrees: rotate it back or leave it out)" if turned else ""))
            if self._files is not None:  # a photo in the user's folder: bad input, not a device fault
                raise ConfigError(f"devices.{self.role}.path: {message}")
            raise DeviceError(f"devices.{self.role}: {message}")
        self._next = i + 1
        return CameraFrame(image=image, stamp=self._stamp(i), K=self.K, dist=self.dist, frame=self.frame, index=i)

    # --- sources

    def _open_folder(self) -> CameraCalibration | None:
        header = self.path / "camera.json"
        embedded = None
        if header.exists():
            head = read_json_header(header, CAMERA_FORMAT)
            self.frame = self._frame_override or head.get("frame") or self.role
            if head.get("calibration"):
                embedded = calibration_from_dict(dict(head["calibration"]), str(header))
        table = self.path / "stamps.csv"
        if table.exists():
            rows = read_csv_rows(table, required=("stamp", "file"))
            self._files = [self.path / r["file"] for r in rows]
            self._stamps = [_number(r["stamp"], table, n) for n, r in enumerate(rows, start=2)]
        elif (self.path / "stamps.csv.partial").exists():
            raise DeviceError(f"{self.path} is an unfinished recording (stamps.csv.partial, no stamps.csv): the "
                              f"recording process stopped before closing. Rename stamps.csv.partial to stamps.csv "
                              f"to play back what was saved")
        else:
            folder = self.path / "images" if (self.path / "images").is_dir() else self.path
            self._files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not self._files:
            raise ConfigError(f"devices.{self.role}.path: {self.path} holds no images "
                              f"({', '.join(IMAGE_SUFFIXES)}); point it at the folder with the images")
        return embedded

    def _open_video(self) -> None:
        import cv2
        self._cap = cv2.VideoCapture(str(self.path))
        if not self._cap.isOpened():
            raise DeviceError(f"devices.{self.role}.path: cannot open {self.path} as a video (corrupt, or a format "
                              f"this OpenCV build cannot decode)")

    def _load(self, i: int) -> np.ndarray:
        import cv2
        if self._files is not None:
            path = self._files[i]
            # The pixels as the sensor wrote them: an EXIF orientation tag (a phone turned upright) says only how
            # to show a photo, and one calibration holds for one sensor grid.
            image = cv2.imread(str(path), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION) if path.is_file() else None
            if image is None:
                raise DeviceError(f"devices.{self.role}: image {path} is missing or corrupt (cannot be decoded)")
            return image
        ok, image = self._cap.read()
        if not ok or image is None:
            if i == 0:
                raise DeviceError(f"devices.{self.role}: {self.path} has no decodable frame (corrupt or empty video)")
            if self._stamps is not None:
                raise DeviceError(f"devices.{self.role}: {self.path} ended after {i} frames but the stamps list "
                                  f"{len(self._stamps)} (truncated video?)")
            raise EndOfStream(f"devices.{self.role}: end of stream after {i} frames of {self.path}")
        return image

    def _at_end(self, i: int) -> bool:
        if self._files is not None:
            return i >= len(self._files)
        return self._stamps is not None and i >= len(self._stamps)

    def _recorded_offset(self, i: int) -> float:
        """Seconds from frame 0 to frame ``i`` in the recording."""
        if self._stamps is not None:
            return self._stamps[i] - self._stamps[0]
        return i / self._fps

    def _skip_late(self, i: int) -> int:
        """The newest frame whose time has come (a live camera keeps only the newest image)."""
        import time
        if self._t_start is None or self._files is None:
            return i
        now = time.monotonic()
        while not self._at_end(i + 1) and self._t_start + self._recorded_offset(i + 1) <= now:
            i += 1
            self.skipped += 1
        return i

    def _wait_until_due(self, i: int) -> None:
        import time
        if self._t_start is None:
            self._t_start = time.monotonic() - self._recorded_offset(i)
        delay = self._t_start + self._recorded_offset(i) - time.monotonic()
        if delay > 0:
            time.sleep(delay)

    def _stamp(self, i: int) -> float:
        if self._restamp or self._realtime:
            return float(self.env.clock())
        if self._stamps is not None:
            return self._stamps[i]
        return i / self._fps


# ----------------------------------------------------------------------------------------------- tracker


class PlaybackTracker(Tracker):
    """Tracker samples from a recording, CSV or JSON file, in order; publishes visible tools in the registry."""

    backend = "playback"

    def __init__(self, role: str, path: str | Path, env: DeviceEnv, *, frame: str | None = None,
                 tools: Sequence[str] | None = None, units: str = "m", restamp: bool = False) -> None:
        super().__init__(role)
        self.path = Path(path).expanduser()
        self.env = env
        self._frame_override = frame
        self._tools_override = list(tools) if tools else None
        self._units = units
        self._restamp = restamp
        self._samples: list[TrackerSample] | None = None
        self._next = 0
        self.frame = frame or role
        self.tools: list[str] = list(tools or [])

    def open(self) -> "PlaybackTracker":
        if not self.path.exists():
            raise DeviceError(f"devices.{self.role}.path: {self.path} does not exist")
        meta: dict = {}
        if self.path.is_dir():
            header = self.path / "tracker.json"
            if header.exists():
                meta = read_json_header(header, TRACKER_FORMAT)
            table = self.path / "poses.csv"
            if not table.exists():
                hint = (" (poses.csv.partial exists: an unfinished recording; rename it to poses.csv)"
                        if (self.path / "poses.csv.partial").exists() else "")
                raise DeviceError(f"devices.{self.role}.path: {self.path} has no poses.csv{hint}")
            samples, names = _samples_from_csv(table, meta.get("units", self._units))
        elif self.path.suffix.lower() == ".csv":
            samples, names = _samples_from_csv(self.path, self._units)
        elif self.path.suffix.lower() == ".json":
            samples, names, meta = _samples_from_json(self.path, self._units)
        else:
            raise DeviceError(f"devices.{self.role}.path: {self.path} is neither a recording folder, a .csv nor a .json")
        self.frame = self._frame_override or meta.get("frame") or self.role
        self.tools = self._tools_override or list(meta.get("tools") or names)
        self._samples = samples
        return self

    def read(self, timeout: float = 1.0) -> TrackerSample:
        if self._samples is None:
            raise DeviceError(f"devices.{self.role}: read() before open()")
        if self._next >= len(self._samples):
            raise EndOfStream(f"devices.{self.role}: end of stream after {self._next} samples of {self.path}")
        sample = self._samples[self._next]
        self._next += 1
        # Tools the session names but the file lacks at this stamp are "not visible".
        tools = {name: sample.tools.get(name, ToolSample(None)) for name in self.tools}
        stamp = float(self.env.clock()) if self._restamp else sample.stamp
        sample = TrackerSample(stamp=stamp, tools=tools)
        publish_tracker_sample(self.env.frames, self.frame, sample, source=f"{self.backend}:{self.role}")
        return sample


def publish_tracker_sample(frames: Any, tracker_frame: str, sample: TrackerSample, source: str) -> None:
    """Put every visible ``T_<tracker>_<tool>`` of ``sample`` into the registry at the sample's stamp."""
    if frames is None:
        return
    for name, tool in sample.tools.items():
        if tool.visible:
            frames.set(tracker_frame, name, tool.T_tracker_tool, stamp=sample.stamp, source=source,
                       meta={"quality": tool.quality})


# ----------------------------------------------------------------------------------------------- files


def read_csv_rows(path: Path, required: Sequence[str]) -> list[dict]:
    """Rows of a CSV with a header; DeviceError naming the missing columns or the bad file."""
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            reader = csv.DictReader(fh)
            missing = [c for c in required if c not in (reader.fieldnames or [])]
            if missing:
                raise DeviceError(f"{path}: missing column(s) {', '.join(missing)}; header is "
                                  f"{', '.join(reader.fieldnames or []) or 'empty'}")
            rows = list(reader)
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise DeviceError(f"{path} is not a readable CSV file: {exc}") from None
    for n, row in enumerate(rows, start=2):
        if None in row or any(row.get(c) is None for c in required):
            raise DeviceError(f"{path}, line {n}: wrong number of fields (corrupt or truncated file)")
    return rows


def read_stamps(path: Path) -> list[float]:
    """Frame stamps (s) from a CSV (``stamp`` column) or JSON (a list, or {"stamps": [...]})."""
    if not path.is_file():
        raise DeviceError(f"stamps file {path} does not exist")
    if path.suffix.lower() == ".json":
        try:
            data = json_loads(path.read_text(encoding="utf-8"))
        except ValueError as exc:  # UnicodeDecodeError and JSONDecodeError are ValueErrors
            raise DeviceError(f"stamps file {path} is not valid JSON: {exc}") from None
        values = data.get("stamps") if isinstance(data, dict) else data
        if not isinstance(values, list):
            raise DeviceError(f"stamps file {path}: expected a list of seconds or {{\"stamps\": [...]}}")
        stamps = [_number(v, path, i) for i, v in enumerate(values)]
    else:
        stamps = [_number(r["stamp"], path, n) for n, r in enumerate(read_csv_rows(path, ("stamp",)), start=2)]
    if any(b < a for a, b in zip(stamps, stamps[1:])):
        raise DeviceError(f"stamps file {path}: stamps must not decrease")
    return stamps


def _number(value: Any, path: Path, where: int) -> float:
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise DeviceError(f"{path}, entry {where}: {value!r} is not a number") from None
    if not np.isfinite(out):
        raise DeviceError(f"{path}, entry {where}: {value!r} is not finite")
    return out


def _checked_pose(T: np.ndarray, units: str, path: Path, where: str) -> np.ndarray:
    T = np.array(T, dtype=np.float64)
    if T.shape == (3, 4):
        T = np.vstack([T, [0.0, 0.0, 0.0, 1.0]])
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise DeviceError(f"{path}, {where}: a pose must be a finite 4x4 (or 3x4) matrix")
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-4 or np.linalg.det(R) < 0:
        raise DeviceError(f"{path}, {where}: the rotation part is not a rotation matrix")
    if units == "mm":
        T[:3, 3] /= 1000.0
    return T


def _samples_from_csv(path: Path, units: str) -> tuple[list[TrackerSample], list[str]]:
    rows = read_csv_rows(path, ("stamp", "tool", "visible") + POSE_COLUMNS)
    grouped: dict[float, dict[str, ToolSample]] = {}
    names: list[str] = []
    for n, row in enumerate(rows, start=2):
        stamp = _number(row["stamp"], path, n)
        name = row["tool"]
        if name not in names:
            names.append(name)
        quality = _number(row.get("quality") or 0.0, path, n)
        if row["visible"].strip() in ("1", "true", "True"):
            values = [_number(row[c], path, n) for c in POSE_COLUMNS]
            T = _checked_pose(np.reshape(values, (3, 4)), units, path, f"line {n}")
            grouped.setdefault(stamp, {})[name] = ToolSample(T, quality)
        else:
            grouped.setdefault(stamp, {})[name] = ToolSample(None, quality)
    stamps = list(grouped)
    if any(b < a for a, b in zip(stamps, stamps[1:])):
        raise DeviceError(f"{path}: rows must be ordered by stamp")
    return [TrackerSample(s, grouped[s]) for s in stamps], names


def _samples_from_json(path: Path, units: str) -> tuple[list[TrackerSample], list[str], dict]:
    try:
        data = json_loads(path.read_text(encoding="utf-8"))
    except ValueError as exc:  # UnicodeDecodeError and JSONDecodeError are ValueErrors
        raise DeviceError(f"tracker file {path} is not valid JSON: {exc}") from None
    if not isinstance(data, dict) or not isinstance(data.get("samples"), list):
        raise DeviceError(f"tracker file {path}: expected {{\"samples\": [{{\"stamp\": s, \"tools\": {{...}}}}]}}")
    units = data.get("units", units)
    if units not in ("m", "mm"):
        raise DeviceError(f"tracker file {path}: units {units!r} is not one of 'm', 'mm'")
    samples, names, last = [], [], -np.inf
    for i, entry in enumerate(data["samples"]):
        if not isinstance(entry, dict) or not isinstance(entry.get("tools", {}), dict):
            raise DeviceError(f"{path}, sample {i}: expected {{\"stamp\": s, \"tools\": {{name: {{\"T\": ...}}}}}}")
        stamp = _number(entry.get("stamp"), path, i)
        if stamp < last:
            raise DeviceError(f"{path}: samples must be ordered by stamp (sample {i})")
        last = stamp
        tools = {}
        for name, tool in entry.get("tools", {}).items():
            if name not in names:
                names.append(name)
            if tool is None or tool.get("T") is None:
                tools[name] = ToolSample(None, float((tool or {}).get("quality", 0.0)))
            else:
                T = _checked_pose(tool["T"], units, path, f"sample {i} tool {name!r}")
                tools[name] = ToolSample(T, float(tool.get("quality", 0.0)))
        samples.append(TrackerSample(stamp, tools))
    meta = {k: data[k] for k in ("frame", "tools") if k in data}
    return samples, names, meta
