"""Plugin visuals as plain data: what a plugin wants drawn, with no Qt and no VTK.

The GUI and the offscreen renderer (``surgapp.render``) draw the same ``Scene`` with the same code.
Positions are metres in the named registry frame; 2D overlays are pixels on a camera's image.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable, Iterable, Mapping

if TYPE_CHECKING:
    import numpy as np


@dataclass(frozen=True)
class Mesh:
    """A mesh attached to a registry frame: a file (OBJ/STL/PLY) or a primitive."""

    key: str
    frame: str
    path: str | None = None
    primitive: str | None = None  # "sphere" | "cylinder" | "box" | "cone" | "plane" | "axes"
    size: tuple[float, ...] = (0.01,)  # radius / (radius, height) / (x, y, z), metres
    T_frame_mesh: tuple[tuple[float, ...], ...] | None = None  # 4x4 offset, identity when None
    color: tuple[float, float, float] = (0.8, 0.8, 0.8)
    opacity: float = 1.0
    texture: str | None = None


@dataclass(frozen=True)
class Polyline:
    """A 3D polyline (N x 3 points, metres) in a registry frame."""

    key: str
    frame: str
    points: tuple[tuple[float, float, float], ...]
    color: tuple[float, float, float] = (0.0, 1.0, 0.0)
    width: float = 2.0


@dataclass(frozen=True)
class Points:
    """3D points (metres) in a registry frame."""

    key: str
    frame: str
    points: tuple[tuple[float, float, float], ...]
    color: tuple[float, float, float] = (1.0, 0.0, 0.0)
    radius: float = 0.002


@dataclass(frozen=True)
class Text:
    """A screen-space text line (top-left origin, pixels) on the AR view."""

    key: str
    text: str
    position: tuple[int, int] = (10, 10)
    color: tuple[float, float, float] = (1.0, 1.0, 1.0)
    size: int = 18


@dataclass(frozen=True)
class Overlay2D:
    """2D marks drawn on a camera's image: points, polylines (pixels), optional label."""

    key: str
    camera: str
    points: tuple[tuple[float, float], ...] = ()
    lines: tuple[tuple[tuple[float, float], ...], ...] = ()
    color: tuple[int, int, int] = (0, 255, 0)  # BGR
    label: str = ""


@dataclass(frozen=True)
class Status:
    """Typed state a plugin shows in its panel (and the GUI's status area): named numbers, words and flags.

    Panels read ``fields`` by name instead of parsing a Text item; ``level`` says how the state should look.
    Renderers draw nothing for it (it has no frame), the recording does not mirror it.
    """

    key: str
    title: str = ""
    fields: Mapping[str, float | int | str | bool] = field(default_factory=dict)
    level: str = "ok"  # "ok" | "warn" | "error"

    def __post_init__(self) -> None:
        if self.level not in STATUS_LEVELS:
            raise ValueError(f"Status {self.key!r}: level {self.level!r} is not one of {', '.join(STATUS_LEVELS)}")
        for name, value in self.fields.items():
            if not isinstance(name, str) or not isinstance(value, (int, float, str, bool)):
                raise ValueError(f"Status {self.key!r}: field {name!r} = {value!r}; fields map names to "
                                 f"numbers, strings or true/false")
        object.__setattr__(self, "fields", dict(self.fields))  # a copy: the caller's dict may change

    def __hash__(self) -> int:  # a dict field is not hashable itself
        return hash((self.key, self.title, tuple(self.fields.items()), self.level))


STATUS_LEVELS = ("ok", "warn", "error")

Item = Mesh | Polyline | Points | Text | Overlay2D | Status


@dataclass
class Scene:
    """A snapshot of everything to draw, keyed by ``item.key``."""

    items: dict[str, Item] = field(default_factory=dict)
    camera_frame: str | None = None  # the frame whose image and intrinsics drive the AR view
    background: Any = None  # the newest surgapp.devices.CameraFrame shown behind the AR view
    # the CameraFrame the plugin computed the items on, when a live camera's newer image is the background
    # (VisualSink.show_live); None: the items belong to the background itself
    overlay_frame: Any = None


