"""A green suturing needle held by a gripper, an organ-textured tissue surface, their scripted motions and the
simulator's truth of what the camera sees of the needle (the needle_ar plugin's world, paper 003).

Session file (lengths m, angles deg)::

    [[sim.bodies]]
    name = "needle"; kind = "needle"
    radius = 0.0085; wire = 0.001; arc = 180        # a circular arc of wire
    colour = [0.16, 0.62, 0.24]; gripper = true; highlights = 6   # white specular flecks on the wire
    ring = 0.5; ring_colour = [0.15, 0.3, 0.85]    # optional: a 1.2 mm coloured ring at this fraction of the arc
    collision = true                                # the wire collides (body <name>_wire: capsules)
    xyz = [...]; rpy = [...]                        # the anchor the first script segment moves about
    script = [{kind = "free", duration = 12},
              {kind = "suturing", duration = 8, xyz = [0, 0, 0.003], rpy = [60, 0, 20]}]
    [[sim.bodies]]
    name = "organ"; kind = "organ"
    size = [0.09, 0.07]; relief = 0.004; grid = 32; highlights = 12

The needle frame: origin at the circle's centre, z the plane normal, the wire at angles -arc/2 (tail) to
+arc/2 (tip) from +x.  The gripper (a separate body ``<name>_gripper`` moving with the needle) grasps the wire
one third of the arc from the tail, its shaft running radially outward.  The organ is a height field over
its frame's xy plane (z up), written as an OBJ (``organ_mesh_file``) so a plugin can register the same
mesh.  Scripts: ``free`` (seeded smooth 6-DOF motion about the anchor that leaves the view at times) and
``suturing`` (the needle turning about its own axis through the tissue surface: the wire dives under it).

``needle_truth`` casts rays from the camera to points along the wire through the gripper's boxes and the
organ's height field: the visible share of the arc (the occlusion truth the tracker is graded against).
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from surgapp.errors import ConfigError
from surgapp.sim import meshes, wire_collision
from surgapp.sim.params import boolean, number, vector

BODY_KEYS = {
    "needle": {"radius", "wire", "arc", "colour", "gripper", "highlights", "script", "ring", "ring_colour"},
    "organ": {"size", "relief", "grid", "highlights"},
}
_SCRIPT_KEYS = {"free": {"kind", "duration", "xyz", "rpy", "speed"},
                "suturing": {"kind", "duration", "xyz", "rpy", "speed"}}
GRIPPER_GREY = (0.42, 0.43, 0.46)


@dataclass(frozen=True)
class NeedleModel:
    """The needle's geometry (m, rad) in its own frame and its gripper's boxes (centre, half extents)."""

    radius: float
    wire: float
    arc: float
    gripper_boxes: tuple[tuple[np.ndarray, np.ndarray], ...] = ()

    @property
    def grasp_angle(self) -> float:
        return -self.arc / 2 + self.arc / 3

    def centre_line(self, n: int = 90) -> np.ndarray:
        """(n, 3) points along the wire's axis from the tail to the tip (needle frame)."""
        phi = np.linspace(-self.arc / 2, self.arc / 2, n)
        return np.column_stack([self.radius * np.cos(phi), self.radius * np.sin(phi), np.zeros(n)])


