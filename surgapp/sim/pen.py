"""A simulated DodecaPen: a regular dodecahedron with ArUco markers glued on 11 faces and a pen on the 12th.

The geometry (``dodecahedron_layout``) is the designed one: face centres, outward normals, and each marker's
corners centred on its face.  ``PenGeometry`` is what a pen *is*: the same layout with each marker glued
slightly off (in-plane offset and rotation, seeded), which is what object calibration has to recover.  The
simulated body carries its true ``PenGeometry`` in ``Body.meta["pen"]``; the registry carries its pose
``T_world_<name>`` like every body, so evaluation compares against both.

Pen body frame: origin at the dodecahedron's centre, the pen along -z (the 12th face's normal is -z), the
tip at ``(0, 0, -(inradius + pen_length))``.  Face 0 is the top (+z); faces 1-5 the upper ring, 6-10 the
lower ring (by azimuth); face 11 holds the pen.  Marker frames follow OpenCV's ArUco convention: origin at
the marker centre, x right, y up, z out of the face; corners TL, TR, BR, BL.

Session file::

    [[sim.bodies]]
    name = "pen"; kind = "pen"
    edge = 0.022; marker_size = 0.020; dictionary = "DICT_4X4_50"; ids = [0, 1, ..., 10]
    pen_length = 0.12; pen_diameter = 0.006
    glue_offset = 0.0003; glue_rotation = 1.0     # m and deg (1 sigma) of each marker's gluing error
    texture_px = 300                              # marker side in the texture (px)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from surgapp.errors import ConfigError
from surgapp.sim import meshes
from surgapp.sim.params import number
from surgapp.sim.textures import Texture, aruco_dictionary

PHI = (1 + 5 ** 0.5) / 2
N_FACES = 12
PEN_FACE = 11
PEN_KEYS = {"edge", "marker_size", "dictionary", "ids", "pen_length", "pen_diameter", "glue_offset",
            "glue_rotation", "texture_px", "glue_seed"}


@dataclass(frozen=True)
class DodecahedronLayout:
    """The designed geometry of a dodecahedron of edge ``edge`` (m), body frame as in the module docstring."""

    edge: float
    normals: np.ndarray  # (12, 3) outward unit normals, face order as in the module docstring
    centres: np.ndarray  # (12, 3) face centres
    face_vertices: np.ndarray  # (12, 5, 3) pentagon vertices, counter-clockwise seen from outside
    T_body_face: np.ndarray  # (12, 4, 4) face frames (z = outward normal, x chosen so a centred square fits best)

    @property
    def inradius(self) -> float:
        return float(np.linalg.norm(self.centres[0]))


def dodecahedron_layout(edge: float) -> DodecahedronLayout:
    """Faces of a regular dodecahedron of edge ``edge`` (m): normals, centres, pentagons and face frames."""
    # Vertices of the dodecahedron with edge 2/phi; its face normals are the icosahedron's vertices.
    verts = [(x, y, z) for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]
    for a in (-1, 1):
        for b in (-1, 1):
            verts += [(0, a / PHI, b * PHI), (a / PHI, b * PHI, 0), (a * PHI, 0, b / PHI)]
    V = np.array(verts, dtype=float) * (edge / (2 / PHI))
    icosa = []
    for a in (-1, 1):
        for b in (-1, 1):
            icosa += [(0, a * PHI, b), (b, 0, a * PHI), (a * PHI, b, 0)]
    N = np.array(icosa, dtype=float)
    N /= np.linalg.norm(N, axis=1, keepdims=True)
    # Rotate so that one face normal is -z (the pen) and a neighbour's azimuth is 0.
    R, _ = Rotation.align_vectors([[0, 0, -1]], [N[0]])
    V, N = R.apply(V), R.apply(N)
    order = np.lexsort((np.round(np.arctan2(N[:, 1], N[:, 0]), 6), -np.round(N[:, 2], 6)))
    N = N[order]
    faces, frames, centres = [], [], []
    for n in N:
        d = V @ n
        idx = np.argsort(-d)[:5]
        assert np.ptp(d[idx]) < 1e-9 * edge and d[np.argsort(-d)[5]] < d[idx[0]] - 0.1 * edge
        c = V[idx].mean(axis=0)
        x0 = np.cross([0.0, 0.0, 1.0], n) if abs(n[2]) < 0.99 else np.array([1.0, 0.0, 0.0])
        x0 /= np.linalg.norm(x0)
        y0 = np.cross(n, x0)
        rel = V[idx] - c
        ang = np.arctan2(rel @ y0, rel @ x0)
        poly = V[idx][np.argsort(ang)]
        faces.append(poly)
        centres.append(c)
        frames.append(_face_frame(c, n, x0, y0, poly))
    return DodecahedronLayout(float(edge), N, np.array(centres), np.array(faces), np.array(frames))


def _face_frame(c: np.ndarray, n: np.ndarray, x0: np.ndarray, y0: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """The face frame whose x axis puts a centred square's corners as far inside the pentagon as possible."""
    p2 = np.column_stack([(poly - c) @ x0, (poly - c) @ y0])
    a, b = p2, np.roll(p2, -1, axis=0)
    t = b - a
    nrm = np.column_stack([t[:, 1], -t[:, 0]]) / np.linalg.norm(t, axis=1, keepdims=True)  # outward (ccw)
    phis = np.radians(np.arange(0, 90, 0.25))
    ang = phis[:, None] + np.radians([45, 135, 225, 315])[None, :]
    corners = np.stack([np.cos(ang), np.sin(ang)], axis=2)  # (phi, 4, 2) unit square corners
    # distance inside each edge line of every corner; the best phi keeps the worst corner farthest inside
    inside = np.einsum("ej,ej->e", a, nrm)[None, None, :] - np.einsum("pkj,ej->pke", corners, nrm)
    phi = float(phis[np.argmax(inside.min(axis=(1, 2)))])
    x = np.cos(phi) * x0 + np.sin(phi) * y0
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, np.cross(n, x), n])
    T[:3, 3] = c
    return T


