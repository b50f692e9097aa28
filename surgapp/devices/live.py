"""A live camera read at its own rate: every frame to a view, the newest to a slower consumer.

A live camera (``Camera.live``: a webcam, a stream, a playback in real time) makes frames whether or not
anyone grabs.  When the only reader is a plugin that needs longer than a frame period, the view it feeds
shows only the frames the plugin got to.  ``CameraReader`` grabs on its own thread instead: each frame is
passed to ``on_frame`` at once (the GUI's ``VisualSink.show_live``: the picture reaches the view at the
camera's rate, behind the overlays the plugin computed on an earlier frame), and ``grab`` hands the
consumer the newest frame it has not had yet, as a live camera driver with a one-frame buffer does.
The consumer's thread then runs at a lower priority (``CONSUMER_NICE``, Linux threads have their own):
a plugin slower than the camera takes the CPU the reader and the view leave, not theirs.
"""

from __future__ import annotations

import logging
import os
import threading
from typing import Callable

from surgapp.devices.base import Camera, CameraFrame
from surgapp.errors import DeviceError

log = logging.getLogger(__name__)

CONSUMER_NICE = 5  # added to the consumer thread's nice value once the reader runs (CFS: ~1/3 of the weight)
_yielded = threading.local()  # a consumer thread lowers its priority once, however many readers it starts


class CameraReader:
    """Grabs ``camera`` continuously on a thread; ``grab`` returns the newest frame not yet returned.

    ``on_frame(frame)`` runs on the reader's thread for every frame (its errors are logged once, the
    reading goes on).  The error that stopped the camera (EndOfStream, DeviceError) is raised by ``grab``
    once every frame before it was handed out.  ``delivered`` counts the camera's frames, ``skipped`` the
    ones the consumer never took.
    """

    def __init__(self, camera: Camera, on_frame: Callable[[CameraFrame], None] | None = None) -> None:
        self.camera = camera
        self.on_frame = on_frame
        self.delivered = 0
        self.skipped = 0
        self._cv = threading.Condition()
        self._newest: CameraFrame | None = None
        self._last: CameraFrame | None = None  # the newest frame delivered, handed out or not (``latest``)
        self._error: BaseException | None = None
        self._stop = False
        self._callback_errors: set[str] = set()
        self._thread = threading.Thread(target=self._loop, name=f"surgapp-camera-{camera.role}", daemon=True)

    def start(self, *, yield_cpu: bool = True) -> "CameraReader":
        """Start reading; with ``yield_cpu`` the calling (consumer's) thread lowers its priority after
        the reader's thread started at the caller's old one (a thread inherits its creator's nice value)."""
        self._thread.start()
        if yield_cpu and not getattr(_yielded, "done", False):
            _yielded.done = True
            _lower_priority(CONSUMER_NICE)
        return self

    def grab(self, timeout: float = 5.0) -> CameraFrame:
        """The newest frame not yet returned (waits up to ``timeout`` s for one); the camera's own error
        after its last frame; DeviceError when none came in time."""
        with self._cv:
            if not self._cv.wait_for(lambda: self._newest is not None or self._error is not None or self._stop,
                                     timeout):
                raise DeviceError(f"devices.{self.camera.role}: no frame within {timeout:.1f} s")
            if self._newest is not None:
                frame, self._newest = self._newest, None
                return frame
            if self._error is not None:
                raise self._error
            raise DeviceError(f"devices.{self.camera.role}: the camera reader was closed")

    def latest(self) -> CameraFrame | None:
        """The newest frame the camera delivered (handed out by ``grab`` or not), at once: None before the
        first.  After the camera stopped it stays its last frame (``error`` says why it stopped)."""
        with self._cv:
            return self._last

    @property
    def error(self) -> BaseException | None:
        """What stopped the camera (EndOfStream at the end of a recording), None while it delivers."""
        with self._cv:
            return self._error

    def close(self, timeout: float = 2.0) -> None:
        """Stop reading (the thread ends after the grab in progress)."""
        with self._cv:
            self._stop = True
            self._cv.notify_all()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout)

    def _loop(self) -> None:
        while True:
            with self._cv:
                if self._stop:
                    return
            try:
                frame = self.camera.grab()
            except BaseException as exc:  # noqa: BLE001 - EndOfStream, DeviceError, a closed device: the consumer's
                with self._cv:
                    self._error = exc
                    self._cv.notify_all()
                return
            self.delivered += 1
            if self.on_frame is not None:
                self._notify(frame)
            with self._cv:
                if self._newest is not None:
                    self.skipped += 1
                self._newest = self._last = frame
                self._cv.notify_all()

    def _notify(self, frame: CameraFrame) -> None:
        try:
            self.on_frame(frame)
        except Exception as exc:  # noqa: BLE001 - a view's fault must not stop the camera
            key = f"{type(exc).__name__}: {exc}"
            if key not in self._callback_errors:
                self._callback_errors.add(key)
                log.exception("camera %s: showing a live frame failed", self.camera.role)


def _lower_priority(by: int) -> None:
    """Raise the calling thread's nice value by ``by``; nothing where threads have no nice value of their own."""
    try:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + by))
    except (AttributeError, OSError) as exc:  # not Linux, or refused: the consumer keeps its priority
        log.debug("consumer thread priority unchanged: %s", exc)
