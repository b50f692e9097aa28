"""Record any camera or tracker stream to a folder that the ``playback`` backends read back unchanged.

Camera recording (folder)::

    camera.json    {"format": "surgapp-camera-recording", "version": 1, "frame", "calibration", "source"}
    images/000000.png ...   lossless, one per grabbed frame: PNG, or uncompressed BMP with
                            ``record_format = "bmp"`` (a 1280x720 PNG costs ~45 ms to encode and ~25 ms to
                            decode on one core, too slow for 30 fps; a BMP ~1 ms, at 2.7 MB per frame)
    stamps.csv     index,stamp,file

Tracker recording (folder)::

    tracker.json   {"format": "surgapp-tracker-recording", "version": 1, "frame", "tools", "units": "m"}
    poses.csv      stamp,tool,visible,quality,r00,r01,r02,tx,r10,r11,r12,ty,r20,r21,r22,tz  (metres)

While recording, rows go to ``<name>.csv.partial`` (flushed per row); ``close`` renames it to ``<name>.csv``
atomically, so a crashed recording is never mistaken for a complete one.  A session turns recording on
with ``record = "DIR"`` in any camera/tracker table (``surgapp.devices.factory.open_device`` wraps every
backend with :func:`with_recording`); an existing non-empty DIR is refused.
"""

from __future__ import annotations

import csv
import os
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from surgapp.devices.base import Camera, CameraFrame, Tracker, TrackerSample
from surgapp.errors import ConfigError, DeviceError
from surgapp.validation import json_loads
from surgapp.results.fileio import atomic_write_bytes, atomic_write_json

CAMERA_FORMAT = "surgapp-camera-recording"
TRACKER_FORMAT = "surgapp-tracker-recording"
FORMAT_VERSION = 1
POSE_COLUMNS = ("r00", "r01", "r02", "tx", "r10", "r11", "r12", "ty", "r20", "r21", "r22", "tz")
TRACKER_HEADER = ("stamp", "tool", "visible", "quality") + POSE_COLUMNS
CAMERA_HEADER = ("index", "stamp", "file")
IMAGE_FORMATS = ("png", "bmp")


def prepare_dir(path: str | Path, what: str) -> Path:
    """Create the recording folder; refuse one that already holds files (recordings are never overwritten)."""
    path = Path(path).expanduser()
    if path.exists() and (not path.is_dir() or any(path.iterdir())):
        raise ConfigError(f"record = {str(path)!r}: the {what} recording folder already exists and is not empty; "
                          f"choose a new folder (recordings are never overwritten)")
    path.mkdir(parents=True, exist_ok=True)
    return path


class _CsvLog:
    """Rows appended to ``name.partial`` and flushed each time; ``close`` publishes ``name`` atomically."""

    def __init__(self, path: Path, header: Sequence[str]) -> None:
        self.path = path
        self.partial = path.with_name(path.name + ".partial")
        self._fh = open(self.partial, "x", newline="", encoding="utf-8")
        self._w = csv.writer(self._fh)
        self._w.writerow(header)

    def row(self, values: Sequence[Any]) -> None:
        self._w.writerow(values)
        self._fh.flush()

    def close(self) -> None:
        if self._fh.closed:
            return
        self._fh.flush()
        os.fsync(self._fh.fileno())
        self._fh.close()
        os.replace(self.partial, self.path)


class CameraRecording:
    """Writes frames to a camera recording folder (see the module docstring)."""

    def __init__(self, path: str | Path, *, frame: str, calibration: dict | None, source: str = "",
                 image_format: str = "png") -> None:
        if image_format not in IMAGE_FORMATS:
            raise ConfigError(f"record_format = {image_format!r}: expected one of {', '.join(IMAGE_FORMATS)}")
        self.image_format = image_format
        self.dir = prepare_dir(path, "camera")
        (self.dir / "images").mkdir()
        atomic_write_json(self.dir / "camera.json", {"format": CAMERA_FORMAT, "version": FORMAT_VERSION,
                                                     "frame": frame, "calibration": calibration, "source": source})
        self._log = _CsvLog(self.dir / "stamps.csv", CAMERA_HEADER)
        self._n = 0

    def write(self, frame: CameraFrame) -> None:
        import cv2
        ok, data = cv2.imencode(f".{self.image_format}", frame.image)
        if not ok:
            raise DeviceError(f"could not encode frame {frame.index} as {self.image_format.upper()} for the "
                              f"recording in {self.dir}")
        name = f"images/{self._n:06d}.{self.image_format}"
        atomic_write_bytes(self.dir / name, data.tobytes())
        self._log.row((frame.index, repr(float(frame.stamp)), name))
        self._n += 1

    def close(self) -> None:
        self._log.close()