@dataclass(frozen=True)
class PenGeometry:
    """A pen as built: marker ids, their corners in the body frame (N, 4, 3; TL TR BR BL) and the tip (3,)."""

    ids: tuple[int, ...]
    corners: np.ndarray
    tip: np.ndarray
    marker_size: float
    dictionary: str
    faces: tuple[int, ...]  # the face each marker is glued on
    T_body_marker: np.ndarray = field(repr=False, default=None)  # (N, 4, 4)


def square_corners(size: float) -> np.ndarray:
    """TL, TR, BR, BL of a centred square of side ``size`` in its plane (x right, y up, z = 0)."""
    h = size / 2
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


def pen_geometry(layout: DodecahedronLayout, ids: tuple[int, ...], marker_size: float, dictionary: str,
                 pen_length: float, *, glue_offset: float = 0.0, glue_rotation_deg: float = 0.0,
                 rng: np.random.Generator | None = None) -> PenGeometry:
    """Markers ``ids`` on faces 0..len(ids)-1 with gluing errors (1-sigma in-plane offset m, rotation deg)."""
    if len(ids) > N_FACES - 1:
        raise ConfigError(f"a dodecapen has {N_FACES - 1} marker faces; got {len(ids)} ids")
    rng = rng if rng is not None else np.random.default_rng(0)
    Ts = []
    for face in range(len(ids)):
        d = np.eye(4)
        d[:3, :3] = Rotation.from_rotvec([0, 0, np.radians(glue_rotation_deg) * rng.standard_normal()]).as_matrix()
        d[:2, 3] = glue_offset * rng.standard_normal(2)
        Ts.append(layout.T_body_face[face] @ d)
    Ts = np.array(Ts)
    sq = np.column_stack([square_corners(marker_size), np.ones(4)])
    corners = np.ascontiguousarray(np.einsum("nij,kj->nki", Ts, sq)[..., :3])
    tip = np.array([0.0, 0.0, -(layout.inradius + pen_length)])
    return PenGeometry(tuple(int(i) for i in ids), corners, tip, float(marker_size), dictionary,
                       tuple(range(len(ids))), Ts)


# ---------------------------------------------------------------------------------------------- rendering

