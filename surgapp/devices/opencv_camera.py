"""OpenCV camera backend: a USB/built-in camera by index, a video file, or a stream URL (cv2.VideoCapture).

Live sources (a device index, a URL) are read by a grab thread that keeps only the newest frame, so a slow
plugin always sees the present and never a backlog; a video file is read frame by frame in ``grab`` so no
frame is skipped (use ``latest = true`` to treat a file like a live source).  Stamps are the session clock
(``env.clock``, the host's monotonic clock for real devices) at the moment the frame arrived.  Intrinsics come
from a calibration file; without one, opening fails unless ``approximate_intrinsics = true``.
"""

from __future__ import annotations

import logging
import threading
from pathlib import Path
from typing import Any

import numpy as np

from surgapp.devices.base import Camera, CameraFrame
from surgapp.devices.calibration_io import resolve_calibration
from surgapp.vision.calibration import CameraCalibration
from surgapp.devices.factory import DeviceEnv, check_params, takes
from surgapp.errors import ConfigError, DeviceError, EndOfStream

log = logging.getLogger(__name__)

PARAMS: dict[str, Any] = {"source": object, "width": int, "height": int, "fps": float, "fourcc": str,
                          "api": str, "calibration": str, "approximate_intrinsics": bool, "frame": str,
                          "latest": bool}
APIS = {"any": "CAP_ANY", "v4l2": "CAP_V4L2", "ffmpeg": "CAP_FFMPEG", "gstreamer": "CAP_GSTREAMER",
        "dshow": "CAP_DSHOW", "msmf": "CAP_MSMF", "avfoundation": "CAP_AVFOUNDATION"}


@takes(PARAMS)
def open_opencv_camera(role: str, params: dict, env: DeviceEnv) -> Camera:
    """Factory for ``backend = "opencv"``: ``source`` is a device index (default 0), a video file or a URL."""
    check_params(role, params, PARAMS)
    source = params.get("source", 0)
    if isinstance(source, bool) or not isinstance(source, (int, str)) or source == "":
        raise ConfigError(f"devices.{role}.source: expected a device index (0, 1, ...), a video file path or a "
                          f"stream URL, got {source!r}")
    if isinstance(source, int) and source < 0:  # OpenCV 5.1 crashes the process on index -1 without a camera
        raise ConfigError(f"devices.{role}.source: a device index is 0, 1, ...; got {source} (list devices with "
                          f"`v4l2-ctl --list-devices` on Linux)")
    api = params.get("api", "any")
    if api not in APIS:
        raise ConfigError(f"devices.{role}.api: {api!r} is not one of {', '.join(APIS)}")
    fourcc = params.get("fourcc")
    if fourcc is not None and len(fourcc) != 4:
        raise ConfigError(f"devices.{role}.fourcc: expected four characters such as \"MJPG\", got {fourcc!r}")
    for key, hi in (("width", 16384), ("height", 16384), ("fps", 1000.0)):  # past any camera OpenCV drives
        if key in params and not 0 < params[key] <= hi:
            raise ConfigError(f"devices.{role}.{key}: must be in (0, {hi}], got {params[key]!r}")
    cam = OpenCVCamera(role, source, env, width=params.get("width"), height=params.get("height"),
                       fps=params.get("fps"), fourcc=fourcc, api=api, calibration=params.get("calibration"),
                       approximate_intrinsics=params.get("approximate_intrinsics", False),
                       frame=params.get("frame", role), latest=params.get("latest"))
    return cam


def _quiet_capture(src: int | str, api: int) -> Any:
    """cv2.VideoCapture without OpenCV's own WARN lines on stderr: a source that cannot open gets our
    one-line DeviceError instead of backend chatter (V4L2 / FFMPEG) above it."""
    import cv2

    level = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)
    try:
        return cv2.VideoCapture(src, api)
    finally:
        cv2.utils.logging.setLogLevel(level)


def _is_file_source(source: int | str) -> bool:
    return isinstance(source, str) and "://" not in source and not source.isdigit()


