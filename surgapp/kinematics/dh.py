"""Denavit-Hartenberg kinematics for the simulated da Vinci PSM: tables, forward kinematics, URDF.

Convention: *modified* (Craig) DH, as in the dVRK's ``psm.json``: the transform from frame i-1 to
frame i is ``Rx(alpha_i) Tx(a_i) Rz(theta_i) Tz(d_i)``; a revolute joint adds q to ``theta``, a
prismatic one adds q to ``d``.  Frame 0 is the PSM base at the remote centre of motion (RCM).

Two tables describe one simulated arm: the *nominal* one (the dVRK's published values, what the
robot's controller believes) and the *true* one (nominal plus offsets of the size paper 004 Table I
measured, what pybullet renders and the tracker sees).  The dvrk_calib plugin identifies the
difference.  Written by hand because the chain is five lines of numpy and no maintained library
builds a pybullet URDF from a DH table.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Mapping, Sequence
from xml.sax.saxutils import quoteattr

import numpy as np

DH_FIELDS = ("alpha", "a", "theta", "d")


@dataclass(frozen=True)
class DHJoint:
    """One row of a modified-DH table plus the joint's limits (rad or m) and speed limit (rad/s or m/s)."""

    name: str
    kind: str  # "revolute" | "prismatic"
    alpha: float
    a: float
    theta: float  # constant part of theta (the offset for a revolute joint)
    d: float  # constant part of d (the offset for a prismatic joint)
    lower: float
    upper: float
    max_velocity: float

    def __post_init__(self) -> None:
        if self.kind not in ("revolute", "prismatic"):
            raise ValueError(f"DH joint {self.name!r}: kind must be 'revolute' or 'prismatic', got {self.kind!r}")
        if not self.lower < self.upper:
            raise ValueError(f"DH joint {self.name!r}: lower limit {self.lower} must be below upper {self.upper}")

    def transform(self, q: float) -> np.ndarray:
        """T_{i-1,i} at joint value q."""
        theta = self.theta + (q if self.kind == "revolute" else 0.0)
        d = self.d + (q if self.kind == "prismatic" else 0.0)
        return modified_dh(self.alpha, self.a, theta, d)

    def fixed_part(self) -> np.ndarray:
        """The joint's transform at q = 0; the motion is then about / along the child frame's z axis."""
        return self.transform(0.0)


@dataclass(frozen=True)
class DHTable:
    """A serial chain in modified DH plus a fixed tool-tip transform after the last joint."""

    joints: tuple[DHJoint, ...]
    tip: tuple[float, ...]  # T_last_tip flattened row-major (16 values), a tuple so the table stays hashable

    @property
    def n(self) -> int:
        return len(self.joints)

    @property
    def T_last_tip(self) -> np.ndarray:
        return np.array(self.tip, dtype=float).reshape(4, 4)

    @property
    def names(self) -> list[str]:
        return [j.name for j in self.joints]

    @property
    def limits(self) -> np.ndarray:
        return np.array([[j.lower, j.upper] for j in self.joints], dtype=float)

    def frames(self, q: Sequence[float]) -> list[np.ndarray]:
        """T_base_i for i = 1..n (the DH frames after each joint) followed by T_base_tip."""
        q = np.asarray(q, dtype=float).reshape(-1)
        if q.size != self.n:
            raise ValueError(f"DH chain has {self.n} joints, got {q.size} joint values")
        out, T = [], np.eye(4)
        for joint, qi in zip(self.joints, q):
            T = T @ joint.transform(qi)
            out.append(T)
        out.append(T @ self.T_last_tip)
        return out

    def fk(self, q: Sequence[float]) -> np.ndarray:
        """T_base_tip at q."""
        return self.frames(q)[-1]

    def with_offsets(self, offsets: Mapping[int, Mapping[str, float]]) -> "DHTable":
        """A copy with ``offsets[j][field]`` added (j is the 1-based joint number, field one of alpha/a/theta/d)."""
        joints = list(self.joints)
        for j, delta in offsets.items():
            if not 1 <= int(j) <= self.n:
                raise ValueError(f"DH offset for joint {j}: joints are numbered 1..{self.n}")
            unknown = set(delta) - set(DH_FIELDS)
            if unknown:
                raise ValueError(f"DH offset for joint {j}: unknown field(s) {sorted(unknown)}; "
                                 f"valid: {', '.join(DH_FIELDS)}")
            row = joints[int(j) - 1]
            joints[int(j) - 1] = replace(row, **{f: getattr(row, f) + float(v) for f, v in delta.items()})
        return replace(self, joints=tuple(joints))

    def offsets_from(self, other: "DHTable") -> dict[int, dict[str, float]]:
        """Per joint (1-based), ``self - other`` for each DH field (only non-zero entries)."""
        if other.n != self.n:
            raise ValueError(f"tables differ in length ({self.n} vs {other.n})")
        out: dict[int, dict[str, float]] = {}
        for j, (mine, theirs) in enumerate(zip(self.joints, other.joints), start=1):
            diff = {f: getattr(mine, f) - getattr(theirs, f) for f in DH_FIELDS}
            diff = {f: v for f, v in diff.items() if abs(v) > 0.0}
            if diff:
                out[j] = diff
        return out

    def as_dict(self) -> dict:
        """Plain data (for recordings and results): rows, limits and the tip transform."""
        return {"convention": "modified",
                "joints": [{"name": j.name, "kind": j.kind, **{f: getattr(j, f) for f in DH_FIELDS},
                            "lower": j.lower, "upper": j.upper} for j in self.joints],
                "T_last_tip": self.T_last_tip.tolist()}