def atlas(layout: DodecahedronLayout, geometry: PenGeometry, marker_px: int = 300) -> tuple[Texture, np.ndarray]:
    """One texture with a tile per face (white pentagon, its marker at its glued pose) and per-face UV maps.

    Returns the texture and a (12, 3, 3) affine map from face-frame (x, y, 1) metres to OBJ (u, v, 1).
    """
    d = aruco_dictionary(geometry.dictionary)
    s = geometry.marker_size / marker_px  # metres per texture pixel
    R_f = layout.edge / (2 * np.sin(np.radians(36)))  # pentagon circumradius
    tile = int(np.ceil(2.2 * R_f / s / 4) * 4)
    cols, rows = 4, 3
    W, H = cols * tile, rows * tile
    img = np.full((H, W), 255, np.uint8)
    uv = np.zeros((N_FACES, 3, 3))
    for face in range(N_FACES):
        x0, y0 = (face % cols) * tile, (face // cols) * tile
        # face (x, y) m -> atlas continuous pixel (px right, py down): px = x0 + tile/2 + x/s, py = y0 + tile/2 - y/s
        A = np.array([[1 / s, 0, x0 + tile / 2], [0, -1 / s, y0 + tile / 2], [0, 0, 1]])
        uv[face] = np.array([[1 / W, 0, 0], [0, -1 / H, 1], [0, 0, 1]]) @ A
        if face == PEN_FACE:
            img[y0:y0 + tile, x0:x0 + tile] = 90
    for k, face in enumerate(geometry.faces):
        x0, y0 = (face % cols) * tile, (face // cols) * tile
        marker = cv2.aruco.generateImageMarker(d, geometry.ids[k], marker_px)
        # The glued marker's pose within its face frame: warp the marker image into the tile.
        T_face_marker = np.linalg.inv(layout.T_body_face[face]) @ geometry.T_body_marker[k]
        a = T_face_marker[:2, :2]
        t = T_face_marker[:2, 3]
        # marker pixel (continuous, origin top-left) -> marker plane (m) -> face plane (m) -> tile pixel
        M_in = np.array([[s, 0, -geometry.marker_size / 2], [0, -s, geometry.marker_size / 2], [0, 0, 1]])
        F = np.eye(3)
        F[:2, :2], F[:2, 2] = a, t
        A = np.array([[1 / s, 0, tile / 2], [0, -1 / s, tile / 2], [0, 0, 1]])
        M = A @ F @ M_in
        # warpAffine maps pixel centres: continuous c = index + 0.5 on both sides
        C = np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1]])
        M_idx = np.linalg.inv(C) @ M @ C
        sub = img[y0:y0 + tile, x0:x0 + tile]
        # The tile is white around the marker, so a white border value blends the edges linearly.
        sub[:] = cv2.warpAffine(marker, M_idx[:2], (tile, tile), flags=cv2.INTER_LINEAR, borderValue=255)
    rgb = np.repeat(img[:, :, None], 3, axis=2)
    return Texture(rgb, float(marker_px), "pen", {"dictionary": geometry.dictionary, "ids": geometry.ids}), uv


def pen_mesh(layout: DodecahedronLayout, uv: np.ndarray, pen_length: float, pen_diameter: float) -> meshes.Mesh:
    """12 textured pentagons (each its own vertices and normal) and the pen shaft mapped to the grey tile."""
    V, UV, N, F = [], [], [], []
    for face in range(N_FACES):
        Tf = layout.T_body_face[face]
        base = len(V)
        for v in layout.face_vertices[face]:
            local = np.linalg.inv(Tf) @ np.append(v, 1.0)
            V.append(v)
            UV.append((uv[face] @ np.array([local[0], local[1], 1.0]))[:2])
            N.append(layout.normals[face])
        F += [(base, base + k, base + k + 1) for k in (1, 2, 3)]
    grey = (uv[PEN_FACE] @ np.array([0.0, 0.0, 1.0]))[:2]
    sV, _, sN, sF = meshes.cylinder(pen_diameter / 2, pen_length)
    offset = np.array([0.0, 0.0, -(layout.inradius + pen_length / 2)])
    base = len(V)
    V += list(sV + offset)
    UV += [grey] * len(sV)
    N += list(sN)
    F += [tuple(np.asarray(f) + base) for f in sF]
    return np.array(V), np.array(UV), np.array(N), np.array(F, dtype=int)


# ---------------------------------------------------------------------------------------------- the body

