"""The AR camera view: the camera picture drawn with Qt, the VTK scene overlay composited over it.

Why not one VTK widget: on software GL (Mesa llvmpipe, the CI and lab machines without a GPU) uploading
a 1280x720 texture and redrawing the whole window on the GUI thread cost more than a frame period, and
frames queued behind each other.  Here

- the run's VisualSink notifies ``offer`` (on the plugin's thread); the newest scene waits in a
  ``LatestSlot``, so stale frames are dropped, never queued;
- a preparer thread turns it into the picture at the viewport's size
  (``surgapp.render.overlay.display_picture``, cv2 without the GIL) and publishes it at once with the
  newest 3D overlay there is;
- an overlay thread renders the 3D overlay (``OverlayRenderer``: EGL offscreen, again only when items or
  their poses changed, at the stamp of the frame the plugin computed them on) and publishes it over the
  newest picture: a live camera's image never waits for a VTK render (a picture the plugin showed itself
  waits for its own overlay, so the two are painted together);
- the GUI thread only paints two images and the text lines with QPainter, when either thread signals.

A live camera's pictures (``Scene.overlay_frame``, see ``surgapp.devices.live``) come faster than the
plugin's overlays: each paint records which frame's overlay it drew (``Painted.overlay_index``).
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from PySide6.QtCore import QPoint, QRect, Qt, Signal
from PySide6.QtGui import QColor, QFont, QImage, QPainter
from PySide6.QtWidgets import QWidget

from surgapp.gui.latest import Closed, LatestSlot
from surgapp.plugin.visuals import Scene, Text
from surgapp.render.ar_view import BACKDROP
from surgapp.render.overlay import OverlayRenderer, Viewport, display_intrinsics, display_picture

log = logging.getLogger(__name__)

PICTURE_PREVIEW_WIDTH = 320  # the camera picture the 3D world view shows on the frustum's far plane
OVERLAY_HISTORY = 4  # rendered overlays kept to pair with pictures that are older than the newest overlay


@dataclass
class Prepared:
    """One frame ready to paint; the arrays stay referenced while Qt images point into them."""

    viewport: Viewport
    picture: QImage | None
    overlay: QImage | None
    texts: tuple[Text, ...]
    index: int | None
    stamp: float | None
    camera: str | None
    frames: Any
    small: np.ndarray | None  # the picture (BGR, view size) the world view's small copy is made from, on demand
    overlay_index: int | None = None  # the camera frame the overlays were computed on (a live camera's
    overlay_stamp: float | None = None  # picture is newer: Scene.overlay_frame); else the picture's own
    intr: Any = None  # the display intrinsics the picture was prepared for (an overlay must match them)
    marks: QImage | None = None  # the Overlay2D marks at the view's size (transparent around them)
    prepared_at: float = field(default_factory=time.monotonic)
    _keep: tuple = ()


@dataclass(frozen=True)
class _Overlay:
    """A rendered 3D overlay: for which display intrinsics, its pixels, and the frame it belongs to."""

    intr: Any
    rgba: np.ndarray | None
    image: QImage | None
    index: int | None
    stamp: float | None


@dataclass(frozen=True)
class Painted:
    """A paint that showed a new camera image: when (monotonic s), which frame, and its age then; which
    frame the overlays over it were computed on (the same one unless the camera is shown live)."""

    at: float
    index: int | None
    stamp: float | None
    latency_s: float | None  # registry clock at the paint minus the image's stamp
    overlay_index: int | None = None
    overlay_age_s: float | None = None  # registry clock at the paint minus the overlay frame's stamp


class ARView(QWidget):
    """The calibrated AR camera view; thread-safe ``offer(scene, frames)``, paints on the GUI thread."""

    prepared = Signal()

    def __init__(self, parent: QWidget | None = None, placeholder: str = "waiting for the camera ...") -> None:
        super().__init__(parent)
        self.setMinimumSize(160, 120)
        self.setAttribute(Qt.WidgetAttribute.WA_OpaquePaintEvent)
        self.placeholder = placeholder
        self.slot: LatestSlot[tuple[Scene, Any]] = LatestSlot()
        self._size = (max(1, self.width()), max(1, self.height()))
        self._current: Prepared | None = None
        self._newest: Prepared | None = None
        self._lock = threading.Lock()
        self._last_painted_image: tuple | None = None
        self._last_painted_overlay: tuple | None = None
        self._last_offer: tuple[Scene, Any] | None = None
        self.painted: collections.deque[Painted] = collections.deque(maxlen=2000)
        self.paint_listeners: list[Any] = []  # fn(Painted) on the GUI thread (benchmarks)
        # paints that showed a new overlay (with a new picture or over the one already there)
        self.overlays_painted: collections.deque[Painted] = collections.deque(maxlen=2000)
        self.prepare_s: collections.deque[float] = collections.deque(maxlen=120)
        self.paint_s: collections.deque[float] = collections.deque(maxlen=120)
        self.errors: list[str] = []
        self.prepared.connect(self.update, Qt.ConnectionType.QueuedConnection)
        self._overlay = OverlayRenderer()
        self.overlay_slot: LatestSlot[tuple] = LatestSlot()
        self._overlay_latest: _Overlay | None = None  # the newest rendered overlay (overlay thread)
        # the last few rendered overlays: a picture gets the newest one not computed on a later frame than itself
        self._overlays: collections.deque[_Overlay] = collections.deque(maxlen=OVERLAY_HISTORY)
        self._thread = threading.Thread(target=self._prepare_loop, name="surgapp-ar-view", daemon=True)
        self._overlay_thread = threading.Thread(target=self._overlay_loop, name="surgapp-ar-overlay", daemon=True)
        self._thread.start()
        self._overlay_thread.start()

    # ------------------------------------------------------------------------------- any thread
    def offer(self, scene: Scene, frames: Any = None) -> None:
        """Show this scene next (replacing one not yet prepared); safe from any thread."""
        self._last_offer = (scene, frames)
        self.slot.put((scene, frames))

    def wait_idle(self, timeout: float = 5.0) -> bool:
        """Wait until the newest offered scene is prepared, its overlay included (tests, screenshots)."""
        return self.slot.wait_idle(timeout) and self.overlay_slot.wait_idle(timeout)

    @property
    def viewport(self) -> Viewport | None:
        """Where the current picture is painted (top-left origin), or None before the first one."""
        cur = self._current or self._newest
        return cur.viewport if cur is not None else None

    @property
    def picture_small(self) -> tuple[np.ndarray, Any] | None:
        """(small BGR picture, its prepared frame) for the world view's frustum, or None."""
        cur = self._newest
        if cur is None or cur.small is None:
            return None
        if cur.small.shape[1] > PICTURE_PREVIEW_WIDTH:  # made when the world view asks (a few Hz), not per frame
            cur.small = _small(cur.small)
        return cur.small, cur

    @property
    def camera_pose_known(self) -> bool:
        cur = self._newest
        return cur is not None and cur.camera is not None

    def shutdown(self) -> None:
        """Stop the preparer and overlay threads (the window closes)."""
        self.slot.close()
        self._thread.join(5.0)
        self.overlay_slot.close()
        self._overlay_thread.join(5.0)

    # --------------------------------------------------------------------------- preparer thread
    def _prepare_loop(self) -> None:
        last_bg: Any = None
        last_vp: Viewport | None = None
        last_marks: tuple = ()
        last_intr: Any = None
        picture: tuple[QImage, np.ndarray] | None = None
        marks: tuple[QImage, np.ndarray] | None = None
        while True:
            try:
                got = self.slot.take(timeout=1.0)
            except Closed:
                return
            if got is None:
                continue
            scene, frames = got
            t0 = time.perf_counter()
            try:
                bg = scene.background
                if bg is None:
                    self._publish(Prepared(Viewport.fit(self._size, self._size), None, None,
                                           _texts(scene), None, None, scene.camera_frame, frames, None))
                    last_bg = None
                    continue
                h, w = bg.image.shape[:2]
                vp = Viewport.fit(self._size, (w, h))
                overlays = _overlay_keys(scene, bg)
                intr = display_intrinsics(bg, vp)
                if bg is not last_bg or vp != last_vp:
                    # the bare picture: the 2D marks are a layer of their own, so a plugin's new marks (a live
                    # camera: at the plugin's rate) do not prepare the same picture again
                    arr = display_picture(bg, Scene(camera_frame=scene.camera_frame), vp)
                    picture = (QImage(arr.data, vp.width, vp.height, arr.strides[0], QImage.Format.Format_BGR888),
                               arr)
                if overlays != last_marks or intr != last_intr:
                    rgba = _marks_layer(overlays, bg, intr, vp) if overlays else None
                    marks = None if rgba is None else (
                        QImage(rgba.data, vp.width, vp.height, rgba.strides[0],
                               QImage.Format.Format_RGBA8888_Premultiplied), rgba)
                last_bg, last_vp, last_marks, last_intr = bg, vp, overlays, intr
                of = scene.overlay_frame if scene.overlay_frame is not None else bg
                self.overlay_slot.put((scene, frames, intr, of))
                if scene.overlay_frame is None:
                    # the items belong to this very picture (the plugin showed it): paint them together;
                    # only a live camera's newer pictures go ahead of their overlay
                    self.overlay_slot.wait_idle(1.0)
                with self._lock:
                    ov = self._overlay_for(intr, getattr(bg, "stamp", None))
                    self._newest = Prepared(vp, picture[0], None if ov is None else ov.image, _texts(scene),
                                            getattr(bg, "index", None), getattr(bg, "stamp", None),
                                            scene.camera_frame or bg.frame, frames, picture[1],
                                            None if ov is None else ov.index, None if ov is None else ov.stamp,
                                            intr, None if marks is None else marks[0],
                                            _keep=(picture[1], None if ov is None else ov.rgba,
                                                   None if marks is None else marks[1]))
                self.prepared.emit()
            except Exception as exc:  # noqa: BLE001 - a drawing fault is logged once per kind, the view goes on
                text = f"{type(exc).__name__}: {exc}"
                if text not in self.errors:
                    self.errors.append(text)
                    log.exception("AR view: preparing a frame failed")
            finally:
                self.prepare_s.append(time.perf_counter() - t0)

    # ---------------------------------------------------------------------------- overlay thread
    def _overlay_loop(self) -> None:
        try:
            while True:
                try:
                    got = self.overlay_slot.take(timeout=1.0)
                except Closed:
                    return
                if got is None:
                    continue
                scene, frames, intr, of = got
                try:
                    before = self._overlay.renders
                    # poses at the stamp the plugin computed them on (a live picture is newer than that)
                    rgba = self._overlay.render(scene, frames, intr, getattr(of, "stamp", None))
                    latest = self._overlay_latest
                    if latest is not None and latest.rgba is rgba and latest.intr == intr:
                        if latest.index != getattr(of, "index", None) and self._overlay.renders == before:
                            # the same pixels belong to a newer frame too (nothing moved): say so
                            self._set_overlay(_Overlay(intr, rgba, latest.image, getattr(of, "index", None),
                                                       getattr(of, "stamp", None)))
                        continue
                    image = None if rgba is None else QImage(rgba.data, rgba.shape[1], rgba.shape[0],
                                                             rgba.strides[0], QImage.Format.Format_RGBA8888_Premultiplied)
                    self._set_overlay(_Overlay(intr, rgba, image, getattr(of, "index", None), getattr(of, "stamp", None)))
                except Exception as exc:  # noqa: BLE001 - a drawing fault is logged once per kind, the view goes on
                    text = f"{type(exc).__name__}: {exc}"
                    if text not in self.errors:
                        self.errors.append(text)
                        log.exception("AR view: rendering the overlay failed")
        finally:
            self._overlay.close()

    def _set_overlay(self, ov: "_Overlay") -> None:
        """The newest overlay, and the newest picture with it (painted at the next paint) unless the overlay
        was computed on a later frame than that picture (the picture of that frame is being prepared)."""
        with self._lock:
            self._overlay_latest = ov
            self._overlays.append(ov)
            cur = self._newest
            if cur is None or cur.picture is None:
                return
            best = self._overlay_for(cur.intr, cur.stamp)
            if best is None or (best.index, best.stamp) == (cur.overlay_index, cur.overlay_stamp):
                return
            self._newest = dataclasses.replace(cur, overlay=best.image, overlay_index=best.index,
                                               overlay_stamp=best.stamp,
                                               _keep=(cur._keep[0], best.rgba, *cur._keep[2:]))
        self.prepared.emit()

    def _overlay_for(self, intr: Any, stamp: float | None) -> "_Overlay | None":
        """The overlay to paint over a picture with these display intrinsics and stamp: the newest one rendered
        for them whose frame is not later than the picture (a live camera's picture can lag the plugin's
        result by a frame while it is prepared: its overlay would run ahead of the image).  None when there
        is none (the picture is painted bare until one comes).  Called with the lock held."""
        for ov in reversed(self._overlays):
            if ov.intr == intr and (ov.stamp is None or stamp is None or ov.stamp <= stamp):
                return ov
        return None

    def _publish(self, prepared: Prepared) -> None:
        with self._lock:
            self._newest = prepared
        self.prepared.emit()

    # --------------------------------------------------------------------------------- GUI thread
    def resizeEvent(self, ev: Any) -> None:
        self._size = (max(1, self.width()), max(1, self.height()))
        if self._last_offer is not None:
            self.slot.put(self._last_offer)  # prepare the last scene again at the new size
        super().resizeEvent(ev)

    def paintEvent(self, ev: Any) -> None:
        t0 = time.perf_counter()
        with self._lock:
            cur = self._current = self._newest or self._current
        painter = QPainter(self)
        try:
            painter.fillRect(self.rect(), QColor.fromRgbF(*BACKDROP))
            if cur is None or cur.picture is None:
                painter.setPen(QColor(140, 153, 166))
                f = QFont(painter.font())
                f.setPixelSize(20)
                painter.setFont(f)
                painter.drawText(self.rect(), Qt.AlignmentFlag.AlignCenter, self.placeholder)
                if cur is not None:
                    _paint_texts(painter, cur.texts, QPoint(0, 0))
                return
            vp = cur.viewport
            target = QRect(vp.x0, vp.y0, vp.width, vp.height)
            painter.drawImage(target, cur.picture)
            if cur.overlay is not None:
                painter.drawImage(target, cur.overlay)
            if cur.marks is not None:
                painter.drawImage(target, cur.marks)
            _paint_texts(painter, cur.texts, QPoint(vp.x0, vp.y0))
        finally:
            painter.end()
        self.paint_s.append(time.perf_counter() - t0)
        if cur is None or cur.index is None:
            return
        new_picture = (cur.index, cur.stamp) != self._last_painted_image
        new_overlay = cur.overlay_index is not None and (cur.overlay_index, cur.overlay_stamp) != self._last_painted_overlay
        if not (new_picture or new_overlay):
            return
        now = cur.frames.now() if cur.frames is not None and cur.stamp is not None else None
        age = None if now is None or cur.overlay_stamp is None else now - cur.overlay_stamp
        p = Painted(time.monotonic(), cur.index, cur.stamp, None if now is None else now - cur.stamp,
                    cur.overlay_index, age)
        if new_overlay:
            self._last_painted_overlay = (cur.overlay_index, cur.overlay_stamp)
            self.overlays_painted.append(p)
        if new_picture:
            self._last_painted_image = (cur.index, cur.stamp)
            self.painted.append(p)
            for fn in list(self.paint_listeners):
                fn(p)

    def rgb(self) -> np.ndarray:
        """The widget's pixels as painted (RGB, row 0 at the top), after the newest scene is prepared."""
        self.wait_idle()
        from PySide6.QtWidgets import QApplication
        QApplication.processEvents()
        img = self.grab().toImage().convertToFormat(QImage.Format.Format_RGB888)
        w, h = img.width(), img.height()
        arr = np.frombuffer(img.constBits(), np.uint8, count=img.bytesPerLine() * h).reshape(h, img.bytesPerLine())
        return arr[:, : 3 * w].reshape(h, w, 3).copy()

    def rate_hz(self, window_s: float = 1.0) -> float:
        """New camera images painted per second over the last ``window_s`` seconds."""
        now = time.monotonic()
        return sum(1 for p in self.painted if now - p.at <= window_s) / window_s


