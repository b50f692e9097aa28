"""Workspace sampling (paper 001, Sec. IV-B): layers of camera positions on spheres around the target.

Each layer is a ``grid x grid`` section of a sphere of radius ``distance`` centred on the target, the
camera always aimed at the target centre.  A position is named by its layer distance and two view
angles: theta, a rotation about the robot base's x axis, and phi, about its y axis, both measured from
the camera looking vertically down (as in the paper's Fig. 4).  Adjacent positions differ by
``step_deg`` of camera rotation.

Frames: the *approach* frame ``A`` has its origin at the target centre and axes parallel to the robot
base (z up).  ``T_A_cam(theta, phi, d) = R_x(theta) R_y(phi) * [R0 | d e_z]`` where R0 points the camera
(OpenCV convention: z forward, y down) straight down with its x along base x.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from surgapp.errors import ConfigError, MotionRefused
from surgapp.geometry import compose, invert, make_T

#: Camera looking straight down: camera x = base x, camera y = -base y, camera z (view) = -base z.
R_DOWN = np.diag([1.0, -1.0, -1.0])


@dataclass(frozen=True)
class SamplingGrid:
    """The sampling grid: layer distances (m), positions per side, angle step (deg), frames per position."""

    distances: tuple[float, ...] = (0.35, 0.40, 0.45, 0.50, 0.55, 0.60)
    grid: int = 7
    step_deg: float = 5.0
    frames_per_position: int = 20

    def __post_init__(self) -> None:
        if not self.distances or any(d <= 0.05 for d in self.distances):
            raise ConfigError(f"workspace layer distances must be > 0.05 m, got {list(self.distances)}")
        if self.grid < 1:
            raise ConfigError(f"workspace grid must be >= 1 positions per side, got {self.grid}")
        if self.frames_per_position < 1:
            raise ConfigError(f"frames per position must be >= 1, got {self.frames_per_position}")
        if self.step_deg * (self.grid - 1) / 2 >= 80:
            raise ConfigError(f"grid {self.grid} x step {self.step_deg} deg reaches beyond 80 deg off axis")

    @staticmethod
    def layers(first: float, last: float, spacing: float) -> tuple[float, ...]:
        """Distances first, first + spacing, ... up to last (inclusive, mm-rounded)."""
        if spacing <= 0 or last < first:
            raise ConfigError(f"layers: need first <= last and spacing > 0, got {first}, {last}, {spacing}")
        n = int(round((last - first) / spacing)) + 1
        return tuple(round(first + i * spacing, 6) for i in range(n))

    def angles(self) -> np.ndarray:
        """View angles (deg) along one side: symmetric about 0, ``step_deg`` apart."""
        half = (self.grid - 1) / 2
        return (np.arange(self.grid) - half) * self.step_deg


@dataclass(frozen=True)
class Position:
    """One sampling position: indices, distance (m), view angles (deg) and the camera pose in frame A."""

    layer: int
    row: int  # theta index
    col: int  # phi index
    distance: float
    theta_deg: float
    phi_deg: float
    T_A_cam: tuple[tuple[float, ...], ...] = field(repr=False)

    @property
    def key(self) -> str:
        return f"L{self.layer}-r{self.row}-c{self.col}"

    @property
    def direction(self) -> tuple[int, int]:
        return self.row, self.col

    def T(self) -> np.ndarray:
        return np.array(self.T_A_cam, dtype=float)


def T_A_cam(theta_deg: float, phi_deg: float, distance: float) -> np.ndarray:
    """Camera pose in the approach frame for the view angles and distance (camera aimed at the origin)."""
    R = Rotation.from_euler("xy", [theta_deg, phi_deg], degrees=True).as_matrix()  # R_x(theta) @ R_y(phi)
    return make_T(R @ R_DOWN, R @ np.array([0.0, 0.0, distance]))


def positions(spec: SamplingGrid) -> list[Position]:
    """Every position of the grid, layer by layer, row (theta) by column (phi)."""
    out = []
    angles = spec.angles()
    for li, d in enumerate(spec.distances):
        for r, th in enumerate(angles):
            for c, ph in enumerate(angles):
                T = T_A_cam(th, ph, d)
                out.append(Position(li, r, c, float(d), float(th), float(ph), _tup(T)))
    return out


def approach_frame(T_base_target: np.ndarray, target_center: np.ndarray | None = None) -> np.ndarray:
    """T_base_A: origin at the target centre (target frame coordinates), axes parallel to the base."""
    centre = np.zeros(3) if target_center is None else np.asarray(target_center, float)
    p = (np.asarray(T_base_target, float) @ np.append(centre, 1.0))[:3]
    return make_T(np.eye(3), p)


@dataclass(frozen=True)
class Reach:
    """Whether the robot reaches a position with its wrist camera; the achieved camera pose if so."""

    key: str
    reachable: bool
    T_base_cam: tuple[tuple[float, ...], ...] | None
    joints: tuple[float, ...] | None
    reason: str = ""


def plan_reach(robot, T_base_A: np.ndarray, T_tool_cam: np.ndarray, items: list[Position],
               *, tol_m: float = 2e-3, tol_deg: float = 1.0) -> list[Reach]:
    """Solve IK for every position's tool pose (camera pose composed with the mount's inverse).

    The achieved camera pose comes from the robot's FK at the IK solution, so the rendered views are
    exactly where the arm puts the camera.  Unreachable positions are kept with the robot's reason.
    """
    from surgapp.geometry import rotation_error_deg

    out = []
    T_cam_tool = invert(T_tool_cam)
    for pos in items:
        T_base_cam = compose(T_base_A, pos.T())
        T_base_tool = compose(T_base_cam, T_cam_tool)
        try:
            q = np.asarray(robot.ik(T_base_tool), float)
        except MotionRefused as exc:
            out.append(Reach(pos.key, False, None, None, str(exc)))
            continue
        T_reached = compose(robot.fk(q)[robot.tool_link], T_tool_cam)
        dp = float(np.linalg.norm(T_reached[:3, 3] - T_base_cam[:3, 3]))
        dr = float(rotation_error_deg(T_reached[:3, :3], T_base_cam[:3, :3]))
        if dp > tol_m or dr > tol_deg:
            out.append(Reach(pos.key, False, None, None,
                             f"IK converged {dp * 1000:.1f} mm / {dr:.1f} deg away from the requested pose"))
            continue
        out.append(Reach(pos.key, True, _tup(T_reached), tuple(float(v) for v in q)))
    return out


def _tup(T: np.ndarray) -> tuple[tuple[float, ...], ...]:
    return tuple(tuple(float(v) for v in row) for row in np.asarray(T, float))
