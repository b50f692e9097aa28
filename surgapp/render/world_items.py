"""What a run's devices and simulated world look like in the 3D world view, as scene items (no Qt).

- robot links: each visual mesh of the robot's URDF (pytransform3d parses it) attached to the link's
  registry frame, with the URDF's visual origin and scale;
- targets: a plane of the target's size carrying its texture (written to a PNG once);
- primitives of the world (the table, a drape): their pybullet visual box / plane / sphere / cylinder;
- cameras: a frustum (the image rectangle's corners through K) at each camera's frame.

The items are drawn by the world view only (never over the camera image, never recorded): they show
where things are, while the AR view shows what the camera sees.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from surgapp.plugin.visuals import Mesh, Polyline

log = logging.getLogger(__name__)

LINK_COLOUR = (0.86, 0.87, 0.9)
PRIMITIVE_COLOUR = (0.45, 0.42, 0.4)  # the OBJ's colour is a texture VTK's reader does not load
PREFIX = "world/"


def world_items(world: Any, devices: dict[str, Any], texture_dir: Path) -> list[Mesh | Polyline]:
    """Items for ``world`` (a SimWorld or None) and the run's opened ``devices``; unreadable parts are
    skipped with a log line (a view must never stop a run)."""
    items: list[Mesh | Polyline] = []
    for role, dev in devices.items():
        try:
            if getattr(dev, "kind", "") == "robot":
                items += robot_link_items(dev, role)
            elif getattr(dev, "kind", "") == "camera":
                items += camera_frustum_items(dev, role)
        except Exception as exc:  # noqa: BLE001
            log.warning("3D view: device %r not drawn (%s: %s)", role, type(exc).__name__, exc)
    if world is not None:
        try:
            items += body_items(world, texture_dir)
        except Exception as exc:  # noqa: BLE001
            log.warning("3D view: the simulated world's bodies not drawn (%s: %s)", type(exc).__name__, exc)
    return items


def robot_link_items(robot: Any, role: str) -> list[Mesh]:
    """One Mesh per URDF visual of a robot that names its URDF (``robot.kin.urdf_path``) and its link
    frames (``robot._frame_of``: URDF link name -> registry frame)."""
    urdf = getattr(getattr(robot, "kin", None), "urdf_path", None)
    frame_of = getattr(robot, "_frame_of", None)
    if urdf is None or not frame_of:
        return []
    from pytransform3d.urdf import UrdfTransformManager
    urdf = Path(urdf)
    tm = UrdfTransformManager()
    tm.load_urdf(urdf.read_text(encoding="utf-8"), package_dir=str(urdf.parent) + "/")
    out = []
    for n, visual in enumerate(tm.visuals):
        filename = getattr(visual, "filename", None)
        link = visual.frame.split(":", 1)[1].rsplit("/", 1)[0]
        if not filename or link not in frame_of or Path(filename).suffix.lower() not in (".obj", ".stl", ".ply"):
            continue
        T = tm.get_transform(visual.frame, link) @ np.diag([*np.asarray(visual.scale, float).reshape(3), 1.0])
        colour = getattr(visual, "color", None)
        rgb = tuple(float(c) for c in colour[:3]) if colour is not None else LINK_COLOUR
        out.append(Mesh(key=f"{PREFIX}{role}/{link}/{n}", frame=frame_of[link], path=str(filename),
                        T_frame_mesh=tuple(map(tuple, T)), color=rgb if rgb != (1.0, 1.0, 1.0) else LINK_COLOUR))
    return out


def camera_frustum_items(camera: Any, role: str, depth: float = 0.08) -> list[Polyline]:
    """The camera's viewing pyramid to ``depth`` m (apex and the image rectangle), in its frame."""
    K = np.asarray(camera.K, float)
    w, h = camera.size
    corners = [((u - K[0, 2]) / K[0, 0] * depth, (v - K[1, 2]) / K[1, 1] * depth, depth)
               for u, v in ((-0.5, -0.5), (w - 0.5, -0.5), (w - 0.5, h - 0.5), (-0.5, h - 0.5))]
    o = (0.0, 0.0, 0.0)
    path = (o, corners[0], corners[1], o, corners[2], corners[3], o, corners[0], corners[3], corners[2], corners[1])
    return [Polyline(key=f"{PREFIX}{role}/frustum", frame=camera.frame, points=path, color=(1.0, 0.78, 0.25),
                     width=1.5)]


def body_items(world: Any, texture_dir: Path) -> list[Mesh]:
    """Targets (textured planes) and primitives of a SimWorld, attached to their registry frames."""
    import cv2
    out: list[Mesh] = []
    for name in world.bodies():
        body = world.body(name)
        if body.kind == "target" and body.texture is not None and body.size_m is not None:
            png = texture_dir / f"{name}.png"
            if not png.exists():
                texture_dir.mkdir(parents=True, exist_ok=True)
                cv2.imwrite(str(png), cv2.cvtColor(_small(body.texture.image), cv2.COLOR_RGB2BGR))
            out.append(Mesh(key=f"{PREFIX}{name}", frame=name, primitive="plane", size=tuple(body.size_m),
                            texture=str(png), color=(1.0, 1.0, 1.0)))
        elif body.kind == "primitive":
            out += _primitive_items(world, name, body)
    return out


def _primitive_items(world: Any, name: str, body: Any) -> Iterable[Mesh]:
    import contextlib

    import pybullet as p
    with getattr(world, "_lock", None) or contextlib.nullcontext():  # pybullet clients are not thread-safe
        shapes = p.getVisualShapeData(body.id, physicsClientId=world.client)
    for n, s in enumerate(shapes):
        if s[1] != -1:
            continue
        geom, dims, rgba = s[2], s[3], s[7]
        T = np.eye(4)
        T[:3, 3] = s[5]
        T[:3, :3] = np.array(p.getMatrixFromQuaternion(s[6])).reshape(3, 3)
        if geom == p.GEOM_BOX:
            prim, size = "box", tuple(float(v) for v in dims[:3])
        elif geom == p.GEOM_SPHERE:
            prim, size = "sphere", (float(dims[0]),)
        elif geom == p.GEOM_CYLINDER:
            prim, size = "cylinder", (float(dims[1]), float(dims[0]))
        elif geom == p.GEOM_MESH and s[4]:  # the world writes its primitives as OBJ files (EGL draws only those)
            T = T @ np.diag([*(float(v) for v in dims[:3]), 1.0])
            yield Mesh(key=f"{PREFIX}{name}/{n}", frame=name, path=s[4].decode(), T_frame_mesh=tuple(map(tuple, T)),
                       color=PRIMITIVE_COLOUR, opacity=0.8)
            continue
        else:
            continue
        yield Mesh(key=f"{PREFIX}{name}/{n}", frame=name, primitive=prim, size=size, T_frame_mesh=tuple(map(tuple, T)),
                   color=tuple(float(c) for c in rgba[:3]), opacity=float(rgba[3]) * 0.9)


def _small(image: np.ndarray, max_side: int = 1024) -> np.ndarray:
    import cv2
    h, w = image.shape[:2]
    k = max_side / max(h, w)
    return image if k >= 1 else cv2.resize(image, (round(w * k), round(h * k)), interpolation=cv2.INTER_AREA)
