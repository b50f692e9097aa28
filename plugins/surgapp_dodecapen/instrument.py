"""The virtual laparoscopic instrument (paper 002, IV-B end): a tool pivoting about a fixed incision point.

The pen's tip drives the tooltip: 3 translational DOF, ``tooltip = home + scale * R_map (tip - tip_home)``
(``home`` = incision + offset, ``tip_home`` = the pen tip when tracking started, ``R_map`` = the scope's
orientation, so moving the pen to the right in its camera moves the tool to the right on the scope screen),
and 1 rotational DOF: the pen's roll about its own axis becomes the tool's roll about its shaft.  The shaft
always passes through the incision point (the kinematic constraint of MIS); the insertion depth is clamped
to the shaft's length.  Jaws open by a key or, optionally, when the roll goes beyond a threshold.

``InstrumentMapping.update`` gives ``T_world_instrument`` (origin at the tooltip, z along the shaft toward
the tip); ``tool_visuals`` is the VTK mesh as plain visuals (shaft, two jaws) that the AR view and the 3D view
draw through the registry; ``draw_tool`` is the same geometry projected onto a scope image (the recording).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from surgapp.plugin.visuals import Mesh


@dataclass(frozen=True)
class InstrumentSettings:
    incision: tuple[float, float, float] = (0.0, 0.0, 0.0)  # world (m)
    offset: tuple[float, float, float] = (0.0, 0.0, -0.08)  # tooltip home relative to the incision (world, m)
    scale: float = 1.0
    shaft_length: float = 0.30
    shaft_radius: float = 0.0025
    jaw_length: float = 0.015
    max_jaw_deg: float = 35.0
    roll_opens_jaws_deg: float = 0.0  # 0: jaws by key only; else |roll| beyond this opens them


@dataclass
class InstrumentState:
    T_world_instrument: np.ndarray
    depth_m: float  # incision to tooltip
    roll_deg: float
    jaw_deg: float
    clamped: bool


@dataclass
class InstrumentMapping:
    """Maps the tracked pen (tip position and orientation in the pen camera) to the virtual tool."""

    settings: InstrumentSettings
    R_map: np.ndarray = field(default_factory=lambda: np.eye(3))  # pen-camera axes -> world axes
    tip_home: np.ndarray | None = None
    R_home: np.ndarray | None = None
    jaw_key: bool = False
    incision: np.ndarray | None = None  # overrides settings.incision (tracked incision)

    def reset(self) -> None:
        self.tip_home = self.R_home = None

    def update(self, T_camera_pen: np.ndarray, tip_pen: np.ndarray) -> InstrumentState:
        """The tool for one pen pose (T_camera_pen, tip in the pen frame)."""
        s = self.settings
        tip = T_camera_pen[:3, :3] @ tip_pen + T_camera_pen[:3, 3]
        if self.tip_home is None:
            self.tip_home, self.R_home = tip.copy(), T_camera_pen[:3, :3].copy()
        incision = np.asarray(self.incision if self.incision is not None else s.incision, dtype=float)
        target = incision + np.asarray(s.offset) + s.scale * (self.R_map @ (tip - self.tip_home))
        along = target - incision
        depth = float(np.linalg.norm(along))
        z = along / depth if depth > 1e-9 else np.array([0.0, 0.0, -1.0])
        clamped = not (0.005 <= depth <= s.shaft_length)
        depth = float(np.clip(depth, 0.005, s.shaft_length))
        roll = _roll_about_axis(self.R_home, T_camera_pen[:3, :3])
        x0 = np.cross([0.0, 1.0, 0.0], z) if abs(z[1]) < 0.95 else np.cross([1.0, 0.0, 0.0], z)
        x0 /= np.linalg.norm(x0)
        R = Rotation.from_rotvec(z * roll).as_matrix() @ np.column_stack([x0, np.cross(z, x0), z])
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = incision + depth * z
        jaw = s.max_jaw_deg if self.jaw_key else 0.0
        if s.roll_opens_jaws_deg > 0:
            jaw = max(jaw, float(np.clip(abs(np.degrees(roll)) - s.roll_opens_jaws_deg, 0, s.max_jaw_deg)))
        return InstrumentState(T, depth, float(np.degrees(roll)), jaw, clamped)


def _roll_about_axis(R_home: np.ndarray, R: np.ndarray) -> float:
    """The twist (rad) of R relative to R_home about the pen's own axis (its z), by swing-twist decomposition."""
    q = Rotation.from_matrix(R_home.T @ R).as_quat()  # x, y, z, w in the pen frame
    return float(2 * np.arctan2(q[2], q[3]) + np.pi) % (2 * np.pi) - np.pi