def modified_dh(alpha: float, a: float, theta: float, d: float) -> np.ndarray:
    """Rx(alpha) Tx(a) Rz(theta) Tz(d) as a 4x4 matrix."""
    ca, sa, ct, st = math.cos(alpha), math.sin(alpha), math.cos(theta), math.sin(theta)
    return np.array([[ct, -st, 0.0, a],
                     [st * ca, ct * ca, -sa, -sa * d],
                     [st * sa, ct * sa, ca, ca * d],
                     [0.0, 0.0, 0.0, 1.0]])


# --- the dVRK PSM ------------------------------------------------------------------------------

#: dVRK psm.json + large needle driver: l_RCC and the tool length (m), pitch-to-yaw distance (m).
PSM_L_RCC = 0.4318
PSM_TOOL_LENGTH = 0.4162
PSM_PITCH_TO_YAW = 0.0091
PSM_TIP_ROTATION = ((0.0, -1.0, 0.0), (0.0, 0.0, 1.0), (-1.0, 0.0, 0.0))
PSM_JAW_LIMITS = (math.radians(-20.0), math.radians(80.0))
JAW_MAX_VELOCITY = math.radians(180)
#: The blades (large needle driver size, m): length from the jaw pivot (the tool tip), width, thickness.
JAW_LENGTH, JAW_WIDTH, JAW_THICKNESS = 0.010, 0.0024, 0.0012


def psm_nominal_table() -> DHTable:
    """The standard dVRK PSM (modified DH, base at the RCM), as in the dVRK's own kinematics files."""
    pi2, deg = math.pi / 2, math.radians
    joints = (
        DHJoint("outer_yaw", "revolute", pi2, 0.0, pi2, 0.0, deg(-91), deg(91), deg(90)),
        DHJoint("outer_pitch", "revolute", -pi2, 0.0, -pi2, 0.0, deg(-53), deg(53), deg(90)),
        DHJoint("insertion", "prismatic", pi2, 0.0, 0.0, -PSM_L_RCC, 0.0, 0.24, 0.1),
        DHJoint("outer_roll", "revolute", 0.0, 0.0, 0.0, PSM_TOOL_LENGTH, deg(-260), deg(260), deg(180)),
        DHJoint("outer_wrist_pitch", "revolute", -pi2, 0.0, -pi2, 0.0, deg(-80), deg(80), deg(180)),
        DHJoint("outer_wrist_yaw", "revolute", -pi2, PSM_PITCH_TO_YAW, -pi2, 0.0, deg(-80), deg(80), deg(180)),
    )
    T = np.eye(4)
    T[:3, :3] = PSM_TIP_ROTATION
    return DHTable(joints=joints, tip=tuple(T.reshape(-1)))


#: Where paper 004's identified offsets sit in the dVRK modified-DH chain (dvrk.md), SI units.
PAPER_004_OFFSETS: dict[int, dict[str, float]] = {
    2: {"alpha": 0.0062, "a": 0.00574, "theta": 0.022, "d": -0.00297},
    3: {"alpha": 0.010, "a": 0.00112, "d": -0.00741},
}
#: Size (rad) of the wrist theta offsets the presets add (alpha: a third of it): without them no
#: method shows the paper's 3.2 degree rotation error (dvrk.md).
WRIST_OFFSET = 0.03

