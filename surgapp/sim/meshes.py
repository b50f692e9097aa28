"""Primitive shapes as textured OBJ files (box, plane, sphere, cylinder, capsule).

Why not pybullet's built-in shapes: under the EGL renderer they show hard shading steps (a 10%
brightness quadrant on a plane, a band across a cylinder) and the sphere is coarse, while an OBJ
quad with a texture material lit from behind renders flat (tests/devices/test_sim_world.py).
Procedural meshes (``createVisualShape(vertices=...)``) crash the EGL plugin, hence files.

All meshes are centred on their frame, outward counter-clockwise faces, with UVs and normals.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

Mesh = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]  # vertices (N,3), uvs (N,2), normals (N,3), tris (M,3)


def box(ext) -> Mesh:
    """A box of full extents ``ext`` = (x, y, z): 24 vertices so each face has its own normal."""
    h = np.asarray(ext, dtype=float) / 2
    V, UV, N, F = [], [], [], []
    for axis in range(3):
        for sign in (1.0, -1.0):
            n = np.zeros(3)
            n[axis] = sign
            u = np.zeros(3)
            u[(axis + 1) % 3] = 1.0
            v = np.cross(n, u)
            base = len(V)
            for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
                V.append((n + a * u + b * v) * h)
                UV.append(((a + 1) / 2, (b + 1) / 2))
                N.append(n)
            F += [(base, base + 1, base + 2), (base, base + 2, base + 3)]
    return np.array(V), np.array(UV), np.array(N), np.array(F)


def quad(width: float, height: float) -> Mesh:
    """A single face z = 0 facing +z; UV (0, 1) at the top-left (-w/2, +h/2) (OBJ v = 0 is the image bottom)."""
    w, h = width / 2, height / 2
    V = np.array([[-w, -h, 0], [w, -h, 0], [w, h, 0], [-w, h, 0]], dtype=float)
    UV = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=float)
    N = np.tile([0.0, 0.0, 1.0], (4, 1))
    return V, UV, N, np.array([[0, 1, 2], [0, 2, 3]])


def capsule(radius: float, length: float, segments: int = 48, rings: int = 24) -> Mesh:
    """A latitude-longitude sphere of ``radius`` whose halves are pulled apart by ``length`` along z
    (the equator row is doubled to form the cylinder wall; length 0 = a sphere)."""
    mid = rings // 2
    rows = [(i, length / 2) for i in range(mid + 1)]
    rows += [(i, -length / 2) for i in range(mid if length else mid + 1, rings + 1)]
    V, UV, N = [], [], []
    for r, (i, dz) in enumerate(rows):
        theta = np.pi * i / rings  # 0 at +z
        for j in range(segments + 1):
            phi = 2 * np.pi * j / segments
            n = np.array([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)])
            V.append(radius * n + [0.0, 0.0, dz])
            N.append(n)
            UV.append((j / segments, 1 - r / (len(rows) - 1)))
    F = []
    row = segments + 1
    for r in range(len(rows) - 1):
        for j in range(segments):
            a, b = r * row + j, (r + 1) * row + j
            if rows[r][0] > 0:  # skip degenerate triangles at the poles
                F.append((a, b, a + 1))
            if rows[r + 1][0] < rings:
                F.append((a + 1, b, b + 1))
    return np.array(V), np.array(UV), np.array(N), np.array(F)


def sphere(radius: float) -> Mesh:
    return capsule(radius, 0.0)


def cylinder(radius: float, length: float, segments: int = 48) -> Mesh:
    """A closed cylinder along z, centred."""
    V, UV, N, F = [], [], [], []
    h = length / 2
    for j in range(segments + 1):
        phi = 2 * np.pi * j / segments
        n = np.array([np.cos(phi), np.sin(phi), 0.0])
        for z, v in ((-h, 0.0), (h, 1.0)):
            V.append(radius * n + [0, 0, z])
            N.append(n)
            UV.append((j / segments, v))
    for j in range(segments):
        a = 2 * j
        F += [(a, a + 2, a + 1), (a + 1, a + 2, a + 3)]
    for z, sign in ((h, 1.0), (-h, -1.0)):
        centre = len(V)
        V.append([0, 0, z])
        N.append([0, 0, sign])
        UV.append((0.5, 0.5))
        ring = len(V)
        for j in range(segments):
            phi = 2 * np.pi * j / segments
            V.append([radius * np.cos(phi), radius * np.sin(phi), z])
            N.append([0, 0, sign])
            UV.append((0.5 + 0.5 * np.cos(phi), 0.5 + 0.5 * np.sin(phi)))
        for j in range(segments):
            a, b = ring + j, ring + (j + 1) % segments
            F.append((centre, a, b) if sign > 0 else (centre, b, a))
    return np.array(V, dtype=float), np.array(UV), np.array(N, dtype=float), np.array(F)


def write_obj(path: Path, mesh: Mesh, mtl_name: str | None = None) -> Path:
    """Write ``mesh`` as an OBJ (with ``mtllib``/``usemtl surgapp`` when a material file is given)."""
    V, UV, N, F = mesh
    lines = [f"mtllib {mtl_name}", "usemtl surgapp"] if mtl_name else []
    lines += [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in V]
    lines += [f"vt {u:.6f} {v:.6f}" for u, v in UV]
    lines += [f"vn {x:.6f} {y:.6f} {z:.6f}" for x, y, z in N]
    lines += [f"f {a + 1}/{a + 1}/{a + 1} {b + 1}/{b + 1}/{b + 1} {c + 1}/{c + 1}/{c + 1}" for a, b, c in F]
    path.write_text("\n".join(lines) + "\n")
    return path
