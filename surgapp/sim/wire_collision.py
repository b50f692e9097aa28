"""An invisible collision body along a polyline: a thin wire (a suturing needle) as a chain of capsules.

Pybullet gives an OBJ mesh its convex hull as the collision shape, which for a curved wire is a slab that
fills the arc (a gripper's blade inside the circle would "touch" it); a chain of capsules along the centre
line is the wire itself within its sagitta.  The body has a microscopic visual so renderers draw nothing
(pybullet draws the collision shapes of a body without a visual).
"""

from __future__ import annotations

from typing import Any

import numpy as np

#: pybullet's compound shapes keep at most 16 children (createCollisionShapeArray drops the rest silently).
MAX_SEGMENTS = 16


def _quat_z_to(direction: np.ndarray) -> list[float]:
    """Quaternion (x, y, z, w) turning +z onto ``direction`` (a capsule's axis is its z)."""
    from scipy.spatial.transform import Rotation

    z = direction / np.linalg.norm(direction)
    axis = np.cross([0.0, 0.0, 1.0], z)
    s = float(np.linalg.norm(axis))
    if s < 1e-12:
        return [0.0, 0.0, 0.0, 1.0] if z[2] > 0 else [1.0, 0.0, 0.0, 0.0]
    return Rotation.from_rotvec(axis / s * np.arctan2(s, z[2])).as_quat().tolist()


def add_wire_body(world: Any, name: str, points: np.ndarray, radius: float, T_world_body: np.ndarray,
                  motions: list) -> int:
    """A static body ``name`` whose collision is one capsule (``radius``) per segment of ``points`` (n, 3),
    given in the body frame; it moves with ``motions`` like the visual body it shadows."""
    import pybullet as p

    world._check_name(name)
    c = world.client
    P = np.asarray(points, float)
    seg = P[1:] - P[:-1]
    if not 1 <= len(seg) <= MAX_SEGMENTS:
        raise ValueError(f"wire body {name!r}: {len(seg)} segments; pybullet keeps at most {MAX_SEGMENTS} shapes "
                         f"per compound (resample the polyline)")
    lengths = np.linalg.norm(seg, axis=1)
    col = p.createCollisionShapeArray([p.GEOM_CAPSULE] * len(seg), radii=[float(radius)] * len(seg),
                                      lengths=lengths.tolist(),
                                      collisionFramePositions=((P[1:] + P[:-1]) / 2).tolist(),
                                      collisionFrameOrientations=[_quat_z_to(d) for d in seg], physicsClientId=c)
    vis = p.createVisualShape(p.GEOM_SPHERE, radius=1e-7, rgbaColor=[0, 0, 0, 0], physicsClientId=c)
    T = np.asarray(T_world_body, float)
    from scipy.spatial.transform import Rotation

    body = p.createMultiBody(0, col, vis, T[:3, 3].tolist(), Rotation.from_matrix(T[:3, :3]).as_quat().tolist(),
                             physicsClientId=c)
    return world._register(name, body, "wire", T, motions)