OFFSET_PRESETS = ("paper", "random", "none")


def psm_true_offsets(preset: str = "paper", *, seed: int = 0, scale: float = 1.0) -> dict[int, dict[str, float]]:
    """The offsets the simulated PSM's *true* table carries over the nominal one.

    ``paper``: paper 004's joint 2-3 values exactly, plus seeded wrist offsets on joints 4-6: theta
    of WRIST_OFFSET, alpha (joints 5-6) of a third of it, each times U(0.5, 1.5) with a random sign, so
    every seed gets offsets of that size (a normal draw can come out near zero and hide the error the
    paper saw).  ``random``: every joint 2-3 value redrawn the same way around the paper's magnitude,
    wrist as for ``paper``.  ``none``: true == nominal.  ``scale`` multiplies everything (0 turns the
    offsets off).
    """
    if preset not in OFFSET_PRESETS:
        raise ValueError(f"unknown DH offset preset {preset!r}; valid: {', '.join(OFFSET_PRESETS)}")
    if preset == "none":
        return {}
    rng = np.random.default_rng(seed)

    def around(size: float) -> float:
        return float(size * rng.uniform(0.5, 1.5) * rng.choice([-1.0, 1.0]))

    out = {j: dict(v) for j, v in PAPER_004_OFFSETS.items()}
    if preset == "random":
        out = {j: {f: around(v) for f, v in row.items()} for j, row in out.items()}
    for j in (4, 5, 6):
        out[j] = {"theta": around(WRIST_OFFSET)}
        if j > 4:
            out[j]["alpha"] = around(WRIST_OFFSET / 3)
    return {j: {f: float(v) * scale for f, v in row.items()} for j, row in out.items()}


# --- URDF generation -----------------------------------------------------------------------------

def _origin(T: np.ndarray) -> str:
    """A URDF <origin> for a rigid transform (rpy = fixed-axis roll, pitch, yaw; URDF's convention)."""
    import warnings

    from scipy.spatial.transform import Rotation

    with warnings.catch_warnings():  # gimbal lock only makes the angles non-unique; they stay exact
        warnings.simplefilter("ignore", UserWarning)
        rpy = Rotation.from_matrix(T[:3, :3]).as_euler("xyz")
    xyz = " ".join(f"{v:.12g}" for v in T[:3, 3])
    return f'<origin xyz="{xyz}" rpy="{" ".join(f"{v:.12g}" for v in rpy)}"/>'


def _cylinder_between(p0: np.ndarray, p1: np.ndarray, radius: float, material: str, collide: bool = True) -> str:
    """A visual (and, with ``collide``, collision) cylinder from p0 to p1 in the link's frame."""
    axis = p1 - p0
    length = float(np.linalg.norm(axis))
    if length < 1e-4:
        return ""
    z = axis / length
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, np.cross(z, x), z])
    T[:3, 3] = (p0 + p1) / 2
    geom = f'<geometry><cylinder radius="{radius:.6g}" length="{length:.6g}"/></geometry>'
    collision = f"<collision>{_origin(T)}{geom}</collision>" if collide else ""
    return f"<visual>{_origin(T)}{geom}<material name={quoteattr(material)}/></visual>{collision}"


_INERTIAL = ('<inertial><origin xyz="0 0 0" rpy="0 0 0"/><mass value="0.05"/>'
             '<inertia ixx="1e-5" ixy="0" ixz="0" iyy="1e-5" iyz="0" izz="1e-5"/></inertial>')
_MATERIALS = ('<material name="psm_grey"><color rgba="0.72 0.72 0.75 1"/></material>'
              '<material name="psm_dark"><color rgba="0.15 0.15 0.17 1"/></material>'
              '<material name="psm_rcm"><color rgba="0.9 0.2 0.2 1"/></material>')