@dataclass(frozen=True)
class OrganModel:
    """The tissue height field: heights (gy, gx) over [-w/2, w/2] x [-h/2, h/2] of the organ frame; its OBJ."""

    size: tuple[float, float]
    heights: np.ndarray
    path: Path

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Bilinear height at organ-frame (x, y) (the triangulated surface to within its sagitta); -inf outside."""
        w, h = self.size
        gy, gx = self.heights.shape
        u = (np.asarray(x) / w + 0.5) * (gx - 1)
        v = (np.asarray(y) / h + 0.5) * (gy - 1)
        inside = (u >= 0) & (u <= gx - 1) & (v >= 0) & (v <= gy - 1)
        u0 = np.clip(np.floor(u).astype(int), 0, gx - 2)
        v0 = np.clip(np.floor(v).astype(int), 0, gy - 2)
        fu, fv = np.clip(u - u0, 0, 1), np.clip(v - v0, 0, 1)
        H = self.heights
        z = (H[v0, u0] * (1 - fu) * (1 - fv) + H[v0, u0 + 1] * fu * (1 - fv) + H[v0 + 1, u0] * (1 - fu) * fv
             + H[v0 + 1, u0 + 1] * fu * fv)
        return np.where(inside, z, -np.inf)


@dataclass(frozen=True)
class NeedleTruth:
    """What the camera sees of the needle: its pose in the camera frame, the centre line (camera frame, m),
    which of its points are inside the image and not occluded, and the visible share of the arc."""

    T_cam_needle: np.ndarray
    points_cam: np.ndarray
    in_image: np.ndarray
    visible: np.ndarray

    @property
    def visible_fraction(self) -> float:
        return float(np.mean(self.visible))


_NEEDLES: "weakref.WeakKeyDictionary[Any, dict[str, NeedleModel]]" = weakref.WeakKeyDictionary()
_ORGANS: "weakref.WeakKeyDictionary[Any, dict[str, OrganModel]]" = weakref.WeakKeyDictionary()


def needle_model(world: Any, name: str) -> NeedleModel:
    try:
        return _NEEDLES[world][name]
    except KeyError:
        raise ConfigError(f"no needle body {name!r} in the sim world (add [[sim.bodies]] kind = \"needle\")") from None


def organ_model(world: Any, name: str) -> OrganModel:
    try:
        return _ORGANS[world][name]
    except KeyError:
        raise ConfigError(f"no organ body {name!r} in the sim world (add [[sim.bodies]] kind = \"organ\")") from None


def organ_mesh_file(world: Any, name: str) -> Path:
    """The OBJ of the sim's organ surface in its body frame (what a plugin registers as the organ mesh)."""
    return organ_model(world, name).path


# ---------------------------------------------------------------------------------------------- bodies

def add_body(world: Any, kind: str, name: str, T: np.ndarray, motions: list, where: str, **kw: Any) -> int:
    """Add a ``needle`` (and its gripper) or an ``organ`` to ``world`` from its ``[[sim.bodies]]`` keys."""
    if kind == "needle":
        return _add_needle(world, name, T, motions, where, **kw)
    return _add_organ(world, name, T, motions, where, **kw)


def _add_needle(world: Any, name: str, T: np.ndarray, motions: list, where: str, *, radius: Any = 0.0085,
                wire: Any = 0.001, arc: Any = 180.0, colour: Any = (0.16, 0.62, 0.24), gripper: Any = True,
                highlights: Any = 0, script: Any = None, collision: Any = False, ring: Any = 0.0,
                ring_colour: Any = (0.15, 0.3, 0.85)) -> int:
    r = number(f"{where}.radius", radius, lo=0, lo_open=True)
    d = number(f"{where}.wire", wire, lo=0, lo_open=True)
    if d >= r:
        raise ConfigError(f"{where}.wire: the wire diameter ({d}) must be smaller than the radius ({r})")
    arc_rad = math.radians(number(f"{where}.arc", arc, lo=0, hi=360, lo_open=True))
    rgb = vector(f"{where}.colour", colour, 3, lo=0, hi=1)
    n_high = number(f"{where}.highlights", highlights, lo=0, integer=True)
    with_gripper = boolean(f"{where}.gripper", gripper)
    ring_at = number(f"{where}.ring", ring, lo=0, hi=1)
    ring_rgb = vector(f"{where}.ring_colour", ring_colour, 3, lo=0, hi=1)
    if script is not None:
        motions = [parse_script(script, f"{where}.script", T, seed=world.seed)] + list(motions)
    model = NeedleModel(r, d, arc_rad, gripper_boxes(r, d, arc_rad) if with_gripper else ())
    folder = Path(world._tmp)
    obj = meshes.write_obj(folder / f"{name}_src.obj", wire_mesh(r, d, arc_rad))
    body = world.add_mesh(name, str(obj), T, texture=_wire_texture(rgb, n_high, world.rng, ring=ring_at,
                                                                   ring_rgb=ring_rgb, ring_u=1.2e-3 / (r * arc_rad)), collision=False,
                          motion=motions, where=where)
    if with_gripper:
        gobj = meshes.write_obj(folder / f"{name}_gripper_src.obj", _boxes_mesh(model.gripper_boxes))
        grey = np.full((4, 4, 3), np.round(np.asarray(GRIPPER_GREY) * 255), np.uint8)
        world.add_mesh(f"{name}_gripper", str(gobj), T, texture=grey, collision=False, motion=list(motions),
                       where=where)
    if boolean(f"{where}.collision", collision):  # the wire itself collides (a robot's grasp): body <name>_wire
        wire_collision.add_wire_body(world, f"{name}_wire", model.centre_line(wire_collision.MAX_SEGMENTS + 1), d / 2, T, list(motions))
    _NEEDLES.setdefault(world, {})[name] = model
    return body


