"""The session's rerun recording (rerun-sdk 0.41): the API plugins log through.

``rec`` is the underlying ``rr.RecordingStream`` for anything the helpers do not cover.
Entities are plugin-chosen paths such as ``"glenoid/camera"``; the registry mirror lives under
``"world/..."`` following the frame tree.  Timelines: ``frame`` (sequence) and ``time`` (duration s).

Rerun keeps the current time per thread, so the Recorder holds the run's current ``frame`` and
``time`` itself and applies them before every log call: a device thread logging an image lands on the
same timeline position as the plugin thread that called ``set_frame``.

The file is streamed without rerun's footer (the manifest of every chunk at the end of an .rrd): the file
sink keeps that manifest in memory for the recording's whole life, which grew a live markers-sim run by
~60 MiB per 1,000 frames (rerun-sdk 0.41, ``write_footer`` in its FileSink docs).  Without it memory stays
flat; the viewer and ``rr.chunk.RrdReader(path).stream()`` read the file whole, and ``rerun rrd migrate FILE``
adds the index afterwards for random access.
"""

from __future__ import annotations

import os
import threading
import uuid
from pathlib import Path
from typing import Any, Callable

import numpy as np


#: set while rerun is first imported, unless the user set them: its no-footer warning kept out of every run's
#: output (our choice, above); and its allocator (mimalloc, also pyarrow's) returning freed pages at once rather
#: than after its purge delay, which over a live run kept RSS creeping (bench/soak.py: markers-sim +0.72 -> +0.33
#: MiB per 1,000 frames, the part outside glibc +0.53 -> +0.17; ~0.4 ms more CPU per frame in rerun's threads)
_RERUN_IMPORT_ENV = {"RUST_LOG": "warn,re_log_encoding::rrd::file_sink=error", "MIMALLOC_PURGE_DELAY": "0"}


def _import_rerun() -> Any:
    """rerun, imported with ``_RERUN_IMPORT_ENV``.  rerun reads RUST_LOG and mimalloc its options once, when the
    library loads; what the user set wins, and child processes (the viewer) do not inherit ours."""
    ours = {k: v for k, v in _RERUN_IMPORT_ENV.items() if k not in os.environ}
    os.environ.update(ours)
    try:
        import rerun
    finally:
        for k in ours:
            os.environ.pop(k, None)
    return rerun


rr = _import_rerun()

from surgapp.session.diskspace import SpaceGuard

_LEVELS = {"TRACE", "DEBUG", "INFO", "WARN", "WARNING", "ERROR", "CRITICAL"}