class OpenCVCamera(Camera):
    """A cv2.VideoCapture behind the Camera interface (see the module docstring)."""

    backend = "opencv"

    def __init__(self, role: str, source: int | str, env: DeviceEnv, *, width: int | None = None,
                 height: int | None = None, fps: float | None = None, fourcc: str | None = None, api: str = "any",
                 calibration: str | None = None, approximate_intrinsics: bool = False, frame: str | None = None,
                 latest: bool | None = None) -> None:
        super().__init__(role)
        self.source = int(source) if isinstance(source, str) and source.isdigit() else source
        self.env = env
        self.frame = frame or role
        self._request = {"width": width, "height": height, "fps": fps, "fourcc": fourcc}
        self._api = api
        self._calibration_path = calibration
        self._approximate = approximate_intrinsics
        self._is_file = _is_file_source(self.source)
        self.latest = (not self._is_file) if latest is None else latest
        self.live = self.latest  # a device or stream: a view may show every frame (surgapp.devices.live)
        self.calibration: CameraCalibration | None = None
        self._cap: Any = None
        self._thread: threading.Thread | None = None
        self._cond = threading.Condition()
        self._stop = False
        self._newest: tuple[np.ndarray, float, int] | None = None
        self._ended = False
        self._failure: str | None = None
        self._count = 0  # frames read from the device
        self._returned = -1  # index of the last frame handed out

    # --- lifecycle

    def open(self) -> "OpenCVCamera":
        import cv2
        if self._is_file and not Path(self.source).expanduser().is_file():
            raise DeviceError(f"devices.{self.role}.source: video file {self.source} does not exist")
        src = str(Path(self.source).expanduser()) if self._is_file else self.source
        self._cap = _quiet_capture(src, getattr(cv2, APIS[self._api]))
        if not self._cap.isOpened():
            what = f"camera {src}" if isinstance(src, int) else f"{src}"
            hint = ("no such device, or another program is using it (on Linux list devices with "
                    "`v4l2-ctl --list-devices`)" if isinstance(src, int) else
                    "corrupt file or a format/URL this OpenCV build cannot open")
            raise DeviceError(f"devices.{self.role}: cannot open {what}: {hint}")
        self._apply_request()
        first, stamp = self._read_first()
        h, w = first.shape[:2]
        self.size = (w, h)
        req_w, req_h = self._request["width"], self._request["height"]
        if (req_w and req_w != w) or (req_h and req_h != h):
            log.warning("devices.%s: requested %sx%s, the camera delivers %dx%d", self.role, req_w, req_h, w, h)
        try:
            self.calibration = resolve_calibration(self.role, self._calibration_path, self._approximate, self.size)
        except Exception:
            self._cap.release()
            raise
        self.K, self.dist = self.calibration.K, self.calibration.dist
        self._newest = (first, stamp, 0)
        self._count = 1
        if self.latest:
            self._thread = threading.Thread(target=self._grab_loop, name=f"opencv-camera-{self.role}", daemon=True)
            self._thread.start()
        return self

    def close(self) -> None:
        with self._cond:
            self._stop = True
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    # --- frames

    def grab(self, timeout: float = 5.0) -> CameraFrame:
        if self._cap is None:
            raise DeviceError(f"devices.{self.role}: grab() before open() or after close()")
        if self.latest:
            image, stamp, index = self._wait_newest(timeout)
        else:
            image, stamp, index = self._read_next()
        self._returned = index
        return CameraFrame(image=image, stamp=stamp, K=self.K, dist=self.dist, frame=self.frame, index=index)

    def _apply_request(self) -> None:
        import cv2
        r = self._request
        if r["fourcc"]:
            self._cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter.fourcc(*r["fourcc"]))
        if r["width"]:
            self._cap.set(cv2.CAP_PROP_FRAME_WIDTH, r["width"])
        if r["height"]:
            self._cap.set(cv2.CAP_PROP_FRAME_HEIGHT, r["height"])
        if r["fps"]:
            self._cap.set(cv2.CAP_PROP_FPS, r["fps"])

    def _read_first(self) -> tuple[np.ndarray, float]:
        # A camera may need a few reads to warm up; a file or stream must decode at once.
        attempts = 1 if self._is_file else 10
        for _ in range(attempts):
            ok, image = self._cap.read()
            if ok and image is not None:
                return self._bgr(image), float(self.env.clock())
        self._cap.release()
        what = "has no decodable frame (corrupt or empty file)" if self._is_file else "opened but delivers no frames"
        raise DeviceError(f"devices.{self.role}: {self.source} {what}")

    def _read_next(self) -> tuple[np.ndarray, float, int]:
        if self._newest is not None and self._newest[2] > self._returned:
            return self._newest
        ok, image = self._cap.read()
        if not ok or image is None:
            if self._is_file:
                raise EndOfStream(f"devices.{self.role}: end of stream after {self._count} frames of {self.source}")
            raise DeviceError(f"devices.{self.role}: {self.source} stopped delivering frames")
        self._newest = (self._bgr(image), float(self.env.clock()), self._count)
        self._count += 1
        return self._newest

    def _grab_loop(self) -> None:
        failures = 0
        while True:
            with self._cond:
                if self._stop:
                    return
            ok, image = self._cap.read()
            if ok and image is not None:
                failures = 0
                item = (self._bgr(image), float(self.env.clock()), self._count)
                with self._cond:
                    self._newest = item
                    self._count += 1
                    self._cond.notify_all()
                continue
            failures += 1
            if self._is_file or failures >= 50:
                with self._cond:
                    self._ended = self._is_file
                    self._failure = None if self._is_file else "the device returned no frame 50 times in a row"
                    self._cond.notify_all()
                return

    def _wait_newest(self, timeout: float) -> tuple[np.ndarray, float, int]:
        with self._cond:
            self._cond.wait_for(lambda: self._stop or self._ended or self._failure is not None or
                                (self._newest is not None and self._newest[2] > self._returned), timeout)
            if self._newest is not None and self._newest[2] > self._returned:
                return self._newest
            if self._ended:
                raise EndOfStream(f"devices.{self.role}: end of stream after {self._count} frames of {self.source}")
            if self._failure is not None:
                raise DeviceError(f"devices.{self.role}: {self.source} stopped delivering frames ({self._failure}); "
                                  f"check the cable and that no other program uses the camera")
            if self._stop:
                raise DeviceError(f"devices.{self.role}: the camera was closed")
            raise DeviceError(f"devices.{self.role}: {self.source} delivered no new frame within {timeout:g} s "
                              f"(unplugged, or stalled?)")

    @staticmethod
    def _bgr(image: np.ndarray) -> np.ndarray:
        import cv2
        if image.ndim == 2:
            return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
        if image.shape[2] == 4:
            return cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
        return image