def _add_organ(world: Any, name: str, T: np.ndarray, motions: list, where: str, *, size: Any = (0.09, 0.07),
               relief: Any = 0.004, grid: Any = 32, highlights: Any = 12, collision: Any = False) -> int:
    w, h = vector(f"{where}.size", size, 2, positive=True)
    amp = number(f"{where}.relief", relief, lo=0)
    n = number(f"{where}.grid", grid, lo=2, hi=400, integer=True)
    n_high = number(f"{where}.highlights", highlights, lo=0, integer=True)
    heights = _height_field(n, (w, h), amp, world.rng)
    path = meshes.write_obj(Path(world._tmp) / f"{name}_src.obj", height_field_mesh(heights, (w, h)))
    body = world.add_mesh(name, str(path), T, texture=organ_texture(world.rng, n_high), collision=False,
                          motion=motions, where=where)
    _ORGANS.setdefault(world, {})[name] = OrganModel((float(w), float(h)), heights, path)
    return body


def hold(world: Any, name: str, T_world_needle: np.ndarray) -> None:
    """Stop the needle's (and its gripper's) scripted motion and place it at ``T_world_needle`` (for staged
    experiments: a positioning table)."""
    needle_model(world, name)
    for body in (name, f"{name}_gripper", f"{name}_wire"):
        if body in world.bodies():
            world.body(body).motions = []
            world.set_body_pose(body, T_world_needle)


# ---------------------------------------------------------------------------------------------- meshes

def wire_mesh(radius: float, wire: float, arc: float, segments: int = 96, sides: int = 12) -> meshes.Mesh:
    """A tube of diameter ``wire`` along the arc (angles -arc/2..arc/2 from +x, z = 0) with flat end caps;
    u runs along the arc, v around the wire."""
    phi = np.linspace(-arc / 2, arc / 2, segments + 1)
    psi = np.linspace(0, 2 * np.pi, sides + 1)
    rho = wire / 2
    V, UV, N = [], [], []
    for i, a in enumerate(phi):
        e = np.array([math.cos(a), math.sin(a), 0.0])
        for j, b in enumerate(psi):
            nrm = math.cos(b) * e + math.sin(b) * np.array([0.0, 0.0, 1.0])
            V.append(radius * e + rho * nrm)
            N.append(nrm)
            UV.append((i / segments, j / sides))
    F = []
    row = sides + 1
    for i in range(segments):
        for j in range(sides):
            a, b = i * row + j, (i + 1) * row + j
            F += [(a, b, a + 1), (a + 1, b, b + 1)]
    for a, sign in ((phi[0], -1.0), (phi[-1], 1.0)):
        e = np.array([math.cos(a), math.sin(a), 0.0])
        t = sign * np.array([-math.sin(a), math.cos(a), 0.0])
        centre = len(V)
        V.append(radius * e)
        N.append(t)
        UV.append((0.5, 0.5))
        ring = len(V)
        for b in psi[:-1]:
            V.append(radius * e + rho * (math.cos(b) * e + math.sin(b) * np.array([0.0, 0.0, 1.0])))
            N.append(t)
            UV.append((0.5, 0.5))
        for j in range(sides):
            p, q = ring + j, ring + (j + 1) % sides
            F.append((centre, q, p) if sign < 0 else (centre, p, q))
    return np.array(V), np.array(UV), np.array(N), np.array(F)


def gripper_boxes(radius: float, wire: float, arc: float) -> tuple[tuple[np.ndarray, np.ndarray], ...]:
    """The gripper's jaws around the wire at the grasp point and its shaft running radially outward, as
    (centre, half extents, rotation about z) boxes in the needle frame; stored as (centre, R^T-ready) pairs."""
    g = -arc / 2 + arc / 3
    jaw_len, jaw_w, jaw_t = 0.004, 0.0026, 2.6 * wire
    shaft_len, shaft_w = 0.06, 0.003
    boxes = []
    for centre_r, half in ((radius + jaw_len / 2 - 0.0012, (jaw_len / 2, jaw_w / 2, jaw_t / 2)),
                           (radius + jaw_len - 0.0012 + shaft_len / 2, (shaft_len / 2, shaft_w / 2, shaft_w / 2))):
        c = centre_r * np.array([math.cos(g), math.sin(g), 0.0])
        boxes.append((np.concatenate([c, [g]]), np.asarray(half)))
    return tuple(boxes)


