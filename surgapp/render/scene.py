"""VTK actors from a ``surgapp.plugin.visuals.Scene`` placed by the frame registry (no Qt).

One ``SceneLayer`` per renderer keeps an actor per scene item, rebuilt only when the item's data
changes; every update re-places the actors from fresh registry lookups.  The GUI's AR and 3D views
and the offscreen renderer all use this module, so they draw the same thing.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Iterable

import numpy as np
import vtkmodules.vtkRenderingFreeType  # noqa: F401  (text rendering backend)
import vtkmodules.vtkRenderingOpenGL2  # noqa: F401  (OpenGL backend factory overrides)
from vtkmodules.util.numpy_support import numpy_to_vtk
from vtkmodules.vtkCommonCore import vtkPoints
from vtkmodules.vtkCommonDataModel import vtkCellArray, vtkPolyData
from vtkmodules.vtkCommonMath import vtkMatrix4x4
from vtkmodules.vtkFiltersSources import (vtkConeSource, vtkCubeSource, vtkCylinderSource, vtkPlaneSource,
                                          vtkSphereSource)
from vtkmodules.vtkRenderingCore import (vtkActor, vtkBillboardTextActor3D, vtkGlyph3DMapper, vtkPolyDataMapper,
                                         vtkTextActor)

from surgapp.plugin.visuals import Mesh, Points, Polyline, Scene, Text

log = logging.getLogger(__name__)

PRIMITIVES = ("sphere", "cylinder", "box", "cone", "plane", "axes")


def vtk_matrix(T: np.ndarray) -> vtkMatrix4x4:
    m = vtkMatrix4x4()
    m.DeepCopy(np.asarray(T, dtype=float).ravel().tolist())
    return m


class PoseCache:
    """Registry lookups ``T_root_frame`` for one update, at the image stamp when the history has it."""

    def __init__(self, frames: Any, root: str, stamp: float | None = None) -> None:
        self.frames, self.root, self.stamp = frames, root, stamp
        self._cache: dict[str, np.ndarray | None] = {}

    def get(self, frame: str) -> np.ndarray | None:
        """``T_root_frame`` or None when the registry cannot connect the two frames."""
        if frame not in self._cache:
            self._cache[frame] = self._lookup(frame)
        return self._cache[frame]

    def _lookup(self, frame: str) -> np.ndarray | None:
        if frame == self.root:
            return np.eye(4)
        if self.frames is None:
            return None
        for stamp in ((self.stamp, None) if self.stamp is not None else (None,)):
            try:
                return np.asarray(self.frames.lookup(self.root, frame, stamp=stamp), dtype=float)
            except Exception:  # NoPathError, ExtrapolationError, ...: try the newest, else hide the item
                continue
        return None


# ---------------------------------------------------------------- geometry builders

def polyline_polydata(points: np.ndarray, closed: bool = False) -> vtkPolyData:
    pts = np.asarray(points, dtype=float).reshape(-1, 3)
    vp = vtkPoints()
    vp.SetData(numpy_to_vtk(pts, deep=True))
    n = len(pts)
    ids = list(range(n)) + ([0] if closed and n > 2 else [])
    cells = vtkCellArray()
    if n >= 2:
        cells.InsertNextCell(len(ids), ids)
    pd = vtkPolyData()
    pd.SetPoints(vp)
    pd.SetLines(cells)
    return pd


def segments_polydata(starts: np.ndarray, ends: np.ndarray, colors: np.ndarray | None = None) -> vtkPolyData:
    """Independent line segments, optionally with a uint8 RGB colour per segment."""
    starts = np.asarray(starts, dtype=float).reshape(-1, 3)
    ends = np.asarray(ends, dtype=float).reshape(-1, 3)
    n = len(starts)
    vp = vtkPoints()
    vp.SetData(numpy_to_vtk(np.vstack([starts, ends]) if n else np.zeros((0, 3)), deep=True))
    cells = vtkCellArray()
    for i in range(n):
        cells.InsertNextCell(2, (i, n + i))
    pd = vtkPolyData()
    pd.SetPoints(vp)
    pd.SetLines(cells)
    if colors is not None and n:
        c = numpy_to_vtk(np.ascontiguousarray(colors, dtype=np.uint8), deep=True)
        c.SetName("colors")
        pd.GetCellData().SetScalars(c)
    return pd


def axes_polydata(length: float) -> vtkPolyData:
    """Three segments along x (red), y (green), z (blue)."""
    return segments_polydata(np.zeros((3, 3)), np.eye(3) * length,
                             np.array([[230, 60, 60], [60, 220, 90], [70, 130, 255]]))


def primitive_polydata(kind: str, size: tuple[float, ...]) -> vtkPolyData:
    """A primitive in its own frame.  Cylinders and cones run along +z (a tool axis), centred on the origin."""
    s = tuple(float(v) for v in size) or (0.01,)
    if kind == "sphere":
        src = vtkSphereSource()
        src.SetRadius(s[0])
        src.SetThetaResolution(32)
        src.SetPhiResolution(24)
    elif kind == "cylinder":
        src = vtkCylinderSource()
        src.SetRadius(s[0])
        src.SetHeight(s[1] if len(s) > 1 else 4 * s[0])
        src.SetResolution(32)
        src.CappingOn()
        return _rotated_y_to_z(src)
    elif kind == "cone":
        src = vtkConeSource()
        src.SetRadius(s[0])
        src.SetHeight(s[1] if len(s) > 1 else 2 * s[0])
        src.SetResolution(32)
        src.SetDirection(0.0, 0.0, 1.0)
    elif kind == "box":
        x, y, z = (s + s[-1:] * 3)[:3] if len(s) < 3 else s[:3]
        src = vtkCubeSource()
        src.SetXLength(x)
        src.SetYLength(y)
        src.SetZLength(z)
    elif kind == "plane":
        x, y = (s[0], s[1] if len(s) > 1 else s[0])
        src = vtkPlaneSource()
        src.SetOrigin(-x / 2, -y / 2, 0.0)
        src.SetPoint1(x / 2, -y / 2, 0.0)
        src.SetPoint2(-x / 2, y / 2, 0.0)
    elif kind == "axes":
        return axes_polydata(s[0])
    else:
        raise ValueError(f"unknown mesh primitive {kind!r}; valid: {', '.join(PRIMITIVES)}")
    src.Update()
    return src.GetOutput()


def _rotated_y_to_z(src) -> vtkPolyData:
    from vtkmodules.vtkCommonTransforms import vtkTransform
    from vtkmodules.vtkFiltersGeneral import vtkTransformFilter
    t = vtkTransform()
    t.RotateX(90.0)
    f = vtkTransformFilter()
    f.SetTransform(t)
    f.SetInputConnection(src.GetOutputPort())
    f.Update()
    return f.GetOutput()


def read_mesh_file(path: str) -> vtkPolyData:
    """An OBJ / STL / PLY / VTP file as polydata; ValueError naming the problem."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"mesh file {path} does not exist")
    ext = p.suffix.lower()
    if ext == ".obj":
        from vtkmodules.vtkIOGeometry import vtkOBJReader as Reader
    elif ext == ".stl":
        from vtkmodules.vtkIOGeometry import vtkSTLReader as Reader
    elif ext == ".ply":
        from vtkmodules.vtkIOPLY import vtkPLYReader as Reader
    elif ext == ".vtp":
        from vtkmodules.vtkIOXML import vtkXMLPolyDataReader as Reader
    else:
        raise ValueError(f"mesh file {path}: unsupported format {ext!r}; use .obj, .stl, .ply or .vtp")
    r = Reader()
    r.SetFileName(str(p))
    r.Update()
    out = r.GetOutput()
    if out.GetNumberOfPoints() == 0:
        raise ValueError(f"mesh file {path} has no points")
    return out