class VisualSink:
    """Where a plugin publishes its visuals; the GUI subscribes, the offscreen renderer reads snapshots."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._scene = Scene()
        self._subscribers: list[Callable[[Scene], None]] = []
        self._live: set[str] = set()  # cameras whose images come through show_live

    def put(self, *items: Item) -> None:
        """Add or replace items by key."""
        with self._lock:
            for item in items:
                self._scene.items[item.key] = item
        self._notify()

    def remove(self, key: str) -> None:
        with self._lock:
            self._scene.items.pop(key, None)
        self._notify()

    def replace(self, prefix: str, items: Iterable[Item], *, frame: Any = None) -> None:
        """Make ``items`` the whole content under ``prefix``: put them, and remove every other item whose key
        starts with ``prefix`` (what a plugin no longer sees goes away).  ``frame``: the CameraFrame they
        were computed on, shown with them as ``show_frame`` does (no view ever sees the items with another
        frame's picture or stamp).  One change notification."""
        items = list(items)
        outside = [it.key for it in items if not it.key.startswith(prefix)]
        if outside:
            raise ValueError(f"VisualSink.replace({prefix!r}): item key {outside[0]!r} is not under the prefix")
        keep = {it.key for it in items}
        with self._lock:
            for key in [k for k in self._scene.items if k.startswith(prefix) and k not in keep]:
                del self._scene.items[key]
            for item in items:
                self._scene.items[item.key] = item
            if frame is not None:
                self._set_frame(frame)
        self._notify()

    def set_camera(self, frame: str) -> None:
        with self._lock:
            self._scene.camera_frame = frame
        self._notify()

    def show_frame(self, frame: Any) -> None:
        """Set the camera image (a CameraFrame) the AR view draws behind the scene: the plugin's items are
        what it computed on this frame.  While a camera is shown live (``show_live``) its newer image stays
        the background and this frame is recorded as the one the items belong to (``overlay_frame``)."""
        with self._lock:
            self._set_frame(frame)
        self._notify()

    def _set_frame(self, frame: Any) -> None:
        bg = self._scene.background
        if bg is not None and bg.frame in self._live:
            # a live camera's newer image stays the picture and its camera the view's; the items were computed
            # on ``frame``, of that camera or of another (a tool tracked in one camera over a scope's live video)
            self._scene.overlay_frame = frame
        else:
            self._scene.background = frame
            self._scene.camera_frame = frame.frame

    def show_live(self, frame: Any) -> None:
        """A live camera's newest image (called at the camera's rate by its reader, not by the plugin):
        the background from now on, with the items of the last frame the plugin showed over it."""
        with self._lock:
            self._live.add(frame.frame)
            self._scene.background = frame
            self._scene.camera_frame = frame.frame
        self._notify()

    def end_live(self, camera: str) -> None:
        """The camera ``camera`` is no longer shown live (its reader stopped): the next frame a plugin shows
        becomes the picture again, as before ``show_live``."""
        with self._lock:
            self._live.discard(camera)

    def snapshot(self) -> Scene:
        with self._lock:
            return Scene(dict(self._scene.items), self._scene.camera_frame, self._scene.background,
                         self._scene.overlay_frame)

    def subscribe(self, fn: Callable[[Scene], None]) -> Callable[[], None]:
        """Call ``fn(scene)`` on every change; returns an unsubscribe function."""
        self._subscribers.append(fn)
        return lambda: self._subscribers.remove(fn)

    def _notify(self) -> None:
        snap = self.snapshot()
        for fn in list(self._subscribers):
            fn(snap)


def as_points(arr: "np.ndarray") -> tuple:
    """An (N, k) array as the nested tuples the frozen items hold."""
    import numpy as np  # here, so a plugin module importing visuals stays light
    return tuple(tuple(float(v) for v in row) for row in np.asarray(arr, dtype=float))