def _box_rotation(angle: float) -> np.ndarray:
    return Rotation.from_euler("z", angle).as_matrix()


def _boxes_mesh(boxes) -> meshes.Mesh:
    Vs, UVs, Ns, Fs, base = [], [], [], [], 0
    for cg, half in boxes:
        V, UV, N, F = meshes.box(2 * half)
        R = _box_rotation(cg[3])
        Vs.append(V @ R.T + cg[:3])
        Ns.append(N @ R.T)
        UVs.append(UV)
        Fs.append(F + base)
        base += len(V)
    return np.vstack(Vs), np.vstack(UVs), np.vstack(Ns), np.vstack(Fs)


def _height_field(n: int, size: tuple[float, float], relief: float, rng: np.random.Generator) -> np.ndarray:
    """Smooth bumps: a sum of seeded Gaussians, heights in [0, relief] (m), shape (n, n)."""
    w, h = size
    x = np.linspace(-w / 2, w / 2, n)
    y = np.linspace(-h / 2, h / 2, n)
    X, Y = np.meshgrid(x, y)
    Z = np.zeros_like(X)
    for _ in range(6):
        cx, cy = rng.uniform(-w / 2, w / 2), rng.uniform(-h / 2, h / 2)
        s = rng.uniform(0.15, 0.35) * min(w, h)
        Z += rng.uniform(0.4, 1.0) * np.exp(-((X - cx) ** 2 + (Y - cy) ** 2) / (2 * s * s))
    Z -= Z.min()
    return relief * Z / max(Z.max(), 1e-12)


def height_field_mesh(heights: np.ndarray, size: tuple[float, float]) -> meshes.Mesh:
    """The triangulated height field (faces up, +z), UVs over the whole texture."""
    gy, gx = heights.shape
    w, h = size
    x = np.linspace(-w / 2, w / 2, gx)
    y = np.linspace(-h / 2, h / 2, gy)
    X, Y = np.meshgrid(x, y)
    V = np.column_stack([X.ravel(), Y.ravel(), heights.ravel()])
    UV = np.column_stack([(X.ravel() / w + 0.5), (Y.ravel() / h + 0.5)])
    dzdy, dzdx = np.gradient(heights, y, x)
    N = np.column_stack([-dzdx.ravel(), -dzdy.ravel(), np.ones(V.shape[0])])
    N /= np.linalg.norm(N, axis=1, keepdims=True)
    F = []
    for j in range(gy - 1):
        for i in range(gx - 1):
            a = j * gx + i
            F += [(a, a + 1, a + gx + 1), (a, a + gx + 1, a + gx)]
    return V, UV, N, np.array(F)


# ---------------------------------------------------------------------------------------------- textures

def _wire_texture(rgb: np.ndarray, n_high: int, rng: np.random.Generator, *, ring: float = 0.0,
                  ring_rgb=(0.15, 0.3, 0.85), ring_u: float = 0.005) -> np.ndarray:
    """A matt green wire (a little shading noise) with ``n_high`` white flecks (specular highlights) and, when
    ``ring`` > 0, a coloured ring ``ring_u`` (texture u, 0..1 tail to tip) wide at u = ``ring``."""
    img = np.empty((16, 256, 3), np.float32)
    img[:] = np.asarray(rgb, np.float32) * 255
    img *= rng.uniform(0.9, 1.05, size=(16, 256, 1)).astype(np.float32)
    for _ in range(n_high):
        u = int(rng.integers(10, 246))
        cv2.rectangle(img, (u, 2), (u + int(rng.integers(2, 6)), 7), (245, 250, 245), -1)
    if ring > 0:
        a, b = int(round((ring - ring_u / 2) * 255)), int(round((ring + ring_u / 2) * 255))
        img[:, max(a, 0):min(b, 255) + 1] = np.asarray(ring_rgb, np.float32) * 255
    return np.clip(img, 0, 255).astype(np.uint8)