class Recorder:
    """One rerun recording per run, saved to ``recording.rrd`` as it is logged (a crash leaves a readable file)."""

    def __init__(self, path: Path | None, application_id: str = "surgapp", recording_id: str | None = None,
                 *, overwrite: bool = False) -> None:
        """Open a recording saved to ``path`` (.rrd), or an in-memory one that is discarded when None.

        An existing file is refused (FileExistsRefused) unless ``overwrite``.
        """
        self.path = Path(path) if path is not None else None
        if self.path is not None and self.path.exists() and not overwrite:
            from surgapp.results.fileio import FileExistsRefused
            raise FileExistsRefused(f"{self.path} already exists; a recording is never replaced silently "
                                    f"(pass overwrite=True or choose another path)")
        self.recording_id = recording_id or str(uuid.uuid4())
        self.rec = rr.RecordingStream(application_id, recording_id=self.recording_id,
                                      default_enabled=self.path is not None)
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            # before any log call, so everything logged reaches the file; no footer: memory stays flat (above)
            self.rec.save(self.path, write_footer=False)
        self._lock = threading.RLock()
        self._frame: int | None = None
        self._time: float | None = None
        self._pinholes: dict[str, tuple] = {}
        self._mirrors: list[_Mirror] = []
        self._closed = False
        # rerun's file writer dies silently on a full disk: stop the run before that (DiskFullError)
        self._space = SpaceGuard(self.path) if self.path is not None else None

    @property
    def enabled(self) -> bool:
        """False for a discarded (path None) or closed recording: helpers then skip their conversions."""
        return self.path is not None and not self._closed

    # ---- time -------------------------------------------------------------------------------
    def set_frame(self, index: int) -> None:
        """Set the ``frame`` timeline (a sequence number) for everything logged from now on, on any thread."""
        with self._lock:
            self._frame = int(index)
            self.rec.set_time("frame", sequence=self._frame)

    def set_time(self, seconds: float) -> None:
        """Set the ``time`` timeline (seconds on the session clock) for everything logged from now on."""
        seconds = float(seconds)
        if not np.isfinite(seconds):
            raise ValueError(f"recording time must be finite, got {seconds}")
        with self._lock:
            self._time = seconds
            self.rec.set_time("time", duration=seconds)

    @property
    def frame(self) -> int | None:
        return self._frame

    @property
    def time(self) -> float | None:
        return self._time

    def _apply_time(self, *, frame: int | None = None, time: float | None = None) -> None:
        frame = self._frame if frame is None else frame
        time = self._time if time is None else time
        if frame is not None:
            self.rec.set_time("frame", sequence=frame)
        if time is not None:
            self.rec.set_time("time", duration=time)

    def _log(self, entity: str, archetype: Any, *, static: bool = False, nbytes: int = 512) -> None:
        with self._lock:
            if self._closed:
                return
            if self._space is not None:
                self._space.account(nbytes)
            if not static:
                self._apply_time()
            self.rec.log(entity, archetype, static=static)

    # ---- images and 2D ----------------------------------------------------------------------
    def log_image(self, entity: str, image_bgr: np.ndarray, *, K: np.ndarray | None = None,
                  compress: bool = True, jpeg_quality: int = 90) -> None:
        """Camera image (BGR uint8); with K also a Pinhole (RDF) at ``entity``.

        Compressed as JPEG by OpenCV (which takes BGR natively); overlays go to children of ``entity``.
        """
        img = np.asarray(image_bgr)
        if img.dtype != np.uint8 or img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] not in (1, 3)):
            raise ValueError(f"log_image({entity!r}): expected a BGR uint8 image (H, W, 3) or gray (H, W), "
                             f"got dtype {img.dtype} shape {img.shape}")
        if not self.enabled:
            return
        h, w = img.shape[:2]
        if K is not None:
            self._log_pinhole(entity, np.asarray(K, dtype=float), w, h)
        if compress:
            import cv2
            ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
            if not ok:
                raise ValueError(f"log_image({entity!r}): JPEG encoding failed")
            arch: Any = rr.EncodedImage(contents=buf.tobytes(), media_type="image/jpeg")
            nbytes = buf.size
        elif img.ndim == 2 or img.shape[2] == 1:
            arch, nbytes = rr.Image(img.reshape(h, w), color_model="L"), img.nbytes
        else:
            arch, nbytes = rr.Image(img, color_model="BGR"), img.nbytes
        self._log(entity, arch, nbytes=nbytes)

    def _log_pinhole(self, entity: str, K: np.ndarray, w: int, h: int) -> None:
        if K.shape != (3, 3) or not np.all(np.isfinite(K)):
            raise ValueError(f"log_image({entity!r}): K must be a finite 3x3 matrix, got shape {K.shape}")
        key = (tuple(K.ravel()), w, h)
        with self._lock:
            if self._pinholes.get(entity) == key:
                return  # unchanged intrinsics: the latest Pinhole still applies at every later time
            self._pinholes[entity] = key
            self._log(entity, rr.Pinhole(image_from_camera=K, width=w, height=h,
                                         camera_xyz=rr.ViewCoordinates.RDF))

    def log_points2d(self, entity: str, points: np.ndarray, *, colors: Any = None, radii: float | None = None,
                     labels: Any = None) -> None:
        """Pixel positions (N, 2) drawn over the camera image of the parent entity."""
        pts = _array(points, 2, entity)
        if self.enabled:
            self._log(entity, rr.Points2D(pts, colors=colors, radii=radii, labels=labels))

    def log_lines2d(self, entity: str, strips: list[np.ndarray], *, colors: Any = None) -> None:
        """Pixel polylines, each (N, 2)."""
        arr = [_array(s, 2, entity) for s in strips]
        if self.enabled:
            self._log(entity, rr.LineStrips2D(arr, colors=colors))

    # ---- 3D -----------------------------------------------------------------------------------
    def log_points3d(self, entity: str, points: np.ndarray, *, colors: Any = None, radii: float | None = None) -> None:
        """Points (N, 3) in metres in the entity's space."""
        pts = _array(points, 3, entity)
        if self.enabled:
            self._log(entity, rr.Points3D(pts, colors=colors, radii=radii))

    def log_lines3d(self, entity: str, strips: list[np.ndarray], *, colors: Any = None) -> None:
        """3D polylines, each (N, 3), metres."""
        arr = [_array(s, 3, entity) for s in strips]
        if self.enabled:
            self._log(entity, rr.LineStrips3D(arr, colors=colors))

    def log_transform(self, entity: str, T: np.ndarray, *, static: bool = False) -> None:
        """A 4x4 pose of ``entity`` relative to its parent entity (metres)."""
        arch = _transform(T, entity)
        if self.enabled:
            self._log(entity, arch, static=static)

    # ---- series and events --------------------------------------------------------------------
    def log_scalar(self, entity: str, value: float) -> None:
        """One sample of a time series (shown in a TimeSeriesView)."""
        if self.enabled:
            self._log(entity, rr.Scalars(float(value)))

    def log_series(self, entity: str, timeline: str, times: Any, **columns: Any) -> None:
        """Many samples at once: each keyword is a column of scalars logged at ``entity/<name>`` against the
        ``times`` of ``timeline`` (one rerun ``send_columns`` per column, not one log call per sample).

        ``timeline`` "frame" takes integer sequence numbers, "time" seconds; another name is a sequence when
        ``times`` are integers and a duration (seconds) otherwise.  Every column has ``len(times)`` values;
        NaN marks a missing sample.
        """
        t = np.asarray(times)
        if t.ndim != 1:
            raise ValueError(f"log_series({entity!r}): times must be one-dimensional, got shape {t.shape}")
        if not columns:
            raise ValueError(f"log_series({entity!r}): give at least one column, e.g. error_px=values")
        values = {name: np.asarray(v, dtype=float) for name, v in columns.items()}
        for name, v in values.items():
            if v.shape != t.shape:
                raise ValueError(f"log_series({entity!r}): column {name!r} has shape {v.shape}, "
                                 f"times have {t.shape}")
        index = _time_column(timeline, t, entity)
        if not self.enabled:
            return
        with self._lock:
            if self._closed:
                return
            for name, v in values.items():
                self.rec.send_columns(f"{entity}/{rr.escape_entity_path_part(name)}", indexes=[index],
                                      columns=rr.Scalars.columns(scalars=v))

    def log_text(self, entity: str, text: str, level: str = "INFO") -> None:
        """A text event (TextLog) such as "pose rejected: reprojection 4.1 px"."""
        level = level.upper()
        if level not in _LEVELS:
            raise ValueError(f"log_text: level {level!r} is not one of {', '.join(sorted(_LEVELS))}")
        if self.enabled:
            self._log(entity, rr.TextLog(str(text), level="WARN" if level == "WARNING" else level))

    # ---- the frame registry ---------------------------------------------------------------------
    def mirror(self, frames: Any, root: str = "world", *, axis_length: float = 0.05) -> Callable[[], None]:
        """Subscribe to a FrameRegistry and log every edge change as Transform3D under ``root``.

        Entity paths follow the frame tree (``world/base/ee/camera``); static edges are logged static.
        Dynamic edges are logged at their stamp on the ``time`` timeline.  Returns an unsubscribe function.
        """
        m = _Mirror(self, frames, root, axis_length)
        with self._lock:
            self._mirrors.append(m)
        m.start()
        return m.stop

    def mirror_visuals(self, sink: Any, root: str = "world") -> Callable[[], None]:
        """Record what a plugin draws through a VisualSink: 3D points, polylines and meshes under the entity of
        the registry frame they are attached to (``<frame entity>/visuals/<key>``); changed items only.

        Screen-space text, 2D overlays and cones (rerun has no cone) are not mirrored; plugins log 2D marks on
        their camera entity.
        """
        mirror = _VisualMirror(self, root)
        unsubscribe = sink.subscribe(mirror.on_scene)
        mirror.on_scene(sink.snapshot())
        return unsubscribe

    def frame_entity(self, frame: str, root: str | None = None) -> str:
        """The mirror's entity path of a registry frame (log a camera image under it to see it in 3D)."""
        for m in self._mirrors:
            if root is None or m.root == root:
                return m.entity(frame)
        raise ValueError(f"frame_entity({frame!r}): no frame registry is mirrored"
                         + (f" under {root!r}" if root else ""))

    # ---- layout and lifetime --------------------------------------------------------------------
    def send_blueprint(self, blueprint: Any) -> None:
        """Ship a default layout (a ``rerun.blueprint.Blueprint``) with the recording; None does nothing."""
        if blueprint is not None and self.enabled:
            with self._lock:
                self.rec.send_blueprint(blueprint)

    def flush(self) -> None:
        """Push everything logged so far to the file."""
        with self._lock:
            if not self._closed:
                self.rec.flush()

    def close(self) -> None:
        """Stop mirroring, flush and finish the file (idempotent)."""
        with self._lock:
            if self._closed:
                return
            for m in self._mirrors:
                m.stop()
            self._mirrors.clear()
            try:
                self.rec.flush()
            finally:
                self.rec.disconnect()
                self._closed = True

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


