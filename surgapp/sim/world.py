"""The session's pybullet world: bodies, lights, scripted motions, ground truth, and pinhole rendering.

One ``SimWorld`` owns one pybullet DIRECT client, so several worlds in a process do not interfere.
It is kinematic: bodies move only by scripted motions, ``set_body_pose`` or the robots' joint
resets (``physics = true`` in ``[sim]`` adds gravity and ``stepSimulation``).  Every ``step``
publishes each body's ground-truth ``T_world_<name>`` into the registry.

Session-file ``[sim]`` table (lengths m, angles deg)::

    [sim]
    renderer = "auto"            # "auto" (EGL where it loads and is free, else TinyRenderer), "egl", "tiny"
    background = [0.35, 0.32, 0.30]   # RGB 0..1 behind everything (both renderers draw the same)
    shading = "ambient"          # "ambient": flat albedo (TinyRenderer) / lit from behind the target (EGL),
                                 # lights act in image space; "directional": the renderer shades with light 0
    [[sim.bodies]]
    name = "target"; kind = "target"; image = "skimage:ihc"; size = 0.12
    xyz = [0, 0, 0]; rpy = [0, 0, 0]
    motion = {kind = "sine", axis = [1, 0, 0], amplitude = 0.02, frequency = 0.5}
    [[sim.bodies]]
    name = "box"; kind = "primitive"; shape = "box"; size = [0.1, 0.1, 0.02]; colour = [0.8, 0.2, 0.2]
    [[sim.bodies]]
    name = "table"; kind = "urdf"; path = "table/table.urdf"      # pybullet_data-relative allowed
    [[sim.bodies]]
    name = "bone"; kind = "mesh"; path = "glenoid.obj"; texture = "skimage:brick"; scale = 0.001   # "obj" = "mesh"
    [[sim.lights]]               # or a single [sim.light]
    direction = [0.3, -0.5, 1]; colour = [1, 1, 1]; intensity = 1.0
    flicker = {amplitude = 0.2, frequency = 1.0}      # per-frame intensity change (optional)

Targets (``kind = "target"``): a planar textured quad (see ``surgapp.sim.textures`` for image
sources and the target frame: origin at the image centre, x right, y up, z out of the face).
Size it by ``size`` (image width, m, or [width, height]), ``marker_size`` (ArUco: the black
square's side) or ``square_size`` (ChArUco / chessboard square).  It is drawn from the front only.

EGL pitfalls handled here (see the comment above ``_take_egl``): the process has one EGL client, held
by one open world at a time; a world opened meanwhile renders with TinyRenderer under ``"auto"``.
Closed worlds' clients are reset and reused, never disconnected.
"""

from __future__ import annotations

import itertools
import logging
import pkgutil
import shutil
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pybullet as p
import pybullet_data
from scipy.spatial.transform import Rotation

from surgapp.session.clock import SimClock
from surgapp.session.workers import make_temp_dir
from surgapp.errors import ConfigError
from surgapp.validation import nearest
from surgapp.sim import meshes, needle, pen, projection, tracked
from surgapp.sim.motion import apply_motions, parse_motion
from surgapp.sim.params import boolean, number, vector
from surgapp.sim.textures import Texture, make_texture

_WORLD_KEYS = {"renderer", "background", "shading", "physics", "gravity", "bodies", "lights", "light", "near", "far"}
_BODY_COMMON = {"name", "kind", "xyz", "rpy", "motion", "collision"}
_BODY_KEYS = {
    "urdf": _BODY_COMMON | {"path", "scale", "fixed"},
    "primitive": _BODY_COMMON | {"shape", "size", "colour", "mass"},
    "mesh": _BODY_COMMON | {"path", "scale", "texture", "colour"},
    "target": _BODY_COMMON | {"image", "size", "marker_size", "square_size"},
    "pen": _BODY_COMMON | pen.PEN_KEYS,  # a DodecaPen (surgapp.sim.pen)
    **{kind: _BODY_COMMON | keys for kind, keys in needle.BODY_KEYS.items()},  # needle, organ (sim/needle.py)
    **{kind: _BODY_COMMON | keys for kind, keys in tracked.BODY_KEYS.items()},  # tracked_board, holder (sim/tracked.py)
}
_SHAPES = ("box", "sphere", "cylinder", "capsule", "plane")
_LIGHT_KEYS = {"direction", "colour", "intensity", "ambient", "diffuse", "specular", "flicker"}


# ---------------------------------------------------------------------------------------------- helpers