def organ_texture(rng: np.random.Generator, highlights: int = 12, size: int = 512) -> np.ndarray:
    """An organ-like RGB texture: liver-red with multi-scale mottling, darker vessels and white wet specular
    spots (no green: the needle is the scene's only green)."""
    base = np.array([150.0, 55.0, 50.0], np.float32)
    img = np.tile(base, (size, size, 1))
    for scale, amp in ((8, 0.25), (32, 0.12), (128, 0.06)):
        noise = cv2.resize(rng.normal(size=(scale, scale)).astype(np.float32), (size, size),
                           interpolation=cv2.INTER_CUBIC)
        img *= (1 + amp * noise)[:, :, None]
    for _ in range(14):
        pts = [rng.uniform(0, size, 2)]
        heading = rng.uniform(0, 2 * np.pi)
        for _ in range(int(rng.integers(8, 20))):
            heading += rng.normal(scale=0.4)
            pts.append(pts[-1] + 14 * np.array([math.cos(heading), math.sin(heading)]))
        cv2.polylines(img, [np.array(pts, np.int32)], False, (95, 25, 40), int(rng.integers(1, 4)), cv2.LINE_AA)
    for _ in range(highlights):
        c = tuple(int(v) for v in rng.uniform(0, size, 2))
        ax = (int(rng.integers(2, 8)), int(rng.integers(1, 4)))
        cv2.ellipse(img, c, ax, float(rng.uniform(0, 180)), 0, 360, (250, 245, 240), -1, cv2.LINE_AA)
    return np.clip(img, 0, 255).astype(np.uint8)


# ---------------------------------------------------------------------------------------------- scripts

def parse_script(spec: Any, where: str, T_anchor: np.ndarray, *, seed: int) -> "Script":
    """The scripted motion from a list of ``{kind = "free"|"suturing", duration = s, [xyz], [rpy], [speed]}``."""
    if not isinstance(spec, list) or not spec:
        raise ConfigError(f"{where}: expected a list like [{{kind = \"free\", duration = 10}}]")
    segments = []
    for i, s in enumerate(spec):
        w = f"{where}[{i}]"
        if not isinstance(s, dict) or s.get("kind") not in _SCRIPT_KEYS:
            raise ConfigError(f"{w}.kind: expected \"free\" or \"suturing\", got {s!r}")
        for k in s:
            if k not in _SCRIPT_KEYS[s["kind"]]:
                raise ConfigError(f"{w}.{k}: unknown key; valid: {', '.join(sorted(_SCRIPT_KEYS[s['kind']]))}")
        duration = number(f"{w}.duration", s.get("duration"), lo=0, lo_open=True)
        speed = number(f"{w}.speed", s.get("speed", 1.0), lo=0, lo_open=True)
        T = np.array(T_anchor, dtype=float)
        if "xyz" in s or "rpy" in s:
            T = np.eye(4)
            T[:3, :3] = Rotation.from_euler("xyz", vector(f"{w}.rpy", s.get("rpy", [0, 0, 0]), 3),
                                            degrees=True).as_matrix()
            T[:3, 3] = vector(f"{w}.xyz", s.get("xyz", [0, 0, 0]), 3)
        rng = np.random.default_rng([int(seed), i])
        segments.append((s["kind"], duration, speed, T, rng.uniform(0, 2 * np.pi, 8)))
    return Script(tuple(segments))


@dataclass(frozen=True)
class Script:
    """Segments played one after the other (the last one holds on after its end); callable as a motion."""

    segments: tuple

    def boundaries(self) -> list[tuple[str, float, float]]:
        out, t = [], 0.0
        for kind, duration, *_ in self.segments:
            out.append((kind, t, t + duration))
            t += duration
        return out

    def __call__(self, t: float, T0: np.ndarray) -> np.ndarray:
        start = 0.0
        for k, (kind, duration, speed, anchor, phases) in enumerate(self.segments):
            if t < start + duration or k == len(self.segments) - 1:
                tau = (t - start) * speed
                local = _free(tau, phases) if kind == "free" else _suturing(tau, phases)
                return anchor @ local
            start += duration
        return T0


# the free-hand script's terms (``_free``): the centre's sinusoids per axis (amplitude m, frequency Hz), the plane's
# tilt (mean deg, amplitude deg, Hz), its tilt axis' turn (turns/s) and the spin about the normal (amplitude deg, Hz)
_FREE_XYZ = (((0.034, 0.11), (0.018, 0.23)), ((0.012, 0.17), (0.006, 0.31)), ((0.011, 0.13),))
_FREE_TILT = (32.0, 33.0, 0.09)
_FREE_AXIS_HZ = 0.05
_FREE_SPIN = (70.0, 0.07)