class _Mirror:
    """Keeps rerun entity paths in step with a FrameRegistry's tree, re-logging a subtree when it gets a parent."""

    def __init__(self, recorder: Recorder, frames: Any, root: str, axis_length: float) -> None:
        self.recorder = recorder
        self.frames = frames
        self.root = root.strip("/") or "world"
        self.axis_length = float(axis_length)
        self.parent: dict[str, str] = {}
        self.latest: dict[str, tuple[np.ndarray, bool, float | None]] = {}  # child -> (T_parent_child, static, stamp)
        self.logged_at: dict[str, str] = {}  # frame -> entity it was last logged at
        self._paths: dict[str, str] = {}  # frame -> entity path, dropped whenever the tree changes
        self._unsubscribe: Callable[[], None] | None = None

    def start(self) -> None:
        try:
            self._unsubscribe = self.frames.subscribe(self._on_change, on_remove=self._on_remove)
        except TypeError:  # a registry without removal notifications
            self._unsubscribe = self.frames.subscribe(self._on_change)
        for e in self.frames.edges():
            try:
                T = self.frames.lookup(e.parent, e.child)
            except Exception:  # an edge with no sample yet
                continue
            self._on_change(e, T)

    def stop(self) -> None:
        if self._unsubscribe is not None:
            self._unsubscribe()
            self._unsubscribe = None

    def entity(self, frame: str) -> str:
        path = self._paths.get(frame)
        if path is None:
            path = self._paths[frame] = self._entity(frame)
        return path

    def _entity(self, frame: str) -> str:
        chain = [frame]
        while chain[-1] in self.parent and len(chain) <= len(self.parent) + 1:
            chain.append(self.parent[chain[-1]])
        chain.reverse()
        if chain and chain[0] == self.root:
            chain = chain[1:]
        return "/".join([self.root] + [rr.escape_entity_path_part(f) for f in chain])

    def _on_change(self, edge: Any, T: np.ndarray) -> None:
        rec = self.recorder
        with rec._lock:
            if rec._closed:
                return
            child, parent = edge.child, edge.parent
            reparented = self.parent.get(child) != parent
            prev = self.latest.get(child)
            if not reparented and prev is not None and prev[1] == bool(edge.static) and np.array_equal(prev[0], T):
                return  # unchanged (a sim world republishes every body each step): rerun's latest-at shows it
            if reparented:
                self._paths.clear()
            self.parent[child] = parent
            self.latest[child] = (np.array(T, dtype=float), bool(edge.static), edge.stamp)
            if reparented:
                self._relog_subtree(child)
            else:
                self._log_edge(child)

    def _on_remove(self, edge: Any) -> None:
        """An edge was removed: clear the child's entity from now on; its subtree moves up with it."""
        rec = self.recorder
        with rec._lock:
            if rec._closed or self.parent.get(edge.child) != edge.parent:
                return
            latest = self.latest.get(edge.child)
            self._clear(self.entity(edge.child), static=bool(latest and latest[1]))
            del self.parent[edge.child]
            self._paths.clear()
            self.latest.pop(edge.child, None)
            self.logged_at.pop(edge.child, None)
            for c in [c for c, p in self.parent.items() if p == edge.child]:
                self._relog_subtree(c)

    def _relog_subtree(self, top: str) -> None:
        todo = [top]
        while todo:
            f = todo.pop()
            old = self.logged_at.get(f)
            if old is not None and old != self.entity(f):
                self._clear(old, static=bool(f in self.latest and self.latest[f][1]))
            if f in self.latest:
                self._log_edge(f)
            todo.extend(c for c, p in self.parent.items() if p == f)

    def _clear(self, path: str, *, static: bool) -> None:
        """Hide an entity the tree no longer uses: from now on, or for good when its data was static
        (a timed Clear cannot hide static data in rerun)."""
        if static:
            self.recorder.rec.log(path, rr.Clear(recursive=False), static=True)
        else:
            self.recorder._apply_time()
            self.recorder.rec.log(path, rr.Clear(recursive=False))

    def _log_edge(self, child: str) -> None:
        rec = self.recorder
        T, static, stamp = self.latest[child]
        path = self.entity(child)
        arch = rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3])  # the registry validated T
        if self.logged_at.get(child) != path:
            rec.rec.log(path, rr.TransformAxes3D(self.axis_length), static=True)
            self.logged_at[child] = path
        if static:
            rec.rec.log(path, arch, static=True)
            return
        rec._apply_time(time=stamp)
        rec.rec.log(path, arch)
        if stamp is not None and rec._time is not None and stamp != rec._time:
            rec.rec.set_time("time", duration=rec._time)  # leave this thread's time as the plugin set it