def _texture(path: str):
    from vtkmodules.vtkIOImage import vtkImageReader2Factory
    from vtkmodules.vtkRenderingCore import vtkTexture
    reader = vtkImageReader2Factory.CreateImageReader2(str(path))
    if reader is None:
        raise ValueError(f"texture {path}: unreadable image")
    reader.SetFileName(str(path))
    reader.Update()
    tex = vtkTexture()
    tex.SetInputConnection(reader.GetOutputPort())
    tex.InterpolateOn()
    return tex


# ---------------------------------------------------------------- actors per item

def make_actor(item: Mesh | Polyline | Points) -> vtkActor:
    """A new actor for a 3D scene item (geometry in the item's frame)."""
    actor = vtkActor()
    prop = actor.GetProperty()
    if isinstance(item, Mesh):
        pd = read_mesh_file(item.path) if item.path else primitive_polydata(item.primitive or "sphere", item.size)
        mapper = vtkPolyDataMapper()
        mapper.SetInputData(pd)
        if item.primitive == "axes":
            mapper.SetScalarModeToUseCellData()
            prop.SetLineWidth(3.0)
        else:
            mapper.ScalarVisibilityOff()
        prop.SetColor(*item.color)
        prop.SetOpacity(item.opacity)
        prop.SetSpecular(0.3)
        prop.SetSpecularPower(30.0)
        if item.texture:
            actor.SetTexture(_texture(item.texture))
    elif isinstance(item, Polyline):
        mapper = vtkPolyDataMapper()
        mapper.SetInputData(polyline_polydata(np.asarray(item.points)))
        mapper.ScalarVisibilityOff()
        prop.SetColor(*item.color)
        prop.SetLineWidth(item.width)
        prop.LightingOff()
    elif isinstance(item, Points):
        pd = vtkPolyData()
        vp = vtkPoints()
        vp.SetData(numpy_to_vtk(np.asarray(item.points, dtype=float).reshape(-1, 3), deep=True))
        pd.SetPoints(vp)
        sphere = vtkSphereSource()
        sphere.SetRadius(item.radius)
        sphere.SetThetaResolution(16)
        sphere.SetPhiResolution(12)
        mapper = vtkGlyph3DMapper()
        mapper.SetInputData(pd)
        mapper.SetSourceConnection(sphere.GetOutputPort())
        mapper.ScalingOff()
        mapper.ScalarVisibilityOff()
        prop.SetColor(*item.color)
    else:
        raise TypeError(f"not a 3D scene item: {type(item).__name__}")
    actor.SetMapper(mapper)
    return actor