def pose_T(xyz=(0.0, 0.0, 0.0), rpy_deg=(0.0, 0.0, 0.0)) -> np.ndarray:
    """4x4 from a position (m) and extrinsic roll/pitch/yaw about x, y, z (degrees) - the file-edge form."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", rpy_deg, degrees=True).as_matrix()
    T[:3, 3] = xyz
    return T


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """``T_world_cam`` (OpenCV convention: z forward, x right, y down) of a camera at ``eye`` looking at ``target``."""
    eye, target, up = (np.asarray(v, dtype=float) for v in (eye, target, up))
    z = target - eye
    if np.linalg.norm(z) == 0:
        raise ValueError("look_at: eye and target coincide")
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:  # looking along up: pick any perpendicular
        x = np.cross(z, [1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, np.cross(z, x), z])
    T[:3, 3] = eye
    return T


def mount_pose(p: dict, key: str) -> np.ndarray:
    """``T_<mount>_<frame>`` from ``xyz`` and ``rpy`` (deg) or ``look_at`` (shared by the sim camera and tracker)."""
    xyz = vector(f"{key}.xyz", p.get("xyz", [0, 0, 0]), 3)
    if "look_at" in p:
        if "rpy" in p:
            raise ConfigError(f"{key}: give rpy or look_at, not both")
        target = vector(f"{key}.look_at", p["look_at"], 3)
        if np.allclose(target, xyz):
            raise ConfigError(f"{key}.look_at: the point looked at must differ from xyz, got {p['look_at']!r}")
        return look_at(xyz, target)
    return pose_T(xyz, vector(f"{key}.rpy", p.get("rpy", [0, 0, 0]), 3))


def _pq(T: np.ndarray) -> tuple[list[float], list[float]]:
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4):
        raise ValueError(f"expected a 4x4 pose, got shape {T.shape}")
    return T[:3, 3].tolist(), Rotation.from_matrix(T[:3, :3]).as_quat().tolist()


def _T(pos, quat) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(quat).as_matrix()
    T[:3, 3] = pos
    return T


def _vec(value, n: int, where: str, *, positive: bool = False) -> np.ndarray:
    return vector(where, value, n, positive=positive)


def _check_keys(table: dict, valid: set[str], where: str) -> None:
    for k in table:
        if k not in valid:
            raise ConfigError(f"{where}.{k}: unknown key{nearest(k, sorted(valid))}; valid: {', '.join(sorted(valid))}")


# ---------------------------------------------------------------------------------------------- client pool

# pybullet's EGL plugin is fragile with several clients in one process (measured here, pybullet 3.2.7):
# textures given through OBJ materials are process-global, so a second EGL client's texture replaces the
# first's; disconnecting one EGL client breaks the others; after resetSimulation, loadTexture ids map to
# stale images.  Each EGL client also costs ~280 MB and ~2 s.  So the process has at most ONE EGL client,
# used by one open world at a time (a world opened while it is busy renders with TinyRenderer under
# "auto"; "egl" is refused with the reason).  Closed worlds' clients are reset and pooled, never
# disconnected (recycled client ids upset EGL); the EGL client must pass a probe render before reuse;
# textures go through uniquely named OBJ materials, never loadTexture.
_EGL_LOADS: bool | None = None
_EGL_FREE: list[int] = []  # the EGL client when no world holds it
_EGL_BUSY = False
_TINY_POOL: list[int] = []
_RETIRED: list[int] = []
_POOL_LOCK = threading.Lock()
_PROBE_DIR: Path | None = None
_PROBE_COUNT = itertools.count()


def _egl_path() -> str | None:
    loader = pkgutil.get_loader("eglRenderer")
    return loader.get_filename() if loader is not None else None


def _probe_ok(client: int) -> bool:
    """Does this (reset) EGL client still draw a freshly textured OBJ quad?  Leaves the client reset."""
    global _PROBE_DIR
    if _PROBE_DIR is None:
        _PROBE_DIR = make_temp_dir("sim-probe")
    n = next(_PROBE_COUNT)  # unique names: the plugin may cache files by name
    png, mtl, obj = (_PROBE_DIR / f"probe{n}.{ext}" for ext in ("png", "mtl", "obj"))
    cv2.imwrite(str(png), np.full((4, 4, 3), (0, 0, 255), np.uint8))
    mtl.write_text(f"newmtl surgapp\nKd 1 1 1\nmap_Kd {png.name}\n")
    meshes.write_obj(obj, meshes.quad(1.0, 1.0), mtl.name)
    vis = p.createVisualShape(p.GEOM_MESH, fileName=str(obj), physicsClientId=client)
    p.createMultiBody(0, -1, vis, [0, 0, 0], physicsClientId=client)
    K = np.array([[8.0, 0, 7.5], [0, 8.0, 7.5], [0, 0, 1]])
    V = projection.view_matrix(look_at([0.0, 0.0, 1.0], [0.0, 0.0, 0.0]))
    P = projection.projection_matrix(K, 16, 16)
    _, _, rgba, _, seg = p.getCameraImage(16, 16, projection.to_gl(V), projection.to_gl(P),
                                          renderer=p.ER_BULLET_HARDWARE_OPENGL, physicsClientId=client)
    rgb = np.asarray(rgba, np.uint8).reshape(16, 16, 4)[:, :, :3].astype(int)
    p.resetSimulation(physicsClientId=client)
    for f in (png, mtl, obj):
        f.unlink(missing_ok=True)
    centre = rgb[6:10, 6:10]
    return bool((np.asarray(seg).reshape(16, 16)[6:10, 6:10] == 0).all() and (centre[..., 0] > centre[..., 1] + 40).all())


def _take_egl() -> int | None:
    """The EGL client if free (created on first use, probed on reuse), else None.  Caller holds _POOL_LOCK."""
    global _EGL_LOADS, _EGL_BUSY
    if _EGL_BUSY or _EGL_LOADS is False:
        return None
    while _EGL_FREE:
        client = _EGL_FREE.pop()
        if _probe_ok(client):
            _EGL_BUSY = True
            return client
        _RETIRED.append(client)  # broken: never used again (disconnecting it could break EGL)
    client = _TINY_POOL.pop() if _TINY_POOL else p.connect(p.DIRECT)
    path = _egl_path()
    if path is None or p.loadPlugin(path, "_eglRendererPlugin", physicsClientId=client) < 0:
        _EGL_LOADS = False
        _TINY_POOL.append(client)
        return None
    _EGL_LOADS, _EGL_BUSY = True, True
    return client


def _acquire_client(want_egl: bool | None) -> tuple[int, bool]:
    """A clean DIRECT client: (client id, EGL loaded).  ``want_egl`` None = EGL if it loads and is free."""
    with _POOL_LOCK:
        if want_egl is not False:
            client = _take_egl()
            if client is not None:
                return client, True
            if want_egl is None and _EGL_LOADS:
                logging.getLogger(__name__).warning(
                    "another open SimWorld holds the EGL renderer: this world renders with TinyRenderer "
                    "(slower; ~0.3 px instead of ~0.07 px corner accuracy); close idle worlds to avoid this")
            if want_egl:
                why = ("pybullet's EGL renderer plugin does not load here" if _EGL_LOADS is False else
                       "another open SimWorld in this process holds the EGL renderer (pybullet's EGL plugin "
                       "mixes up textures between clients); close it first")
                raise ConfigError(f"sim.renderer = 'egl': {why}; or use renderer = 'auto' or 'tiny'")
        return (_TINY_POOL.pop() if _TINY_POOL else p.connect(p.DIRECT)), False


def _release_client(client: int, egl: bool) -> None:
    """Reset a closed world's client and pool it for the next world."""
    global _EGL_BUSY
    p.resetSimulation(physicsClientId=client)
    with _POOL_LOCK:
        if egl:
            _EGL_FREE.append(client)
            _EGL_BUSY = False
        else:
            _TINY_POOL.append(client)