class _VisualMirror:
    """Logs VisualSink items that changed since the last scene (by identity: items are frozen values)."""

    def __init__(self, recorder: Recorder, root: str) -> None:
        self.recorder, self.root = recorder, root
        self.logged: dict[str, tuple[Any, str]] = {}  # key -> (item, entity)

    def entity(self, item: Any) -> str:
        try:
            base = self.recorder.frame_entity(item.frame, self.root)
        except ValueError:
            base = f"{self.root}/{rr.escape_entity_path_part(item.frame)}"
        return f"{base}/visuals/{rr.escape_entity_path_part(item.key)}"

    def on_scene(self, scene: Any) -> None:
        rec = self.recorder
        if not rec.enabled:
            return
        items = {k: v for k, v in scene.items.items() if hasattr(v, "frame")}
        with rec._lock:
            for key in [k for k in self.logged if k not in items]:
                rec._apply_time()
                rec.rec.log(self.logged.pop(key)[1], rr.Clear(recursive=True))
            for key, item in items.items():
                prev = self.logged.get(key)
                if prev is not None and prev[0] is item:
                    continue
                path = self.entity(item)
                if prev is not None and prev[1] != path:
                    rec._apply_time()
                    rec.rec.log(prev[1], rr.Clear(recursive=True))
                archetypes = _visual_archetypes(item)
                if archetypes:
                    rec._apply_time()
                    for arch in archetypes:
                        rec.rec.log(path, arch)
                self.logged[key] = (item, path)