def item_offset(item: Any) -> np.ndarray:
    T = getattr(item, "T_frame_mesh", None)
    return np.eye(4) if T is None else np.asarray(T, dtype=float)


class SceneLayer:
    """The 3D items (Mesh, Polyline, Points) and, optionally, the Text items of a Scene in one renderer."""

    def __init__(self, renderer, *, texts: bool = False) -> None:
        self.renderer = renderer
        self.texts = texts
        self._actors: dict[str, tuple[Any, Any]] = {}  # key -> (item, actor)
        self._failed: set[tuple[str, str]] = set()
        self.hidden: list[str] = []  # keys whose frame could not be placed in the last update

    def update(self, scene: Scene, poses: PoseCache, viewport_height: int | None = None) -> None:
        """Create, rebuild, re-place or remove actors so the renderer shows ``scene``."""
        wanted = {k: it for k, it in scene.items.items()
                  if isinstance(it, (Mesh, Polyline, Points)) or (self.texts and isinstance(it, Text))}
        for key in list(self._actors):
            if key not in wanted:
                self._remove(key)
        self.hidden = []
        for key, item in wanted.items():
            actor = self._actor_for(key, item)
            if actor is None:
                continue
            if isinstance(item, Text):
                h = viewport_height or 0
                actor.SetPosition(item.position[0], h - item.position[1] - item.size)
                continue
            T = poses.get(item.frame)
            if T is None:
                actor.VisibilityOff()
                self.hidden.append(key)
                continue
            actor.SetUserMatrix(vtk_matrix(T @ item_offset(item)))
            actor.VisibilityOn()

    def _actor_for(self, key: str, item: Any):
        have = self._actors.get(key)
        if have is not None and have[0] == item:
            return have[1]
        if have is not None:
            self._remove(key)
        try:
            actor = _text_actor(item) if isinstance(item, Text) else make_actor(item)
        except (ValueError, TypeError) as exc:
            if (key, str(exc)) not in self._failed:
                self._failed.add((key, str(exc)))
                log.warning("scene item %r not drawn: %s", key, exc)
            return None
        if isinstance(item, Text):
            self.renderer.AddViewProp(actor)
        else:
            self.renderer.AddActor(actor)
        self._actors[key] = (item, actor)
        return actor

    def _remove(self, key: str) -> None:
        _, actor = self._actors.pop(key)
        self.renderer.RemoveViewProp(actor)

    def keys(self) -> list[str]:
        return list(self._actors)


def _text_actor(item: Text) -> vtkTextActor:
    a = vtkTextActor()
    a.SetInput(item.text)
    tp = a.GetTextProperty()
    tp.SetFontSize(item.size)
    tp.SetColor(*item.color)
    tp.SetFontFamilyToArial()
    tp.ShadowOn()
    return a


# ---------------------------------------------------------------- registry frames (3D world view)

def choose_root(frames: Any) -> str | None:
    """The frame the world view is drawn in: ``world`` if present, else the root of the largest tree."""
    if frames is None:
        return None
    names = list(frames.frames())
    if not names:
        return None
    if "world" in names:
        return "world"
    edges = frames.edges()
    children = {e.child for e in edges}
    roots = [n for n in names if n not in children] or names
    size = {r: 0 for r in roots}
    for n in names:
        for r in roots:
            if frames.can_lookup(r, n):
                size[r] += 1
                break
    return max(roots, key=lambda r: size[r])