@dataclass(frozen=True)
class MotionBounds:
    """The largest speeds and accelerations of a scripted needle motion about its anchor (the norms: any frame the
    anchor and camera are turned to): the centre's (m/s, m/s^2) and the normal's turn (rad/s, rad/s^2; the spin
    about the normal does not move it)."""

    speed_m: float
    accel_m: float
    turn_rad: float
    turn_accel_rad: float


def _free_bounds(samples: int = 20001) -> MotionBounds:
    """``_free``'s bounds from its terms: each axis' sinusoids can peak together (independent random phases), so the
    centre's are the norms of sum(amplitude 2 pi f) and sum(amplitude (2 pi f)^2) per axis; the normal (tilt theta
    about an axis turning at phi') turns at sqrt(theta'^2 + sin^2 theta phi'^2) with angular acceleration |n x n''|,
    their largest over the tilt's phase (sampled; the axis' phase only turns the picture about the anchor's z)."""
    speed = [2 * math.pi * sum(a * f for a, f in axis) for axis in _FREE_XYZ]
    accel = [sum(a * (2 * math.pi * f) ** 2 for a, f in axis) for axis in _FREE_XYZ]
    mean, amp, hz = _FREE_TILT
    w, phid = 2 * math.pi * hz, 2 * math.pi * _FREE_AXIS_HZ
    t = np.linspace(0.0, 1.0 / hz, samples)
    theta = np.radians(mean + amp * np.sin(w * t))
    dth = np.radians(amp) * w * np.cos(w * t)
    ddth = -np.radians(amp) * w * w * np.sin(w * t)
    # in the frame turning with the tilt axis: n = (sin th, 0, cos th) rotated at phi' about z; n x n'' by parts
    s, c = np.sin(theta), np.cos(theta)
    n = np.stack([s, np.zeros_like(s), c], axis=1)
    dn = np.stack([c * dth, s * phid, -s * dth], axis=1)
    ddn = np.stack([-s * dth ** 2 + c * ddth - s * phid ** 2, 2 * c * dth * phid, -c * dth ** 2 - s * ddth], axis=1)
    turn = np.linalg.norm(np.cross(n, dn), axis=1)
    turn_accel = np.linalg.norm(np.cross(n, ddn), axis=1)
    return MotionBounds(float(math.hypot(*speed)), float(math.hypot(*accel)), float(turn.max()),
                        float(turn_accel.max()))


FREE_BOUNDS = _free_bounds()  # needle-sim's free motion: 56.0 mm/s, 65.4 mm/s^2; the normal 21.5 deg/s, 0.222 rad/s^2
# (at the script's speed 1, needle-sim's; a segment's ``speed`` s scales them by s and s^2)


def _free(t: float, p: np.ndarray) -> np.ndarray:
    """Smooth free-hand motion about the anchor: +-52 mm sideways (out of view at the extremes), +-11 mm in
    depth, the plane tilted 0-65 degrees about a turning axis, spinning about its normal (its terms:
    ``_FREE_XYZ``, ``_FREE_TILT``, ``_FREE_AXIS_HZ``, ``_FREE_SPIN``; its bounds ``FREE_BOUNDS``)."""
    (ax0, ax1), (ay0, ay1), (az0,) = _FREE_XYZ
    x = ax0[0] * math.sin(2 * math.pi * ax0[1] * t + p[0]) + ax1[0] * math.sin(2 * math.pi * ax1[1] * t + p[1])
    y = ay0[0] * math.sin(2 * math.pi * ay0[1] * t + p[2]) + ay1[0] * math.sin(2 * math.pi * ay1[1] * t + p[3])
    z = az0[0] * math.sin(2 * math.pi * az0[1] * t + p[4])
    tilt = math.radians(_FREE_TILT[0] + _FREE_TILT[1] * math.sin(2 * math.pi * _FREE_TILT[2] * t + p[5]))
    axis = 2 * math.pi * _FREE_AXIS_HZ * t + p[6]
    spin = math.radians(_FREE_SPIN[0] * math.sin(2 * math.pi * _FREE_SPIN[1] * t + p[7]))
    R = (Rotation.from_rotvec(tilt * np.array([math.cos(axis), math.sin(axis), 0.0]))
         * Rotation.from_euler("z", spin))
    T = np.eye(4)
    T[:3, :3] = R.as_matrix()
    T[:3, 3] = (x, y, z)
    return T