# ---------------------------------------------------------------------------------------------- data

@dataclass
class Body:
    name: str
    id: int
    kind: str
    T0: np.ndarray
    motions: list = field(default_factory=list)
    texture: Texture | None = None
    size_m: tuple[float, float] | None = None  # targets: (width, height)
    # T_link_inertial: pybullet's base pose is the base link's inertial frame (centre of mass), not its
    # URDF origin; this maps between them (identity for bodies built with createMultiBody here)
    T_link_inertial: np.ndarray = field(default_factory=lambda: np.eye(4))
    meta: dict = field(default_factory=dict)  # kind-specific truth (a pen's PenGeometry)


@dataclass
class Light:
    """A directional light.  TinyRenderer shades with the first light; colour x intensity is an image gain."""

    direction: np.ndarray = field(default_factory=lambda: np.array([0.3, -0.5, 1.0]))
    colour: np.ndarray = field(default_factory=lambda: np.ones(3))
    intensity: float = 1.0
    ambient: float = 0.6
    diffuse: float = 0.35
    specular: float = 0.05
    flicker_amplitude: float = 0.0
    flicker_frequency: float = 0.0

    def gain(self, t: float) -> np.ndarray:
        f = 1.0 + self.flicker_amplitude * np.sin(2 * np.pi * self.flicker_frequency * t)
        return self.colour * self.intensity * f


@dataclass(frozen=True)
class Rendered:
    """One render: BGR uint8 image, metric depth (m, along the camera z axis), body-id segmentation."""

    bgr: np.ndarray
    depth: np.ndarray | None  # None when not asked for
    segmentation: np.ndarray | None  # int32 body ids, -1 = background (None when not asked for)


# ---------------------------------------------------------------------------------------------- world

