"""A registered surface mesh cut by a plane, with a camera's visibility filter and point-to-surface distance
(VTK, headless): what an AR plugin draws where a tool's plane meets the anatomy (paper 003, "Navigation aid").

``load_mesh(path)`` reads OBJ / STL / PLY / VTK / VTP into a triangulated ``vtkPolyData`` (ConfigError naming
the file and what failed).  ``MeshCutter(polydata)``:

- ``cut(origin, normal)`` -> (M, 2, 3) line segments of the plane's intersection (``vtkCutter``);
- ``visible(segments, eye)`` -> (M,) bool: a segment is visible when the rays from ``eye`` to both of its end
  points meet no face before them (``vtkOBBTree``; the pessimistic rule of the paper: a partly hidden
  segment is hidden);
- ``polylines(segments)`` -> the segments joined into polylines (``vtkStripper``), to keep the one nearest the
  tool when the plane cuts the mesh several times;
- ``distance(points)`` -> unsigned distance (m) of each point to the surface (``vtkCellLocator``).

All coordinates are in the mesh's own frame; transform the plane and eye into it first.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from surgapp.errors import ConfigError

_READERS = {".obj": "vtkOBJReader", ".stl": "vtkSTLReader", ".ply": "vtkPLYReader",
            ".vtk": "vtkPolyDataReader", ".vtp": "vtkXMLPolyDataReader"}


def load_mesh(path: str | Path, *, scale: float = 1.0, where: str = "mesh") -> "object":
    """A triangulated vtkPolyData from a mesh file, scaled (e.g. 0.001 for a file in mm)."""
    import vtk
    from vtk.util.numpy_support import numpy_to_vtk, vtk_to_numpy

    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{where}: mesh file {str(p)!r} not found")
    suffix = p.suffix.lower()
    if suffix not in _READERS:
        raise ConfigError(f"{where}: {str(p)!r} has an unsupported format {suffix or '(none)'}; "
                          f"use {', '.join(sorted(_READERS))}")
    reader = getattr(vtk, _READERS[suffix])()
    reader.SetFileName(str(p))
    reader.Update()
    poly = reader.GetOutput()
    if poly is None or poly.GetNumberOfPoints() == 0 or poly.GetNumberOfCells() == 0:
        raise ConfigError(f"{where}: {str(p)!r} holds no faces (an empty or malformed {suffix} file)")
    tri = vtk.vtkTriangleFilter()
    tri.SetInputData(poly)
    tri.PassVertsOff()
    tri.PassLinesOff()
    tri.Update()
    out = tri.GetOutput()
    if out.GetNumberOfCells() == 0:
        raise ConfigError(f"{where}: {str(p)!r} has no polygons (only points or lines)")
    pts = vtk_to_numpy(out.GetPoints().GetData()).astype(np.float64)
    if not np.all(np.isfinite(pts)):
        raise ConfigError(f"{where}: {str(p)!r} has non-finite vertex coordinates")
    if scale != 1.0:
        out.GetPoints().SetData(numpy_to_vtk(pts * scale, deep=True))
    return out


def polydata_from_arrays(vertices: np.ndarray, triangles: np.ndarray) -> "object":
    """A vtkPolyData from (N, 3) vertices and (M, 3) triangle indices."""
    import vtk
    from vtk.util.numpy_support import numpy_to_vtk, numpy_to_vtkIdTypeArray

    V = np.ascontiguousarray(vertices, dtype=np.float64)
    F = np.asarray(triangles, dtype=np.int64)
    points = vtk.vtkPoints()
    points.SetData(numpy_to_vtk(V, deep=True))
    cells = vtk.vtkCellArray()
    offsets = numpy_to_vtkIdTypeArray(np.arange(0, 3 * len(F) + 1, 3, dtype=np.int64), deep=True)
    conn = numpy_to_vtkIdTypeArray(F.ravel().copy(), deep=True)
    cells.SetData(offsets, conn)
    poly = vtk.vtkPolyData()
    poly.SetPoints(points)
    poly.SetPolys(cells)
    return poly


class MeshCutter:
    """Plane cuts, visibility and distances on one mesh (the locators are built once)."""

    def __init__(self, polydata: "object") -> None:
        import vtk

        self.polydata = polydata
        self._plane = vtk.vtkPlane()
        self._cutter = vtk.vtkCutter()
        self._cutter.SetCutFunction(self._plane)
        self._cutter.SetInputData(polydata)
        self._obb = vtk.vtkOBBTree()
        self._obb.SetDataSet(polydata)
        self._obb.BuildLocator()
        self._cells = vtk.vtkCellLocator()
        self._cells.SetDataSet(polydata)
        self._cells.BuildLocator()
        b = np.array(polydata.GetBounds())
        self.diagonal = float(np.linalg.norm(b[1::2] - b[::2]))

    @property
    def faces(self) -> int:
        return int(self.polydata.GetNumberOfCells())

    def cut(self, origin: np.ndarray, normal: np.ndarray) -> np.ndarray:
        """(M, 2, 3) segments where the plane through ``origin`` with ``normal`` meets the mesh."""
        from vtk.util.numpy_support import vtk_to_numpy

        self._plane.SetOrigin(*map(float, origin))
        self._plane.SetNormal(*map(float, normal))
        self._cutter.Modified()
        self._cutter.Update()
        out = self._cutter.GetOutput()
        if out.GetNumberOfCells() == 0:
            return np.zeros((0, 2, 3))
        pts = vtk_to_numpy(out.GetPoints().GetData()).astype(np.float64)
        conn = vtk_to_numpy(out.GetLines().GetConnectivityArray()).reshape(-1, 2)
        return pts[conn]

    def visible(self, segments: np.ndarray, eye: np.ndarray, *, tolerance: float = 1e-4) -> np.ndarray:
        """(M,) True where no face lies between ``eye`` and either end of the segment (ends within
        ``tolerance`` m of the surface they lie on are not their own occluders)."""
        eye = np.asarray(eye, dtype=float)
        ends = np.asarray(segments, dtype=float).reshape(-1, 3)
        if len(ends) == 0:
            return np.zeros(0, bool)
        # neighbouring segments share their end points: cast one ray per distinct point
        points, inverse = np.unique(np.round(ends / 1e-9).astype(np.int64), axis=0, return_inverse=True)
        d = points * 1e-9 - eye
        length = np.linalg.norm(d, axis=1)
        stops = eye + d * np.maximum(0.0, 1.0 - tolerance / np.maximum(length, 1e-12))[:, None]
        e = eye.tolist()
        seen = np.array([self._obb.IntersectWithLine(e, q, None, None) == 0 for q in stops.tolist()])
        return seen[inverse.ravel()].reshape(-1, 2).all(axis=1)

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Unsigned distance (m) of each point (N, 3) to the nearest face."""
        import vtk

        out = np.empty(len(points))
        closest = [0.0, 0.0, 0.0]
        cell, sub, d2 = vtk.reference(0), vtk.reference(0), vtk.reference(0.0)
        for k, p in enumerate(np.asarray(points, dtype=float)):
            self._cells.FindClosestPoint(p.tolist(), closest, cell, sub, d2)
            out[k] = float(d2) ** 0.5
        return out