def _visual_archetypes(item: Any) -> list:
    """rerun archetypes drawing one surgapp.plugin.visuals item (metres, in its frame), or [] for what has no 3D form."""
    from surgapp.plugin.visuals import Mesh, Points, Polyline
    if isinstance(item, Points):
        return [rr.Points3D(np.asarray(item.points, np.float32).reshape(-1, 3), colors=[item.color],
                            radii=item.radius)]
    if isinstance(item, Polyline):
        return [rr.LineStrips3D([np.asarray(item.points, np.float32).reshape(-1, 3)], colors=[item.color])]
    if not isinstance(item, Mesh):
        return []
    offset = np.eye(4) if item.T_frame_mesh is None else np.asarray(item.T_frame_mesh, dtype=float)
    out: list = [rr.Transform3D(translation=offset[:3, 3], mat3x3=offset[:3, :3])]
    size = tuple(float(v) for v in item.size)
    colour = [(*item.color, item.opacity)]
    if item.path is not None:
        if Path(item.path).suffix.lower() not in (".obj", ".stl", ".glb", ".gltf"):
            return []  # rerun loads only these mesh formats
        out.append(rr.Asset3D(path=item.path))
    elif item.primitive == "sphere":
        out.append(rr.Ellipsoids3D(half_sizes=[[size[0]] * 3], colors=colour, fill_mode="solid"))
    elif item.primitive == "box":
        half = [v / 2 for v in ((size + size[-1:] * 3)[:3] if len(size) < 3 else size[:3])]
        out.append(rr.Boxes3D(half_sizes=[half], colors=colour, fill_mode="solid"))
    elif item.primitive == "cylinder":  # along +z, centred, as surgapp.render draws it
        radius, height = size[0], (size[1] if len(size) > 1 else 4 * size[0])
        out.append(rr.Cylinders3D(lengths=[height], radii=[radius], colors=colour, fill_mode="solid"))
    elif item.primitive == "axes":
        out.append(rr.TransformAxes3D(size[0]))
    elif item.primitive == "plane":
        w, h = (size[0], size[0]) if len(size) == 1 else size[:2]
        out.append(rr.Boxes3D(half_sizes=[[w / 2, h / 2, 0.0]], colors=colour, fill_mode="solid"))
    else:
        return []  # cones (rerun has no cone primitive) and unknown primitives are left to the AR view
    return out