def _suturing(t: float, p: np.ndarray) -> np.ndarray:
    """The needle turning about its own axis (+-65 degrees) so the tip dives under the tissue and comes out,
    with a slow drift and wobble of a hand."""
    turn = math.radians(65.0 * math.sin(2 * math.pi * 0.18 * t + p[0]))
    wobble = Rotation.from_rotvec(math.radians(6.0) * np.array([math.sin(2 * math.pi * 0.21 * t + p[1]),
                                                                 math.sin(2 * math.pi * 0.17 * t + p[2]), 0.0]))
    T = np.eye(4)
    T[:3, :3] = (wobble * Rotation.from_euler("z", turn)).as_matrix()
    T[:3, 3] = (0.003 * math.sin(2 * math.pi * 0.07 * t + p[3]), 0.002 * math.sin(2 * math.pi * 0.05 * t + p[4]),
                0.0)
    return T


# ---------------------------------------------------------------------------------------------- truth

def needle_truth(world: Any, name: str, T_world_cam: np.ndarray, K: np.ndarray, dist: np.ndarray,
                 size: tuple[int, int], *, T_world_needle: np.ndarray | None = None, n: int = 90,
                 organ: str | None = None) -> NeedleTruth:
    """Which points of the wire's centre line the camera sees: inside the image (true lens model) and with
    a clear ray from the camera centre (not through the gripper's boxes nor under the organ surface).

    Give the poses at the image's stamp (``frames.lookup(..., stamp=frame.stamp)``): a camera's ``grab``
    steps the world after rendering, so the bodies' current poses are one frame later than the image."""
    model = needle_model(world, name)
    T_world_needle = world.body_pose(name) if T_world_needle is None else np.asarray(T_world_needle, float)
    T_cam_needle = np.linalg.inv(T_world_cam) @ T_world_needle
    P = model.centre_line(n)
    P_cam = P @ T_cam_needle[:3, :3].T + T_cam_needle[:3, 3]
    in_front = P_cam[:, 2] > 1e-3
    px = cv2.projectPoints(P_cam.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), np.asarray(K, float),
                           np.asarray(dist, float))[0].reshape(-1, 2)
    w, h = size
    in_image = in_front & (px[:, 0] >= 0) & (px[:, 0] <= w - 1) & (px[:, 1] >= 0) & (px[:, 1] <= h - 1)
    cam_in_needle = np.linalg.inv(T_world_needle) @ T_world_cam[:, 3]
    clear = ~_hits_boxes(cam_in_needle[:3], P, model.gripper_boxes)
    organs = [organ] if organ else list(_ORGANS.get(world, {}))
    for o in organs:
        clear &= ~_under_surface(world, o, T_world_cam[:3, 3], P @ T_world_needle[:3, :3].T + T_world_needle[:3, 3])
    return NeedleTruth(T_cam_needle, P_cam, in_image, in_image & clear)


def _hits_boxes(origin: np.ndarray, targets: np.ndarray, boxes) -> np.ndarray:
    """Does the segment origin -> target (needle frame) pass through any box (slab test)?  (n,) bool."""
    hit = np.zeros(len(targets), bool)
    for cg, half in boxes:
        R = _box_rotation(cg[3])
        o = (origin - cg[:3]) @ R
        d = (targets - cg[:3]) @ R - o
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (-half - o) / d
            t2 = (half - o) / d
        lo = np.nanmax(np.where(d == 0, np.where(np.abs(o) <= half, -np.inf, np.inf), np.minimum(t1, t2)), axis=1)
        hi = np.nanmin(np.where(d == 0, np.where(np.abs(o) <= half, np.inf, -np.inf), np.maximum(t1, t2)), axis=1)
        hit |= (lo <= hi) & (hi >= 0) & (lo <= 1.0)
    return hit


def _under_surface(world: Any, organ: str, origin: np.ndarray, targets: np.ndarray, steps: int = 48) -> np.ndarray:
    """Does the segment origin -> target (world) dip under the organ's surface anywhere (target included)?"""
    model = organ_model(world, organ)
    T = np.linalg.inv(world.body_pose(organ))
    o = T[:3, :3] @ origin + T[:3, 3]
    q = targets @ T[:3, :3].T + T[:3, 3]
    s = np.linspace(1.0 / steps, 1.0, steps)[None, :, None]
    pts = o + s * (q - o)[:, None, :]
    return np.any(pts[..., 2] < model.height(pts[..., 0], pts[..., 1]), axis=1)