def polylines(segments: np.ndarray, *, tolerance: float = 1e-7) -> list[np.ndarray]:
    """Join segments (M, 2, 3) sharing end points into polylines (each (K, 3)), longest first."""
    import vtk
    from vtk.util.numpy_support import vtk_to_numpy

    segs = np.asarray(segments, dtype=float).reshape(-1, 2, 3)
    if len(segs) == 0:
        return []
    pts = segs.reshape(-1, 3)
    # merge coincident end points (the cutter emits shared vertices once, but visibility filtering and
    # transforms may not): quantise to the tolerance
    key = np.round(pts / tolerance).astype(np.int64)
    _, index, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    poly = polydata_lines(pts[index], inverse.reshape(-1, 2))
    stripper = vtk.vtkStripper()
    stripper.SetInputData(poly)
    stripper.JoinContiguousSegmentsOn()
    stripper.Update()
    out = stripper.GetOutput()
    P = vtk_to_numpy(out.GetPoints().GetData()).astype(np.float64)
    lines, offsets = out.GetLines(), None
    conn = vtk_to_numpy(lines.GetConnectivityArray())
    offsets = vtk_to_numpy(lines.GetOffsetsArray())
    strips = [P[conn[offsets[i]:offsets[i + 1]]] for i in range(len(offsets) - 1)]
    return sorted(strips, key=len, reverse=True)


def polydata_lines(points: np.ndarray, pairs: np.ndarray) -> "object":
    """A vtkPolyData of line cells (index pairs into ``points``)."""
    import vtk
    from vtk.util.numpy_support import numpy_to_vtk, numpy_to_vtkIdTypeArray

    vp = vtk.vtkPoints()
    vp.SetData(numpy_to_vtk(np.ascontiguousarray(points, dtype=np.float64), deep=True))
    cells = vtk.vtkCellArray()
    cells.SetData(numpy_to_vtkIdTypeArray(np.arange(0, 2 * len(pairs) + 1, 2, dtype=np.int64), deep=True),
                  numpy_to_vtkIdTypeArray(np.asarray(pairs, dtype=np.int64).ravel().copy(), deep=True))
    poly = vtk.vtkPolyData()
    poly.SetPoints(vp)
    poly.SetLines(cells)
    return poly