def tool_geometry(state: InstrumentState, s: InstrumentSettings) -> dict[str, list[tuple[np.ndarray, float]]]:
    """The tool as segments in its own frame: shaft (from outside the incision to the tooltip) and jaws."""
    shaft = (np.array([0.0, 0.0, -s.shaft_length]), np.zeros(3))
    a = np.radians(state.jaw_deg)
    jaws = [(np.zeros(3), s.jaw_length * np.array([np.sin(sign * a / 2), 0.0, np.cos(a / 2)])) for sign in (1, -1)]
    return {"shaft": [shaft], "jaws": jaws}


def tool_visuals(state: InstrumentState, s: InstrumentSettings, frame: str = "instrument") -> list[Mesh]:
    """Shaft and jaws as Mesh visuals attached to the registry frame ``frame`` (drawn by VTK)."""
    shaft = Mesh(key="dodecapen/instrument/shaft", frame=frame, primitive="cylinder",
                 size=(s.shaft_radius, s.shaft_length), T_frame_mesh=_offset(np.eye(3), [0, 0, -s.shaft_length / 2]),
                 color=(0.75, 0.75, 0.78))
    items = [shaft]
    a = np.radians(state.jaw_deg) / 2
    for k, sign in enumerate((1, -1)):
        R = Rotation.from_rotvec([0.0, sign * a, 0.0]).as_matrix()
        centre = R @ np.array([0.0, 0.0, s.jaw_length / 2])
        items.append(Mesh(key=f"dodecapen/instrument/jaw{k}", frame=frame, primitive="box",
                          size=(1.6 * s.shaft_radius, 0.8 * s.shaft_radius, s.jaw_length),
                          T_frame_mesh=_offset(R, centre), color=(0.55, 0.55, 0.6)))
    return items


def _offset(R: np.ndarray, t) -> tuple:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return tuple(tuple(float(v) for v in row) for row in T)


def draw_tool(image: np.ndarray, state: InstrumentState, s: InstrumentSettings, T_scope_world: np.ndarray,
              K: np.ndarray, dist: np.ndarray, *, lost: bool = False) -> np.ndarray:
    """A copy of the scope image with the tool drawn over it (shaft as a shaded band, jaws), through the
    scope's calibration; grey with "pen lost" when the pen is not tracked."""
    out = image.copy()
    T = T_scope_world @ state.T_world_instrument
    colour = (150, 150, 150) if lost else (210, 210, 215)
    for name, segments in tool_geometry(state, s).items():
        for a, b in segments:
            pts = np.linspace(a, b, 24) @ T[:3, :3].T + T[:3, 3]
            pts = pts[pts[:, 2] > 1e-3]
            if len(pts) < 2:
                continue
            px = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K, dist)[0].reshape(-1, 2)
            h, w = image.shape[:2]
            px = px[np.all(np.isfinite(px), axis=1) & (np.abs(px - [w / 2, h / 2]) < 2 * max(w, h)).all(axis=1)]
            if len(px) < 2:
                continue
            f = float(K[0, 0])
            width = max(2, int(round(2 * (s.shaft_radius if name == "shaft" else 0.6 * s.shaft_radius) * f
                                     / float(np.median(pts[:, 2])))))
            cv2.polylines(out, [np.round(px * 4).astype(np.int32)], False, (40, 40, 40), width + 2, cv2.LINE_AA, 2)
            cv2.polylines(out, [np.round(px * 4).astype(np.int32)], False, colour, width, cv2.LINE_AA, 2)
    if lost:
        cv2.putText(out, "pen lost", (20, 40), cv2.FONT_HERSHEY_SIMPLEX, 1.0, (0, 0, 255), 2, cv2.LINE_AA)
    return out