def parse_pen(kw: dict, where: str) -> dict:
    """The ``[[sim.bodies]]`` keys of a pen, validated; ConfigError naming the key."""
    edge = number(f"{where}.edge", kw.get("edge", 0.022), lo=0.005, hi=0.2)
    marker = number(f"{where}.marker_size", kw.get("marker_size", 0.020), lo=0, lo_open=True)
    R_in = edge / (2 * np.tan(np.radians(36)))
    if marker / np.sqrt(2) >= R_in:
        raise ConfigError(f"{where}.marker_size: a {marker * 1000:g} mm marker does not fit a face of a "
                          f"{edge * 1000:g} mm dodecahedron (at most {2 ** 0.5 * R_in * 1000:.1f} mm)")
    dictionary = kw.get("dictionary", "DICT_4X4_50")
    if not isinstance(dictionary, str):
        raise ConfigError(f"{where}.dictionary: expected a name like \"DICT_4X4_50\", got {dictionary!r}")
    d = aruco_dictionary(dictionary)
    ids = kw.get("ids", list(range(N_FACES - 1)))
    if not isinstance(ids, list) or not ids or len(ids) > N_FACES - 1 or \
            not all(isinstance(i, int) and not isinstance(i, bool) for i in ids) or len(set(ids)) != len(ids):
        raise ConfigError(f"{where}.ids: expected 1 to {N_FACES - 1} distinct marker ids, got {ids!r}")
    n = d.bytesList.shape[0]
    bad = [i for i in ids if not 0 <= i < n]
    if bad:
        raise ConfigError(f"{where}.ids: {bad} not in {dictionary} (ids 0..{n - 1})")
    return dict(edge=edge, marker_size=marker, dictionary=dictionary, ids=tuple(ids),
                pen_length=number(f"{where}.pen_length", kw.get("pen_length", 0.12), lo=0, lo_open=True),
                pen_diameter=number(f"{where}.pen_diameter", kw.get("pen_diameter", 0.006), lo=0, lo_open=True),
                glue_offset=number(f"{where}.glue_offset", kw.get("glue_offset", 0.0003), lo=0),
                glue_rotation=number(f"{where}.glue_rotation", kw.get("glue_rotation", 1.0), lo=0),
                texture_px=number(f"{where}.texture_px", kw.get("texture_px", 300), lo=60, hi=2000, integer=True),
                glue_seed=number(f"{where}.glue_seed", kw.get("glue_seed", 0), lo=0, integer=True))


def add_pen(world: Any, name: str, T_world_body: np.ndarray, motions: list, where: str, **kw) -> int:
    """Add a pen body to ``world`` (a SimWorld); its true ``PenGeometry`` goes in ``Body.meta["pen"]``."""
    import pybullet as p

    unknown = set(kw) - PEN_KEYS - {"collision"}
    if unknown:
        raise ConfigError(f"{where}.{sorted(unknown)[0]}: unknown key of a pen body; valid: {', '.join(sorted(PEN_KEYS))}")
    cfg = parse_pen(kw, where)
    world._check_name(name)
    layout = dodecahedron_layout(cfg["edge"])
    rng = np.random.default_rng([world.seed, cfg["glue_seed"], 15])
    geometry = pen_geometry(layout, cfg["ids"], cfg["marker_size"], cfg["dictionary"], cfg["pen_length"],
                            glue_offset=cfg["glue_offset"], glue_rotation_deg=cfg["glue_rotation"], rng=rng)
    tex, uv = atlas(layout, geometry, cfg["texture_px"])
    obj = meshes.write_obj(world._tmp / f"{name}.obj", pen_mesh(layout, uv, cfg["pen_length"], cfg["pen_diameter"]),
                           world._write_material(name, tex))
    c = world.client
    vis = p.createVisualShape(p.GEOM_MESH, fileName=str(obj), meshScale=[1, 1, 1], specularColor=[0, 0, 0],
                              physicsClientId=c)
    T = np.asarray(T_world_body, dtype=float)
    pos = T[:3, 3].tolist()
    quat = Rotation.from_matrix(T[:3, :3]).as_quat().tolist()
    body = p.createMultiBody(0, -1, vis, pos, quat, physicsClientId=c)
    return world._register(name, body, "pen", T, motions, texture=tex,
                           meta={"pen": geometry, "layout": layout, "config": cfg})


# ---------------------------------------------------------------------------------------------- hand motions

