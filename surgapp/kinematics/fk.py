"""Forward kinematics shared by real and simulated robots: URDF chains, DH Jacobians, small rotations.

``UrdfChain`` gives T_root_link for every link of a URDF tree; ``SerialPath`` compiles one root-to-link
path for fast FK and geometric Jacobians (IK's inner loop); ``dh_jacobian`` does the same for a
modified-DH table (:mod:`surgapp.kinematics.dh`).  Hand-written: pytransform3d's UrdfTransformManager
took ~1.2 ms per lookup here and IK needs FK in microseconds; pybullet is the independent check.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from surgapp.errors import DeviceError
from surgapp.kinematics.dh import DHTable


# --- small rotation helpers (kept local: used in tight IK loops) ----------------------------------

def rpy_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """URDF rpy: fixed-axis X (roll), then Y (pitch), then Z (yaw): R = Rz Ry Rx."""
    cr, sr, cp, sp, cy, sy = (math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch),
                              math.cos(yaw), math.sin(yaw))
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation matrix about a unit axis (Rodrigues)."""
    x, y, z = axis
    c, s = math.cos(angle), math.sin(angle)
    C = 1.0 - c
    return np.array([[c + x * x * C, x * y * C - z * s, x * z * C + y * s],
                     [y * x * C + z * s, c + y * y * C, y * z * C - x * s],
                     [z * x * C - y * s, z * y * C + x * s, c + z * z * C]])


# --- URDF chain forward kinematics ----------------------------------------------------------------

@dataclass(frozen=True)
class UrdfJoint:
    name: str
    kind: str  # revolute | continuous | prismatic | fixed
    parent: str
    child: str
    origin: np.ndarray  # 4x4 T_parent_jointframe
    axis: np.ndarray  # unit, in the joint frame
    lower: float
    upper: float
    velocity: float