class SimWorld:
    """One seeded pybullet world.  ``client`` is its pybullet client id (pass as ``physicsClientId``)."""

    def __init__(self, *, seed: int = 0, frames: Any = None, clock: SimClock | None = None,
                 renderer: str = "auto", background=(0.35, 0.32, 0.30), shading: str = "ambient",
                 physics: bool = False, gravity=(0.0, 0.0, -9.81), near: float = 0.01, far: float = 10.0) -> None:
        if renderer not in ("auto", "egl", "tiny"):
            raise ConfigError(f"sim.renderer: unknown renderer {renderer!r}{nearest(renderer, ['auto', 'egl', 'tiny'])}; "
                              "valid: auto, egl, tiny")
        if shading not in ("ambient", "directional"):
            raise ConfigError(f"sim.shading: unknown {shading!r}{nearest(shading, ['ambient', 'directional'])}; "
                              "valid: ambient, directional")
        self.seed = int(seed)
        self.rng = np.random.default_rng(self.seed)
        self.frames = frames
        self.clock = clock if clock is not None else SimClock()
        self.client, self.egl = _acquire_client({"auto": None, "egl": True, "tiny": False}[renderer])
        self.renderer = "egl" if self.egl else "tiny"
        self.background = np.clip(np.asarray(background, dtype=float), 0, 1)
        self.shading = shading
        self.physics = bool(physics)
        self.near, self.far = float(near), float(far)
        self.lights: list[Light] = [Light()]
        self._bodies: dict[str, Body] = {}
        self._by_id: dict[int, str] = {}
        self._tmp = make_temp_dir("sim")
        self._closed = False
        self._published: tuple | None = None
        self._moves = 0  # counts set_body_pose calls (ground truth changed outside step)
        self._lock = threading.RLock()
        p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=self.client)
        p.setGravity(*(gravity if physics else (0, 0, 0)), physicsClientId=self.client)

    # ------------------------------------------------------------------ construction

    @classmethod
    def empty(cls, seed: int = 0, **kw) -> "SimWorld":
        """An empty world with its own SimClock and no registry (for tests)."""
        return cls(seed=seed, **kw)

    @classmethod
    def from_config(cls, table: dict | None, *, seed: int = 0, frames: Any = None,
                    clock: SimClock | None = None) -> "SimWorld":
        """Build the world from a session's ``[sim]`` table (None = empty world); ConfigError naming the key."""
        table = dict(table or {})
        _check_keys(table, _WORLD_KEYS, "sim")
        kw: dict[str, Any] = {}
        for k in ("renderer", "shading"):
            if k in table:
                if not isinstance(table[k], str):
                    raise ConfigError(f"sim.{k}: expected a name like \"auto\", got {table[k]!r}")
                kw[k] = table[k]
        if "background" in table:
            kw["background"] = vector("sim.background", table["background"], 3, lo=0, hi=1)
        if "physics" in table:
            kw["physics"] = boolean("sim.physics", table["physics"])
        if "gravity" in table:
            kw["gravity"] = tuple(_vec(table["gravity"], 3, "sim.gravity"))
        kw["near"] = number("sim.near", table.get("near", 0.01), lo=0, lo_open=True)
        kw["far"] = number("sim.far", table.get("far", 10.0), lo=kw["near"], lo_open=True)
        world = cls(seed=seed, frames=frames, clock=clock, **kw)
        try:
            lights = table.get("lights", [])
            if "light" in table:
                lights = [table["light"]] + list(lights)
            if lights:
                if not isinstance(lights, list):
                    raise ConfigError("sim.lights: expected an array of tables ([[sim.lights]])")
                world.lights = [_parse_light(l, f"sim.lights[{i}]") for i, l in enumerate(lights)]
            bodies = table.get("bodies", [])
            if not isinstance(bodies, list):
                raise ConfigError("sim.bodies: expected an array of tables ([[sim.bodies]])")
            for i, b in enumerate(bodies):
                world._add_from_table(b, f"sim.bodies[{i}]")
            world.publish()
        except Exception:
            world.close()
            raise
        return world

    def _add_from_table(self, b: Any, where: str) -> None:
        if not isinstance(b, dict):
            raise ConfigError(f"{where}: expected a table with name, kind, ...")
        kind = b.get("kind")
        kind = "mesh" if kind == "obj" else kind
        if kind not in _BODY_KEYS:
            raise ConfigError(f"{where}.kind: unknown body kind {kind!r}{nearest(str(kind), list(_BODY_KEYS))}; "
                              f"valid: {', '.join(_BODY_KEYS)}")
        _check_keys(b, _BODY_KEYS[kind], where)
        name = b.get("name")
        if not isinstance(name, str) or not name:
            raise ConfigError(f"{where}.name: every body needs a name (its registry frame)")
        T = pose_T(_vec(b.get("xyz", [0, 0, 0]), 3, f"{where}.xyz"), _vec(b.get("rpy", [0, 0, 0]), 3, f"{where}.rpy"))
        motions = parse_motion(b.get("motion"), f"{where}.motion")
        args = {k: v for k, v in b.items() if k not in ("name", "kind", "xyz", "rpy", "motion")}
        for k in ("collision", "fixed"):
            if k in args:
                args[k] = boolean(f"{where}.{k}", args[k])
        if "mass" in args:
            args["mass"] = number(f"{where}.mass", args["mass"], lo=0)
        if "scale" in args and kind == "urdf":
            args["scale"] = number(f"{where}.scale", args["scale"], lo=0, lo_open=True)
        for k in ("path", "shape"):
            if k in args and not isinstance(args[k], str):
                raise ConfigError(f"{where}.{k}: expected a string, got {args[k]!r}")
        try:
            self.add_body(kind, name, T, motion=motions, where=where, **args)
        except (TypeError, ValueError) as e:
            raise ConfigError(f"{where}: {e}") from None

    def add_body(self, kind: str, name: str, T_world_body: np.ndarray | None = None, *,
                 motion: Any = None, where: str | None = None, **kw) -> int:
        """Add a body of ``kind`` (urdf, primitive, mesh, target) with the ``[[sim.bodies]]`` keys; its id."""
        where = where or f"body {name!r}"
        T = np.eye(4) if T_world_body is None else np.asarray(T_world_body, dtype=float)
        motions = motion if isinstance(motion, list) and all(callable(m) for m in motion) else \
            parse_motion(motion, f"{where}.motion")
        if kind == "urdf":
            if "path" not in kw:
                raise ConfigError(f"{where}.path: a urdf body needs a path")
            return self.load_urdf(kw["path"], T, name, motion=motions, useFixedBase=bool(kw.get("fixed", True)),
                                  globalScaling=float(kw.get("scale", 1.0)))
        if kind == "primitive":
            return self.add_primitive(name, kw.get("shape", "box"), kw.get("size", 0.05), T,
                                      colour=kw.get("colour", (0.7, 0.7, 0.7)), mass=float(kw.get("mass", 0.0)),
                                      collision=bool(kw.get("collision", True)), motion=motions, where=where)
        if kind == "mesh":
            if "path" not in kw:
                raise ConfigError(f"{where}.path: a mesh body needs a path to an OBJ file")
            return self.add_mesh(name, kw["path"], T, scale=kw.get("scale", 1.0), texture=kw.get("texture"),
                                 colour=kw.get("colour", (1, 1, 1)), collision=bool(kw.get("collision", True)),
                                 motion=motions, where=where)
        if kind == "target":
            if "image" not in kw:
                raise ConfigError(f"{where}.image: a target needs an image source (path, 'skimage:ihc', "
                                  "'aruco:DICT_4X4_50:0', 'charuco:7x5:DICT_4X4_50', 'chessboard:9x6')")
            tex = make_texture(kw["image"])
            width = target_width(tex, size=kw.get("size"), marker_size=kw.get("marker_size"),
                                 square_size=kw.get("square_size"), where=where)
            return self.add_textured_plane(tex, width, T, name, collision=bool(kw.get("collision", True)),
                                           motion=motions)
        if kind == "pen":
            return pen.add_pen(self, name, T, motions, where, **kw)
        if kind in needle.BODY_KEYS:
            return needle.add_body(self, kind, name, T, motions, where, **kw)
        if kind in tracked.BODY_KEYS:
            return tracked.add_body(self, kind, name, T, motions, where, **kw)
        raise ConfigError(f"{where}.kind: unknown body kind {kind!r}{nearest(kind, list(_BODY_KEYS))}")

    def _register(self, name: str, body_id: int, kind: str, T: np.ndarray, motions: list, **extra) -> int:
        if name in self._bodies:
            p.removeBody(body_id, physicsClientId=self.client)
            raise ConfigError(f"body name {name!r} is used twice; every body needs a unique name")
        d = p.getDynamicsInfo(body_id, -1, physicsClientId=self.client)
        self._bodies[name] = Body(name, body_id, kind, np.array(T, dtype=float), list(motions), **extra,
                                  T_link_inertial=_T(d[3], d[4]))
        self._by_id[body_id] = name
        if motions:
            self.set_body_pose(name, apply_motions(motions, self.clock(), self._bodies[name].T0), _keep_T0=True)
        return body_id

    def _check_name(self, name: str) -> None:
        if not isinstance(name, str) or not name or name == "world":
            raise ConfigError(f"body name {name!r}: give a non-empty name other than 'world'")
        if name in self._bodies:
            raise ConfigError(f"body name {name!r} is used twice; every body needs a unique name")

    def load_urdf(self, path: str, T_world_base: np.ndarray | None = None, name: str | None = None,
                  *, motion: list | None = None, **kw) -> int:
        """Load a URDF (absolute, or relative to pybullet_data) at ``T_world_base``; its body id.

        Extra keywords go to ``p.loadURDF`` (``useFixedBase`` defaults to True, ``flags``, ``globalScaling``).
        """
        name = name or Path(path).stem
        self._check_name(name)
        T = np.eye(4) if T_world_base is None else np.asarray(T_world_base, dtype=float)
        full = Path(path) if Path(path).is_absolute() else Path(pybullet_data.getDataPath()) / path
        if not Path(path).is_file() and not full.is_file():
            raise ConfigError(f"urdf {path!r}: file not found (absolute, relative to the working directory, "
                              f"or relative to pybullet_data at {pybullet_data.getDataPath()})")
        pos, quat = _pq(T)
        kw.setdefault("useFixedBase", True)
        try:
            body = p.loadURDF(str(path if Path(path).is_file() else full), pos, quat,
                              physicsClientId=self.client, **kw)
        except p.error as e:
            raise ConfigError(f"urdf {path!r}: pybullet cannot load it ({e})") from None
        return self._register(name, body, "urdf", T, motion or [])

    def add_primitive(self, name: str, shape: str, size: Any, T_world_body: np.ndarray | None = None, *,
                      colour=(0.7, 0.7, 0.7), mass: float = 0.0, collision: bool = True,
                      motion: list | None = None, where: str | None = None) -> int:
        """A box (size = [x, y, z] full extents), sphere (size = diameter), cylinder/capsule
        (size = [diameter, length]) or plane (size = [x, y], a 1 mm thick box whose top face is z = 0)."""
        where = where or f"body {name!r}"
        self._check_name(name)
        if shape not in _SHAPES:
            raise ConfigError(f"{where}.shape: unknown shape {shape!r}{nearest(str(shape), list(_SHAPES))}; "
                              f"valid: {', '.join(_SHAPES)}")
        rgba = _colour(colour, f"{where}.colour")
        c = self.client
        col_frame = [0.0, 0.0, 0.0]
        if shape in ("box", "plane"):
            n = 3 if shape == "box" else 2
            ext = _size(size, n, f"{where}.size")
            if shape == "plane":
                mesh = meshes.quad(ext[0], ext[1])
                ext, col_frame = np.array([ext[0], ext[1], 0.001]), [0.0, 0.0, -0.0005]
            else:
                mesh = meshes.box(ext)
            col_kw = dict(shapeType=p.GEOM_BOX, halfExtents=(ext / 2).tolist())
        elif shape == "sphere":
            d = float(_size(size, 1, f"{where}.size")[0])  # the diameter
            mesh = meshes.sphere(d / 2)
            col_kw = dict(shapeType=p.GEOM_SPHERE, radius=d / 2)
        else:
            d, length = _vec(size, 2, f"{where}.size", positive=True)
            mesh = meshes.cylinder(d / 2, length) if shape == "cylinder" else meshes.capsule(d / 2, length)
            col_kw = dict(shapeType=p.GEOM_CYLINDER if shape == "cylinder" else p.GEOM_CAPSULE, radius=d / 2,
                          height=float(length))
        colour_img = np.full((4, 4, 3), np.round(np.asarray(rgba[:3]) * 255), dtype=np.uint8)
        obj = meshes.write_obj(self._tmp / f"{name}.obj", mesh,
                               self._write_material(name, make_texture(colour_img)))
        vis = p.createVisualShape(p.GEOM_MESH, fileName=str(obj), meshScale=[1, 1, 1], specularColor=[0, 0, 0],
                                  physicsClientId=c)
        col = p.createCollisionShape(collisionFramePosition=col_frame, physicsClientId=c, **col_kw) if collision else -1
        T = np.eye(4) if T_world_body is None else np.asarray(T_world_body, dtype=float)
        pos, quat = _pq(T)
        body = p.createMultiBody(mass, col, vis, pos, quat, physicsClientId=c)
        return self._register(name, body, "primitive", T, motion or [])

    def add_mesh(self, name: str, path: str, T_world_body: np.ndarray | None = None, *, scale: Any = 1.0,
                 texture: Any = None, colour=(1, 1, 1), collision: bool = True, motion: list | None = None,
                 where: str | None = None) -> int:
        """An OBJ mesh (with UVs for a texture; ``texture`` is any texture source), scaled per axis."""
        where = where or f"body {name!r}"
        self._check_name(name)
        if not Path(path).is_file():
            raise ConfigError(f"{where}.path: mesh file {path!r} not found")
        if Path(path).suffix.lower() != ".obj":
            raise ConfigError(f"{where}.path: only OBJ meshes are supported (EGL crashes on others), got {path!r}")
        s = _size(scale, 3, f"{where}.scale").tolist()
        c = self.client
        tex = make_texture(texture) if texture is not None else None
        vis_path = self._textured_obj_copy(path, name, tex) if tex is not None else Path(path)
        vis = p.createVisualShape(p.GEOM_MESH, fileName=str(vis_path), meshScale=s, rgbaColor=list(_colour(colour, where)),
                                  specularColor=[0, 0, 0], physicsClientId=c)
        col = p.createCollisionShape(p.GEOM_MESH, fileName=str(path), meshScale=s, physicsClientId=c) if collision else -1
        T = np.eye(4) if T_world_body is None else np.asarray(T_world_body, dtype=float)
        pos, quat = _pq(T)
        body = p.createMultiBody(0, col, vis, pos, quat, physicsClientId=c)
        return self._register(name, body, "mesh", T, motion or [], texture=tex)

    def _write_material(self, name: str, tex: Texture) -> str:
        """A uniquely named PNG + .mtl (material ``surgapp``) in this world's folder; the .mtl file name."""
        png = self._tmp / f"{name}.png"
        cv2.imwrite(str(png), cv2.cvtColor(tex.image, cv2.COLOR_RGB2BGR))
        mtl = self._tmp / f"{name}.mtl"
        mtl.write_text(f"newmtl surgapp\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nd 1\nillum 1\nmap_Kd {png.name}\n")
        return mtl.name

    def _textured_obj_copy(self, path: str, name: str, tex: Texture) -> Path:
        """A copy of a user's OBJ that uses our texture material (its own materials are dropped)."""
        lines = [ln for ln in Path(path).read_text(errors="replace").splitlines()
                 if not ln.startswith(("mtllib", "usemtl"))]
        out = self._tmp / f"{name}.obj"
        out.write_text(f"mtllib {self._write_material(name, tex)}\nusemtl surgapp\n" + "\n".join(lines) + "\n")
        return out

    def add_textured_plane(self, image: Any, size_m: float | tuple[float, float], T_world_target: np.ndarray | None,
                           name: str, *, collision: bool = True, motion: list | None = None) -> int:
        """A planar target showing ``image`` (a Texture, an RGB array or a texture source string).

        ``size_m``: the image width (m), or (width, height).  The quad is an OBJ file (EGL cannot
        draw procedural meshes); its face is z = 0 of the target frame, facing +z.
        """
        self._check_name(name)
        tex = image if isinstance(image, Texture) else make_texture(image)
        w_px, h_px = tex.size_px
        if np.isscalar(size_m):
            w, h = float(size_m), float(size_m) * h_px / w_px
        else:
            w, h = (float(v) for v in size_m)
        if not (w > 0 and h > 0):
            raise ConfigError(f"target {name!r}: size must be positive, got {size_m!r}")
        obj = meshes.write_obj(self._tmp / f"{name}.obj", meshes.quad(w, h), self._write_material(name, tex))
        c = self.client
        vis = p.createVisualShape(p.GEOM_MESH, fileName=str(obj), meshScale=[1, 1, 1], specularColor=[0, 0, 0],
                                  physicsClientId=c)
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=[w / 2, h / 2, 0.0005],
                                     collisionFramePosition=[0, 0, -0.0005], physicsClientId=c) if collision else -1
        T = np.eye(4) if T_world_target is None else np.asarray(T_world_target, dtype=float)
        pos, quat = _pq(T)
        body = p.createMultiBody(0, col, vis, pos, quat, physicsClientId=c)
        return self._register(name, body, "target", T, motion or [], texture=tex, size_m=(w, h))

    # ------------------------------------------------------------------ poses and time

    def bodies(self) -> list[str]:
        return list(self._bodies)

    def body(self, name: str) -> Body:
        """The Body record (id, kind, texture, size) of ``name``; ConfigError with the nearest name."""
        try:
            return self._bodies[name]
        except KeyError:
            raise ConfigError(f"no body {name!r} in the sim world{nearest(name, list(self._bodies))}; "
                              f"bodies: {', '.join(self._bodies) or 'none'}") from None

    def body_id(self, name: str) -> int:
        return self.body(name).id

    def body_name(self, body_id: int) -> str | None:
        return self._by_id.get(int(body_id))

    def body_pose(self, name: str) -> np.ndarray:
        """Ground truth ``T_world_<name>`` (the body's base frame: a URDF's root-link origin) now."""
        b = self.body(name)
        pos, quat = p.getBasePositionAndOrientation(b.id, physicsClientId=self.client)
        return _T(pos, quat) @ np.linalg.inv(b.T_link_inertial)

    def _reset_base(self, b: Body, T_world_body: np.ndarray) -> None:
        """Place ``b``'s base frame at ``T_world_body`` (pybullet places the inertial frame: convert)."""
        T = np.asarray(T_world_body, dtype=float)
        if T.shape != (4, 4):
            raise ValueError(f"body {b.name!r}: expected a 4x4 pose, got shape {T.shape}")
        pos, quat = _pq(T @ b.T_link_inertial)
        p.resetBasePositionAndOrientation(b.id, pos, quat, physicsClientId=self.client)

    def set_body_pose(self, name: str, T_world_body: np.ndarray, *, _keep_T0: bool = False) -> None:
        """Teleport a body; a body with a scripted motion keeps moving from here at the next ``step``."""
        b = self.body(name)
        self._reset_base(b, T_world_body)
        self._moves += 1
        if not _keep_T0:
            b.T0 = np.array(T_world_body, dtype=float)
            if b.motions:  # restart the motion about the new pose at the current time
                b.motions = list(b.motions)

    def step(self, dt: float = 0.0) -> float:
        """Advance the clock by ``dt`` (s), move scripted bodies, step physics if enabled, publish poses."""
        with self._lock:
            t = self.clock.advance(dt) if dt > 0 else self.clock()
            self._apply_motions(t)
            if self.physics and dt > 0:
                p.setTimeStep(dt, physicsClientId=self.client)
                p.stepSimulation(physicsClientId=self.client)
            self.publish(t)
            return t

    def _apply_motions(self, t: float) -> None:
        for b in self._bodies.values():
            if b.motions:
                self._reset_base(b, apply_motions(b.motions, t, b.T0))

    def sync(self) -> None:
        """Bring scripted bodies to the clock's current time (devices call this before observing)."""
        with self._lock:
            self._apply_motions(self.clock())

    def publish(self, stamp: float | None = None, *, force: bool = True) -> None:
        """Write every body's ground truth ``T_world_<name>`` into the registry (if the world has one).

        ``force=False`` skips it when this stamp was already published and no body was added or moved."""
        if self.frames is None:
            return
        stamp = self.clock() if stamp is None else stamp
        if not force and self._published == (stamp, len(self._bodies), self._moves):
            return
        for name in self._bodies:
            self.frames.set("world", name, self.body_pose(name), stamp=stamp, source="sim")
        self._published = (stamp, len(self._bodies), self._moves)

    # ------------------------------------------------------------------ queries

    def ray_test(self, a, b, *, ignore: tuple[str, ...] | set[str] = ()) -> str | None:
        """Name of the first body hit on the segment a -> b (world, m), skipping ``ignore``; None if clear.

        Unnamed bodies (no registry name) count as hits too and are reported as ``"body<id>"``.
        """
        a, b = [float(v) for v in np.asarray(a, dtype=float)], [float(v) for v in np.asarray(b, dtype=float)]
        hits = []
        for n in range(64):  # reportHitNumber = n returns the n-th of all hits (unordered)
            body, _, frac = p.rayTestBatch([a], [b], reportHitNumber=n, physicsClientId=self.client)[0][:3]
            if body < 0:
                break
            hits.append((frac, body))
        for _, body in sorted(hits):
            name = self._by_id.get(body, f"body{body}")
            if name not in ignore:
                return name
        return None

    # ------------------------------------------------------------------ lighting and rendering

    def set_light(self, index: int = 0, **changes) -> None:
        """Change a light between frames (direction, colour, intensity, ambient, diffuse, specular)."""
        light = self.lights[index]
        for k, v in changes.items():
            if k in ("direction", "colour"):
                v = np.asarray(v, dtype=float)
            if not hasattr(light, k):
                raise ConfigError(f"light.{k}: unknown{nearest(k, sorted(_LIGHT_KEYS))}")
            setattr(light, k, v)

    def _egl_light(self, T_world_cam: np.ndarray) -> list[float]:
        """EGL's light in "ambient" shading: from behind the planar target nearest the optical axis, else
        from below.  EGL ignores light coefficients and draws shadow acne and shading steps on surfaces lit
        at an angle; an OBJ surface lit from behind gets ambient light only and renders flat."""
        c, z = T_world_cam[:3, 3], T_world_cam[:3, 2]
        best, direction = np.inf, np.array([0.0, 0.0, -1.0])
        for b in self._bodies.values():
            if b.kind != "target":
                continue
            T = self.body_pose(b.name)
            v = T[:3, 3] - c
            depth = float(v @ z)
            if depth <= 0:
                continue
            off_axis = np.linalg.norm(v - depth * z) / depth
            if off_axis < best:
                best, direction = off_axis, -T[:3, 2]
        return (direction / np.linalg.norm(direction)).tolist()

    def render_full(self, T_world_cam: np.ndarray, K: np.ndarray, size: tuple[int, int], *,
                    renderer: str = "auto", near: float | None = None, far: float | None = None,
                    segmentation: bool = True, depth: bool = True) -> Rendered:
        """Render exactly the pinhole ``K`` at ``size`` = (width, height) from the OpenCV-convention
        camera pose ``T_world_cam``: BGR image and, when asked, metric depth (inf = nothing) and
        segmentation (body ids, -1 = background; costs a second pass on EGL)."""
        if renderer not in ("auto", self.renderer):
            raise ConfigError(f"render(renderer={renderer!r}): this world renders with {self.renderer!r} "
                              f"(the EGL plugin replaces TinyRenderer on its client); create a world with "
                              f"renderer = {renderer!r} instead")
        width, height = int(size[0]), int(size[1])
        if width <= 0 or height <= 0:
            raise ConfigError(f"render size must be positive (width, height), got {size!r}")
        T_world_cam = np.asarray(T_world_cam, dtype=float)
        near = self.near if near is None else float(near)
        far = self.far if far is None else float(far)
        P = projection.projection_matrix(K, width, height, near, far, projection.RENDERER_OFFSETS[self.renderer])
        V = projection.view_matrix(T_world_cam)
        light = self.lights[0]
        flags = 0 if segmentation else p.ER_NO_SEGMENTATION_MASK
        if self.renderer == "tiny":
            flat = self.shading == "ambient"
            kw = dict(lightDirection=(light.direction / np.linalg.norm(light.direction)).tolist(),
                      lightColor=[1.0, 1.0, 1.0], lightAmbientCoeff=1.0 if flat else float(light.ambient),
                      lightDiffuseCoeff=0.0 if flat else float(light.diffuse),
                      lightSpecularCoeff=0.0 if flat else float(light.specular),
                      shadow=0, renderer=p.ER_TINY_RENDERER)
        else:
            direction = (light.direction / np.linalg.norm(light.direction)).tolist() \
                if self.shading == "directional" else self._egl_light(T_world_cam)
            kw = dict(lightDirection=direction, renderer=p.ER_BULLET_HARDWARE_OPENGL)
        with self._lock:
            if self.renderer == "egl" and (width > _EGL_WINDOW[0] or height > _EGL_WINDOW[1]):
                rgb, zbuf, seg = self._render_tiles(K, width, height, V, near, far, flags, kw)
            else:
                _, _, rgba, zbuffer, seg = p.getCameraImage(width, height, projection.to_gl(V), projection.to_gl(P),
                                                          flags=flags, physicsClientId=self.client, **kw)
                rgb = np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[:, :, :3]
                zbuf = np.asarray(zbuffer, dtype=np.float32).reshape(height, width)
        background = zbuf >= 1.0
        gain = sum(l.gain(self.clock()) for l in self.lights)
        if self.renderer == "egl" and self.shading == "ambient":
            gain = gain * _EGL_AMBIENT_GAIN
        bgr = np.ascontiguousarray(rgb[:, :, ::-1])
        if not np.allclose(gain, 1):
            bgr = cv2.transform(bgr, np.diag(np.asarray(gain, dtype=np.float32)[::-1]))  # saturating per-channel gain
        bgr[background] = (self.background[::-1] * 255).round().astype(np.uint8)
        depth_m = None
        if depth:
            depth_m = projection.linear_depth(zbuf, near, far)
            depth_m[background] = np.inf
        seg_ids = np.asarray(seg, dtype=np.int32).reshape(height, width) if segmentation else None
        return Rendered(bgr, depth_m, seg_ids)

    def _render_tiles(self, K: np.ndarray, width: int, height: int, V: np.ndarray, near: float, far: float,
                      flags: int, kw: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Render in tiles no larger than the EGL plugin's window: a larger image is drawn at the window's size
        and resampled (measured at 1280x720: corners off by 0.2-0.5 px in x, varying across the image)."""
        rgb = np.empty((height, width, 3), np.uint8)
        zbuf = np.empty((height, width), np.float32)
        seg = np.empty((height, width), np.int32)
        tw, th = _EGL_WINDOW
        nx, ny = -(-width // tw), -(-height // th)
        xs = np.linspace(0, width, nx + 1).round().astype(int) // 4 * 4
        ys = np.linspace(0, height, ny + 1).round().astype(int) // 4 * 4
        xs[-1], ys[-1] = width, height
        for x0, x1 in zip(xs[:-1], xs[1:]):
            for y0, y1 in zip(ys[:-1], ys[1:]):
                Kt = np.array(K, dtype=float)
                Kt[0, 2] -= x0
                Kt[1, 2] -= y0
                Pt = projection.projection_matrix(Kt, x1 - x0, y1 - y0, near, far, projection.RENDERER_OFFSETS["egl"])
                _, _, rgba, zb, sg = p.getCameraImage(int(x1 - x0), int(y1 - y0), projection.to_gl(V),
                                                      projection.to_gl(Pt), flags=flags, physicsClientId=self.client,
                                                      **kw)
                rgb[y0:y1, x0:x1] = np.asarray(rgba, dtype=np.uint8).reshape(y1 - y0, x1 - x0, 4)[:, :, :3]
                zbuf[y0:y1, x0:x1] = np.asarray(zb, dtype=np.float32).reshape(y1 - y0, x1 - x0)
                if not flags & p.ER_NO_SEGMENTATION_MASK:
                    seg[y0:y1, x0:x1] = np.asarray(sg, dtype=np.int32).reshape(y1 - y0, x1 - x0)
        return rgb, zbuf, seg

    def render(self, T_world_cam: np.ndarray, K: np.ndarray, size: tuple[int, int], *,
               renderer: str = "auto", near: float | None = None, far: float | None = None) -> np.ndarray:
        """The BGR uint8 image a camera sees (no segmentation pass)."""
        return self.render_full(T_world_cam, K, size, renderer=renderer, near=near, far=far, segmentation=False,
                                depth=False).bgr

    # ------------------------------------------------------------------ lifecycle

    def close(self) -> None:
        """Release the pybullet client (back to the pool) and the temporary texture files.  Idempotent."""
        if self._closed:
            return
        self._closed = True
        _release_client(self.client, self.egl)
        shutil.rmtree(self._tmp, ignore_errors=True)

    def __enter__(self) -> "SimWorld":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass


#: EGL lit from behind (ambient only) draws white at 130-180/255 (a faint view-dependent term); 1.4 brightens
#: it without clipping.
_EGL_AMBIENT_GAIN = 1.4

#: pybullet's EGL plugin renders into a 1024x768 window; larger images are rendered in tiles of at most this.
_EGL_WINDOW = (1024, 768)


def _colour(value, where: str) -> tuple[float, float, float, float]:
    """[r, g, b] or [r, g, b, a] in 0..1."""
    v = vector(where, value, (3, 4), lo=0, hi=1)
    return tuple(np.append(v, 1.0)[:4]) if v.size == 3 else tuple(v)


def _size(value, n: int, where: str) -> np.ndarray:
    """A positive number (the same on every axis) or a list of ``n`` positive numbers."""
    if isinstance(value, (list, tuple, np.ndarray)):
        return vector(where, value, n, positive=True)
    return np.full(n, number(where, value, lo=0, lo_open=True))


def _parse_light(l: Any, where: str) -> Light:
    if not isinstance(l, dict):
        raise ConfigError(f"{where}: expected a table with direction, colour, intensity")
    _check_keys(l, _LIGHT_KEYS, where)
    light = Light()
    if "direction" in l:
        light.direction = _vec(l["direction"], 3, f"{where}.direction")
        if np.linalg.norm(light.direction) == 0:
            raise ConfigError(f"{where}.direction: must be non-zero")
    if "colour" in l:
        light.colour = vector(f"{where}.colour", l["colour"], 3, nonneg=True)
    for k in ("intensity", "ambient", "diffuse", "specular"):
        if k in l:
            setattr(light, k, number(f"{where}.{k}", l[k], lo=0))
    if "flicker" in l:
        f = l["flicker"]
        if not isinstance(f, dict):
            raise ConfigError(f"{where}.flicker: expected {{amplitude = 0.2, frequency = 1.0}}")
        _check_keys(f, {"amplitude", "frequency"}, f"{where}.flicker")
        light.flicker_amplitude = number(f"{where}.flicker.amplitude", f.get("amplitude", 0.0), lo=0)
        light.flicker_frequency = number(f"{where}.flicker.frequency", f.get("frequency", 1.0), lo=0)
    return light


def target_width(tex: Texture, *, size: Any = None, marker_size: Any = None, square_size: Any = None,
                 where: str = "target") -> float | tuple[float, float]:
    """The physical width (or (w, h)) of a target from exactly one of size / marker_size / square_size."""
    given = [k for k, v in (("size", size), ("marker_size", marker_size), ("square_size", square_size)) if v is not None]
    if len(given) != 1:
        raise ConfigError(f"{where}: give exactly one of size (image width, m), marker_size (ArUco) or "
                          f"square_size (ChArUco/chessboard); got {', '.join(given) or 'none'}")
    if size is not None:
        if not isinstance(size, (list, tuple, np.ndarray)):
            return number(f"{where}.size", size, lo=0, lo_open=True)
        w, h = _vec(size, 2, f"{where}.size", positive=True)
        return float(w), float(h)
    key = given[0]
    value = number(f"{where}.{key}", marker_size if marker_size is not None else square_size, lo=0, lo_open=True)
    if (key == "marker_size") != (tex.kind == "aruco") or (key == "square_size" and tex.kind not in ("charuco", "chessboard")):
        raise ConfigError(f"{where}.{key}: does not apply to a {tex.kind} image; use "
                          f"{'marker_size' if tex.kind == 'aruco' else 'square_size' if tex.kind != 'image' else 'size'}")
    return value * tex.image.shape[1] / tex.unit_px