@dataclass(frozen=True)
class HandMotion:
    """A smooth, seeded hand motion about a centre: slow drift (sum of sines, ``amplitude`` m) and a
    tumbling rotation (``turn_rate`` deg/s about a slowly precessing axis) that shows every face in turn.

    Called like the motions of ``surgapp.sim.motion``: ``T_world_body(t) = motion(t, T0)``; the result is
    placed about ``T0``'s origin.
    """

    amplitude: float
    turn_rate: float  # deg/s
    frequencies: np.ndarray  # (3, 3) drift frequencies per axis (Hz)
    phases: np.ndarray  # (3, 3)
    axis_phases: np.ndarray  # (3,)
    tremor: float = 0.0  # m, high-frequency jitter

    @classmethod
    def random(cls, rng: np.random.Generator, amplitude: float = 0.02, turn_rate: float = 60.0,
               tremor: float = 0.0) -> "HandMotion":
        return cls(amplitude, turn_rate, rng.uniform(0.05, 0.3, (3, 3)), rng.uniform(0, 2 * np.pi, (3, 3)),
                   rng.uniform(0, 2 * np.pi, 3), tremor)

    def __call__(self, t: float, T0: np.ndarray) -> np.ndarray:
        drift = self.amplitude / 3 * np.sin(2 * np.pi * self.frequencies * t + self.phases).sum(axis=1)
        drift += self.tremor * np.sin(2 * np.pi * np.array([7.1, 8.3, 9.7]) * t + self.phases[:, 0])
        w = 0.13
        axis = np.array([np.cos(w * t + self.axis_phases[0]) * np.cos(0.7 * w * t + self.axis_phases[1]),
                         np.sin(w * t + self.axis_phases[0]) * np.cos(0.7 * w * t + self.axis_phases[1]),
                         np.sin(0.7 * w * t + self.axis_phases[2])])
        axis /= np.linalg.norm(axis)
        R = Rotation.from_rotvec(axis * np.radians(self.turn_rate) * t).as_matrix()
        T = np.array(T0, dtype=float)
        T[:3, :3] = R @ T0[:3, :3]
        T[:3, 3] = T0[:3, 3] + drift
        return T


def views_facing(T_world_cam: np.ndarray, distance: float) -> np.ndarray:
    """A point ``distance`` (m) in front of the camera on its optical axis (where trials hold the pen)."""
    return T_world_cam[:3, 3] + distance * T_world_cam[:3, 2]



@dataclass(frozen=True)
class TurningMotion:
    """The object-calibration video: the pen spun about its own axis while tilted from ``tilt_range`` (deg)
    about the world axis ``tilt_axis``, so that every marker face passes the camera beside its neighbours.
    Starts at ``t0`` (s); ``T0``'s origin is where the pen is held."""

    spin_rate: float = 240.0  # deg/s about the pen's axis
    tilt_range: tuple[float, float] = (-25.0, 105.0)
    tilt_period: float = 3.0  # s
    tilt_axis: tuple[float, float, float] = (1.0, 0.0, 0.0)
    t0: float = 0.0

    def __call__(self, t: float, T0: np.ndarray) -> np.ndarray:
        t = t - self.t0
        lo, hi = np.radians(self.tilt_range)
        tilt = lo + (hi - lo) * (0.5 - 0.5 * np.cos(2 * np.pi * t / self.tilt_period))
        R = Rotation.from_rotvec(np.asarray(self.tilt_axis) * tilt).as_matrix() @ \
            Rotation.from_rotvec([0, 0, np.radians(self.spin_rate) * t]).as_matrix()
        T = np.array(T0, dtype=float)
        T[:3, :3] = R @ T0[:3, :3]
        return T


@dataclass(frozen=True)
class PivotMotion:
    """The pivot-calibration motion: the pen turned about its tip, held at ``T0``'s tip position, its axis on
    a cone of ``tilt`` (deg) about ``T0``'s pen axis, with a slow roll so that the faces change."""

    tip: tuple[float, float, float]  # the tip in the body frame (m)
    tilt: float = 25.0
    period: float = 2.0  # s per turn of the cone
    roll_rate: float = 40.0  # deg/s
    t0: float = 0.0

    def __call__(self, t: float, T0: np.ndarray) -> np.ndarray:
        t = t - self.t0
        tip = np.asarray(self.tip, dtype=float)
        pivot = T0[:3, :3] @ tip + T0[:3, 3]
        phi = 2 * np.pi * t / self.period
        axis = np.array([np.cos(phi), np.sin(phi), 0.0])
        R = T0[:3, :3] @ Rotation.from_rotvec(axis * np.radians(self.tilt)).as_matrix() @ \
            Rotation.from_rotvec([0, 0, np.radians(self.roll_rate) * t]).as_matrix()
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = pivot - R @ tip
        return T