def psm_urdf(table: DHTable, prefix: str = "psm_", *, shaft_radius: float = 0.0042,
             jaw_collision: bool = True) -> tuple[str, list[str], list[str]]:
    """URDF text for a PSM built from ``table`` (the table pybullet should render: the *true* one).

    Link frames are exactly the DH frames: each joint's <origin> is its transform at q = 0 and its
    axis is the child's z (modified DH moves about / along the child frame's z).  Returns the text,
    the link names in pybullet's link-index order (links 0..n-1 are the DH frames 1..n, then the
    tool tip, then the two jaw blades) and the URDF joint names in the same order.  The shaft and, with
    ``jaw_collision``, the blades collide (a grasp is the blades' contacts with the grasped body).
    """
    links = [f"{prefix}{j.name}" for j in table.joints]
    tip, jaw_a, jaw_b = f"{prefix}tool_tip", f"{prefix}jaw_left", f"{prefix}jaw_right"
    base = f"{prefix}base"
    parts = [f'<?xml version="1.0"?><robot name={quoteattr(prefix.rstrip("_") or "psm")}>', _MATERIALS,
             f'<link name="{base}">{_INERTIAL}<visual><geometry><sphere radius="0.004"/></geometry>'
             f'<material name="psm_rcm"/></visual></link>']
    joint_names: list[str] = []
    parent = base
    fixed = [j.fixed_part() for j in table.joints] + [table.T_last_tip]
    for i, (joint, link) in enumerate(zip(table.joints, links)):
        # Draw the segment to the next frame's origin, unless a prismatic joint makes its length vary.
        last = i + 1 == table.n
        nxt = fixed[i + 1][:3, 3] if last or table.joints[i + 1].kind == "revolute" else np.zeros(3)
        material = "psm_grey" if i + 1 <= 4 else "psm_dark"
        radius = shaft_radius if i + 1 <= 4 else shaft_radius * 0.8
        # Only the shaft collides (occludes tracker rays); the small wrist parts would hide a tip marker.
        visual = _cylinder_between(np.zeros(3), nxt, radius, material, collide=i + 1 <= 3)
        parts.append(f'<link name="{link}">{_INERTIAL}{visual}</link>')
        limit = (f'<limit lower="{joint.lower:.12g}" upper="{joint.upper:.12g}" effort="100" '
                 f'velocity="{joint.max_velocity:.6g}"/>')
        parts.append(f'<joint name="{link}_joint" type="{joint.kind}">{_origin(joint.fixed_part())}'
                     f'<parent link="{parent}"/><child link="{link}"/><axis xyz="0 0 1"/>{limit}</joint>')
        joint_names.append(f"{link}_joint")
        parent = link
    parts.append(f'<link name="{tip}">{_INERTIAL}</link>')
    parts.append(f'<joint name="{tip}_joint" type="fixed">{_origin(table.T_last_tip)}'
                 f'<parent link="{parent}"/><child link="{tip}"/></joint>')
    joint_names.append(f"{tip}_joint")
    # Two jaw blades opening symmetrically about the tip's x axis; pybullet has no mimic joints, so
    # the robot sets the second blade to the negated half angle itself.
    # Each blade also collides as a box on its own side of the closing plane (the grasp trials' contacts):
    # opening turns blade a's far end toward -y, so it is the -y half; closed, the two meet at y = 0.
    lo, hi = PSM_JAW_LIMITS
    for blade, sign in ((jaw_a, 1.0), (jaw_b, -1.0)):
        vis = _cylinder_between(np.zeros(3), np.array([0.0, 0.0, JAW_LENGTH]), 0.0012, "psm_dark", collide=False)
        box = np.eye(4)
        box[:3, 3] = (0.0, -sign * JAW_THICKNESS / 2, JAW_LENGTH / 2)
        col = (f'<collision>{_origin(box)}<geometry><box size="{JAW_WIDTH:.6g} {JAW_THICKNESS:.6g} '
               f'{JAW_LENGTH:.6g}"/></geometry></collision>') if jaw_collision else ""
        parts.append(f'<link name="{blade}">{_INERTIAL}{vis}{col}</link>')
        parts.append(f'<joint name="{blade}_joint" type="revolute"><origin xyz="0 0 0" rpy="0 0 0"/>'
                     f'<parent link="{tip}"/><child link="{blade}"/><axis xyz="{sign:g} 0 0"/>'
                     f'<limit lower="{lo / 2:.12g}" upper="{hi / 2:.12g}" effort="10" velocity="3"/></joint>')
        joint_names.append(f"{blade}_joint")
    parts.append("</robot>")
    return "".join(parts), links + [tip, jaw_a, jaw_b], joint_names