class FramesLayer:
    """Every registry frame as a small RGB axes triad, the tree's edges as grey lines, and the names of
    the ``important`` frames (all when None; the world view shows the others on hover)."""

    def __init__(self, renderer, axis_length: float = 0.05, labels: bool = True, max_labels: int = 80) -> None:
        self.renderer = renderer
        self.axis_length = axis_length
        self.labels = labels
        self.max_labels = max_labels
        self.important: set[str] | None = None  # label only these frames (None: every frame)
        self._axes = vtkActor()
        self._axes.SetMapper(vtkPolyDataMapper())
        self._axes.GetMapper().SetScalarModeToUseCellData()
        self._axes.GetProperty().SetLineWidth(2.5)
        self._axes.GetProperty().LightingOff()
        self._tree = vtkActor()
        self._tree.SetMapper(vtkPolyDataMapper())
        self._tree.GetProperty().SetColor(0.55, 0.6, 0.65)
        self._tree.GetProperty().SetLineStipplePattern(0xF0F0)
        self._tree.GetProperty().LightingOff()
        renderer.AddActor(self._axes)
        renderer.AddActor(self._tree)
        self._labels: dict[str, vtkBillboardTextActor3D] = {}
        self.placed: dict[str, np.ndarray] = {}

    def update(self, poses: PoseCache, edges: Iterable[Any]) -> None:
        names = set()
        edges = list(edges)
        for e in edges:
            names.update((e.parent, e.child))
        placed = {n: T for n in sorted(names) if (T := poses.get(n)) is not None}
        self.placed = placed
        L = self.axis_length
        starts, ends, colors = [], [], []
        rgb = np.array([[230, 60, 60], [60, 220, 90], [70, 130, 255]])
        for T in placed.values():
            for k in range(3):
                starts.append(T[:3, 3])
                ends.append(T[:3, 3] + T[:3, k] * L)
                colors.append(rgb[k])
        self._axes.GetMapper().SetInputData(segments_polydata(np.array(starts).reshape(-1, 3),
                                                              np.array(ends).reshape(-1, 3),
                                                              np.array(colors).reshape(-1, 3)))
        links = [(placed[e.parent][:3, 3], placed[e.child][:3, 3]) for e in edges
                 if e.parent in placed and e.child in placed]
        self._tree.GetMapper().SetInputData(segments_polydata(np.array([a for a, _ in links]).reshape(-1, 3),
                                                              np.array([b for _, b in links]).reshape(-1, 3)))
        if self.labels:
            self._update_labels(placed)

    def _update_labels(self, placed: dict[str, np.ndarray]) -> None:
        """One label per spot: frames closer than a fifth of an axis share it ("tag23 · marker_23")."""
        groups: list[tuple[np.ndarray, list[str]]] = []
        shown = [(n, T) for n, T in placed.items() if self.important is None or n in self.important]
        for name, T in shown[: self.max_labels]:
            p = T[:3, 3]
            for q, names in groups:
                if np.linalg.norm(p - q) < 0.2 * self.axis_length:
                    names.append(name)
                    break
            else:
                groups.append((p, [name]))
        wanted = {" · ".join(names): p for p, names in groups}
        for text in list(self._labels):
            if text not in wanted:
                self.renderer.RemoveViewProp(self._labels.pop(text))
        for text, p in wanted.items():
            lab = self._labels.get(text)
            if lab is None:
                lab = vtkBillboardTextActor3D()
                lab.SetInput(text)
                tp = lab.GetTextProperty()
                tp.SetFontSize(11)
                tp.SetColor(0.85, 0.9, 0.95)
                tp.SetJustificationToLeft()
                lab.SetDisplayOffset(6, 4)
                self.renderer.AddActor(lab)
                self._labels[text] = lab
            lab.SetPosition(*p)


def frustum_polydata(fx: float, fy: float, cx: float, cy: float, w: int, h: int, depth: float) -> vtkPolyData:
    """A camera's viewing pyramid to ``depth`` metres, in the camera frame (OpenCV axes)."""
    corners = np.array([[(u - cx) / fx * depth, (v - cy) / fy * depth, depth]
                        for u, v in ((-0.5, -0.5), (w - 0.5, -0.5), (w - 0.5, h - 0.5), (-0.5, h - 0.5))])
    starts = np.vstack([np.zeros((4, 3)), corners])
    ends = np.vstack([corners, np.roll(corners, -1, axis=0)])
    return segments_polydata(starts, ends)


def image_plane_polydata(fx: float, fy: float, cx: float, cy: float, w: int, h: int, depth: float) -> vtkPolyData:
    """The image rectangle at ``depth`` in the camera frame, texture coordinates matching
    ``bgr_to_vtk_image`` (t = 0 at the picture's bottom row)."""
    def corner(u: float, v: float) -> tuple[float, float, float]:
        return ((u - cx) / fx * depth, (v - cy) / fy * depth, depth)
    src = vtkPlaneSource()
    src.SetOrigin(*corner(-0.5, h - 0.5))
    src.SetPoint1(*corner(w - 0.5, h - 0.5))
    src.SetPoint2(*corner(-0.5, -0.5))
    src.Update()
    return src.GetOutput()