def _texts(scene: Scene) -> tuple[Text, ...]:
    return tuple(it for _, it in sorted(scene.items.items()) if isinstance(it, Text))


def _overlay_keys(scene: Scene, bg: Any) -> tuple:
    from surgapp.plugin.visuals import Overlay2D
    return tuple(it for _, it in sorted(scene.items.items())
                 if isinstance(it, Overlay2D) and it.camera in (bg.frame, scene.camera_frame))


def _marks_layer(marks: tuple, frame: Any, intr: Any, vp: Viewport) -> np.ndarray:
    """The Overlay2D ``marks`` (pixels of the raw, distorted image) drawn at the view's size on a transparent
    layer (premultiplied RGBA): their points mapped through the same undistortion and scaling as the picture
    (``display_picture``), so they land where the image's own pixels do."""
    import cv2
    from surgapp.render.ar_view import draw_overlay
    K_display = np.array([[intr.fx, 0.0, intr.cx], [0.0, intr.fy, intr.cy], [0.0, 0.0, 1.0]])
    K = np.asarray(frame.K, float)
    dist = np.asarray(frame.dist if getattr(frame, "dist", None) is not None else np.zeros(5), float).ravel()

    def to_view(points: Any) -> tuple:
        px = np.asarray(points, float).reshape(-1, 1, 2)
        if not len(px):
            return ()
        out = cv2.undistortPoints(px, K, dist, P=K_display).reshape(-1, 2)
        return tuple(map(tuple, out.tolist()))

    layer = np.zeros((vp.height, vp.width, 4), np.uint8)
    for mark in marks:
        b, g, r = (int(c) for c in mark.color)
        draw_overlay(layer, dataclasses.replace(mark, points=to_view(mark.points),
                                                lines=tuple(to_view(line) for line in mark.lines),
                                                color=(r, g, b, 255)))
    return layer


def _small(img: np.ndarray) -> np.ndarray:
    import cv2
    h, w = img.shape[:2]
    if w <= PICTURE_PREVIEW_WIDTH:
        return img.copy()
    return cv2.resize(img, (PICTURE_PREVIEW_WIDTH, max(1, round(h * PICTURE_PREVIEW_WIDTH / w))),
                      interpolation=cv2.INTER_AREA)


def _paint_texts(painter: QPainter, texts: tuple[Text, ...], origin: QPoint) -> None:
    for t in texts:
        f = QFont("Arial")
        f.setPixelSize(max(6, int(t.size)))
        painter.setFont(f)
        y = origin.y() + t.position[1] + painter.fontMetrics().ascent()
        x = origin.x() + t.position[0]
        painter.setPen(QColor(0, 0, 0, 200))
        painter.drawText(x + 1, y + 1, t.text)
        painter.setPen(QColor.fromRgbF(*(min(1.0, max(0.0, c)) for c in t.color)))
        painter.drawText(x, y, t.text)