class UrdfChain:
    """Forward kinematics of a URDF tree in numpy: T_root_link for every link.

    Hand-written (about 50 lines) because pytransform3d's UrdfTransformManager took ~1.2 ms per
    lookup here and IK verification needs FK in microseconds; pybullet is the independent check.
    """

    def __init__(self, urdf_text: str) -> None:
        root = ET.fromstring(urdf_text)
        links = [ln.get("name") for ln in root.findall("link")]
        self.joints: list[UrdfJoint] = []
        for j in root.findall("joint"):
            o = j.find("origin")
            xyz = [float(v) for v in (o.get("xyz", "0 0 0") if o is not None else "0 0 0").split()]
            rpy = [float(v) for v in (o.get("rpy", "0 0 0") if o is not None else "0 0 0").split()]
            T = np.eye(4)
            T[:3, :3] = rpy_matrix(*rpy)
            T[:3, 3] = xyz
            ax = j.find("axis")
            axis = np.array([float(v) for v in (ax.get("xyz") if ax is not None else "1 0 0").split()])
            if np.linalg.norm(axis) > 0:
                axis = axis / np.linalg.norm(axis)
            lim = j.find("limit")
            get = (lambda k, d: float(lim.get(k, d))) if lim is not None else (lambda k, d: float(d))
            self.joints.append(UrdfJoint(j.get("name"), j.get("type"), j.find("parent").get("link"),
                                         j.find("child").get("link"), T, axis,
                                         get("lower", "0"), get("upper", "0"), get("velocity", "0")))
        children = {j.child for j in self.joints}
        roots = [ln for ln in links if ln not in children]
        if len(roots) != 1:
            raise DeviceError(f"URDF must have exactly one root link, found {roots}")
        self.root = roots[0]
        self._order = self._topological(self.root)
        self.movable = [j.name for j in self._order if j.kind != "fixed"]
        self.link_names = [self.root] + [j.child for j in self._order]
        self._by_name = {j.name: j for j in self.joints}

    def _topological(self, root: str) -> list[UrdfJoint]:
        by_parent: dict[str, list[UrdfJoint]] = {}
        for j in self.joints:
            by_parent.setdefault(j.parent, []).append(j)
        order, stack = [], [root]
        while stack:
            link = stack.pop()
            for j in by_parent.get(link, []):
                order.append(j)
                stack.append(j.child)
        return order

    def joint(self, name: str) -> UrdfJoint:
        return self._by_name[name]

    def ancestors(self, link: str) -> set[str]:
        """Names of the joints between the root and ``link``."""
        parent_joint = {j.child: j for j in self.joints}
        out = set()
        while link in parent_joint:
            out.add(parent_joint[link].name)
            link = parent_joint[link].parent
        return out

    def fk(self, q: Mapping[str, float]) -> dict[str, np.ndarray]:
        """T_root_link for every link; joints missing from ``q`` are at 0."""
        return self.fk_axes(q)[0]

    def fk_axes(self, q: Mapping[str, float]) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        """FK plus, per movable joint, its frame T_root_jointframe (the axis before the joint's motion)."""
        out = {self.root: np.eye(4)}
        frames: dict[str, np.ndarray] = {}
        for j in self._order:
            T = out[j.parent] @ j.origin
            frames[j.name] = T
            v = float(q.get(j.name, 0.0))
            if j.kind in ("revolute", "continuous") and v != 0.0:
                M = np.eye(4)
                M[:3, :3] = axis_angle(j.axis, v)
                T = T @ M
            elif j.kind == "prismatic" and v != 0.0:
                M = np.eye(4)
                M[:3, 3] = j.axis * v
                T = T @ M
            out[j.child] = T
        return out, frames

    def jacobian(self, q: Mapping[str, float], link: str, joints: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
        """(T_root_link, 6 x len(joints) geometric Jacobian [linear; angular] in the root frame)."""
        poses, frames = self.fk_axes(q)
        T = poses[link]
        J = np.zeros((6, len(joints)))
        upstream = self.ancestors(link)
        for c, name in enumerate(joints):
            j = self.joint(name)
            if name not in upstream:
                continue
            F = frames[name]
            axis = F[:3, :3] @ j.axis
            if j.kind == "prismatic":
                J[:3, c] = axis
            elif j.kind in ("revolute", "continuous"):
                J[:3, c] = np.cross(axis, T[:3, 3] - F[:3, 3])
                J[3:, c] = axis
        return T, J


class SerialPath:
    """The joints from the root to one link, compiled for fast FK and Jacobians of that link only.

    ``variables`` names the joints that are unknowns (their column order in q); other movable joints
    on the path are held at the values in ``fixed``.
    """

    def __init__(self, chain: UrdfChain, link: str, variables: Sequence[str], fixed: Mapping[str, float] | None = None):
        parent_joint = {j.child: j for j in chain.joints}
        steps, cur = [], link
        while cur in parent_joint:
            steps.append(parent_joint[cur])
            cur = parent_joint[cur].parent
        steps.reverse()
        index = {n: i for i, n in enumerate(variables)}
        fixed = dict(fixed or {})
        self.n = len(variables)
        # Each step: (origin, axis, kind, column or -1, fixed value)
        self._steps = [(j.origin, j.axis, j.kind, index.get(j.name, -1), float(fixed.get(j.name, 0.0)))
                       for j in steps]

    def _motion(self, axis: np.ndarray, kind: str, v: float) -> np.ndarray | None:
        if v == 0.0 or kind == "fixed":
            return None
        M = np.eye(4)
        if kind == "prismatic":
            M[:3, 3] = axis * v
        else:
            M[:3, :3] = axis_angle(axis, v)
        return M

    def fk(self, q: Sequence[float]) -> np.ndarray:
        T = np.eye(4)
        for origin, axis, kind, col, value in self._steps:
            T = T @ origin
            M = self._motion(axis, kind, q[col] if col >= 0 else value)
            if M is not None:
                T = T @ M
        return T

    def fk_jacobian(self, q: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
        """(T_root_link, 6 x n geometric Jacobian [linear; angular] in the root frame)."""
        T = np.eye(4)
        axes = []
        for origin, axis, kind, col, value in self._steps:
            T = T @ origin
            if col >= 0:
                axes.append((col, kind, T[:3, :3] @ axis, T[:3, 3].copy()))
            M = self._motion(axis, kind, q[col] if col >= 0 else value)
            if M is not None:
                T = T @ M
        J = np.zeros((6, self.n))
        if axes:
            cols = np.array([c for c, _, _, _ in axes])
            A = np.array([a for _, _, a, _ in axes])
            O = np.array([o for _, _, _, o in axes])
            revolute = np.array([k != "prismatic" for _, k, _, _ in axes])
            lever = T[:3, 3] - O
            linear = np.where(revolute[:, None], np.cross(A, lever), A)  # one vectorised cross product
            J[:3, cols] = linear.T
            J[3:, cols] = (A * revolute[:, None]).T
        return T, J



def dh_jacobian(table: DHTable, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(T_base_tip, 6 x n geometric Jacobian [linear; angular]): joint i moves about/along z of DH frame i
    (modified DH)."""
    Ts = table.frames(q)
    tip = Ts[-1]
    J = np.zeros((6, table.n))
    for i, (joint, F) in enumerate(zip(table.joints, Ts[:-1])):
        z = F[:3, 2]
        if joint.kind == "prismatic":
            J[:3, i] = z
        else:
            J[:3, i] = np.cross(z, tip[:3, 3] - F[:3, 3])
            J[3:, i] = z
    return tip, J


def body_indices(client: int, body: int) -> tuple[dict[str, int], dict[str, int]]:
    """pybullet's (joint name -> joint index, child link name -> link index) for a body."""
    import pybullet as p

    joints, links = {}, {}
    for i in range(p.getNumJoints(body, physicsClientId=client)):
        info = p.getJointInfo(body, i, physicsClientId=client)
        joints[info[1].decode()] = i
        links[info[12].decode()] = i
    return joints, links



def dh_fk_batch(alpha: np.ndarray, a: np.ndarray, theta: np.ndarray, d: np.ndarray, prismatic: np.ndarray,
                Q: np.ndarray, T_last_tip: np.ndarray) -> np.ndarray:
    """T_base_tip (N, 4, 4) of a modified-DH chain for N joint vectors Q (N, n) in one vectorised pass.

    The parameters are plain arrays (n,) so an identification can vary them without building tables;
    ``prismatic`` (bool, n) says which joints add q to d instead of theta.  Equal to ``DHTable.fk`` row by row.
    """
    Q = np.atleast_2d(np.asarray(Q, float))
    N = len(Q)
    T = np.broadcast_to(np.eye(4), (N, 4, 4)).copy()
    for i in range(len(alpha)):
        th = theta[i] + np.where(prismatic[i], 0.0, Q[:, i])
        dd = d[i] + np.where(prismatic[i], Q[:, i], 0.0)
        ca, sa = math.cos(alpha[i]), math.sin(alpha[i])
        ct, st = np.cos(th), np.sin(th)
        M = np.zeros((N, 4, 4))
        M[:, 0, 0], M[:, 0, 1], M[:, 0, 3] = ct, -st, a[i]
        M[:, 1, 0], M[:, 1, 1], M[:, 1, 2], M[:, 1, 3] = st * ca, ct * ca, -sa, -sa * dd
        M[:, 2, 0], M[:, 2, 1], M[:, 2, 2], M[:, 2, 3] = st * sa, ct * sa, ca, ca * dd
        M[:, 3, 3] = 1.0
        T = T @ M
    return T @ T_last_tip


def dh_arrays(table: DHTable) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(alpha, a, theta, d, prismatic) of a table, for :func:`dh_fk_batch`."""
    rows = table.joints
    return (np.array([j.alpha for j in rows]), np.array([j.a for j in rows]), np.array([j.theta for j in rows]),
            np.array([j.d for j in rows]), np.array([j.kind == "prismatic" for j in rows]))