def _time_column(timeline: str, t: np.ndarray, entity: str) -> rr.TimeColumn:
    integral = t.dtype.kind in "iu" or (t.dtype.kind == "f" and t.size and np.all(np.mod(t, 1) == 0))
    if timeline == "frame" or (timeline != "time" and t.dtype.kind in "iu"):
        if not integral:
            raise ValueError(f"log_series({entity!r}): timeline {timeline!r} is a sequence; times must be "
                             f"integers")
        return rr.TimeColumn(timeline, sequence=t.astype(np.int64))
    if t.dtype.kind not in "iuf" or not np.all(np.isfinite(t)):
        raise ValueError(f"log_series({entity!r}): times on {timeline!r} must be finite seconds")
    return rr.TimeColumn(timeline, duration=t.astype(float))


def _array(points: Any, dim: int, entity: str) -> np.ndarray:
    arr = np.asarray(points, dtype=np.float32)
    if arr.size == 0:
        return arr.reshape(0, dim)
    if arr.ndim != 2 or arr.shape[1] != dim:
        raise ValueError(f"{entity!r}: expected an (N, {dim}) array, got shape {arr.shape}")
    return arr


def _transform(T: Any, entity: str) -> rr.Transform3D:
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"{entity!r}: expected a finite 4x4 transform, got shape {T.shape}")
    return rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3])