class TrackerRecording:
    """Writes tracker samples to a tracker recording folder (see the module docstring)."""

    def __init__(self, path: str | Path, *, frame: str, tools: Sequence[str], source: str = "") -> None:
        self.dir = prepare_dir(path, "tracker")
        atomic_write_json(self.dir / "tracker.json", {"format": TRACKER_FORMAT, "version": FORMAT_VERSION,
                                                      "frame": frame, "tools": list(tools), "units": "m",
                                                      "source": source})
        self._log = _CsvLog(self.dir / "poses.csv", TRACKER_HEADER)

    def write(self, sample: TrackerSample) -> None:
        stamp = repr(float(sample.stamp))
        for name, tool in sample.tools.items():
            if tool.visible:
                pose = [repr(float(v)) for v in np.asarray(tool.T_tracker_tool, dtype=float)[:3, :4].reshape(-1)]
                self._log.row((stamp, name, 1, repr(float(tool.quality)), *pose))
            else:
                self._log.row((stamp, name, 0, repr(float(tool.quality)), *([""] * 12)))

    def close(self) -> None:
        self._log.close()


class _Recorded:
    """What the recording wrappers share: open the inner device, then the recording (releasing the
    device if the folder is refused); save each item handed out; close both."""

    inner: Any
    _rec: Any

    def _wrap(self, inner: Any, path: str | Path) -> None:
        self.inner = inner
        self.backend = inner.backend
        self.path = Path(path)
        self._rec = None

    def _new_recording(self) -> Any:
        raise NotImplementedError

    def open(self) -> Any:
        self.inner.open()
        try:
            self._rec = self._new_recording()
        except BaseException:
            self.inner.close()
            raise
        return self

    def _save(self, item: Any) -> Any:
        if self._rec is None:
            raise DeviceError(f"devices.{self.inner.role}: grab()/read() before open()")
        self._rec.write(item)
        return item

    def close(self) -> None:
        if self._rec is not None:
            self._rec.close()
        self.inner.close()


class RecordingCamera(_Recorded, Camera):
    """A camera that saves every frame it hands out; everything else is the wrapped camera's."""

    def __init__(self, inner: Camera, path: str | Path, image_format: str = "png") -> None:
        Camera.__init__(self, inner.role)
        self.image_format = image_format  # checked by open_device (and by CameraRecording when it is made)
        self._wrap(inner, path)

    frame = property(lambda self: self.inner.frame)
    K = property(lambda self: self.inner.K)
    dist = property(lambda self: self.inner.dist)
    size = property(lambda self: self.inner.size)
    calibration = property(lambda self: self.inner.calibration)
    live = property(lambda self: self.inner.live)

    def _new_recording(self) -> CameraRecording:
        calib_dict = self.inner.calibration.to_dict()
        return CameraRecording(self.path, frame=self.inner.frame, calibration=calib_dict, source=self.inner.backend,
                               image_format=self.image_format)

    def grab(self, timeout: float = 5.0) -> CameraFrame:
        return self._save(self.inner.grab(timeout))


class RecordingTracker(_Recorded, Tracker):
    """A tracker that saves every sample it hands out; everything else is the wrapped tracker's."""

    def __init__(self, inner: Tracker, path: str | Path) -> None:
        Tracker.__init__(self, inner.role)
        self._wrap(inner, path)

    frame = property(lambda self: self.inner.frame)
    tools = property(lambda self: self.inner.tools)

    def _new_recording(self) -> TrackerRecording:
        return TrackerRecording(self.path, frame=self.inner.frame, tools=self.inner.tools, source=self.inner.backend)

    def read(self, timeout: float = 1.0) -> TrackerSample:
        return self._save(self.inner.read(timeout))


def with_recording(device: Any, record: str | None, image_format: str = "png") -> Any:
    """``device`` wrapped so it records to ``record`` (a folder), or unchanged when ``record`` is empty.

    ``open_device`` calls this for the ``record`` (and ``record_format``) keys of every camera/tracker table.
    """
    if not record:
        return device
    if isinstance(device, Camera):
        return RecordingCamera(device, record, image_format)
    if isinstance(device, Tracker):
        return RecordingTracker(device, record)
    raise ConfigError(f"devices.{device.role}.record: only cameras and trackers can be recorded")


def read_json_header(path: Path, expected_format: str) -> dict:
    """The recording's JSON header, checked for format and version; DeviceError when unreadable."""
    try:
        head = json_loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise DeviceError(f"{path} is not a readable recording header: {exc}") from None
    if not isinstance(head, dict) or head.get("format") != expected_format:
        raise DeviceError(f"{path}: not a {expected_format} header (format = {head.get('format')!r})"
                          if isinstance(head, dict) else f"{path}: not a {expected_format} header")
    if head.get("version") != FORMAT_VERSION:
        raise DeviceError(f"{path}: recording format version {head.get('version')!r}, this surgapp reads "
                          f"version {FORMAT_VERSION}")
    return head
