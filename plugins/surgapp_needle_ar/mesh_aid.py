"""The navigation aid (paper 003, "Navigation aid", Fig. 10-12): the needle's plane cut with the registered
organ mesh, the cut lines the camera can see, and the needle's distance to the surface.

The mesh (an OBJ / STL / PLY / VTK file, or the simulation's organ) sits in the registry at ``mesh_frame``;
the camera pose comes from hybrid tracking.  Of several cut polylines the one nearest the needle is kept
(the paper's rule); the visibility filter hides a line when a face lies between the camera and either end.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from surgapp.render.mesh_cut import MeshCutter, load_mesh, polylines
from surgapp.vision.circle_pose import CirclePose


@dataclass(frozen=True)
class AidResult:
    """The cut in the camera frame: every segment (M, 2, 3), which are visible, the kept polyline (camera
    frame, (K, 3)) and the needle's distances (m) to the surface: arc end points and nearest arc point."""

    segments_cam: np.ndarray
    visible: np.ndarray
    line_cam: np.ndarray
    end_distances_m: np.ndarray
    min_distance_m: float


class MeshAid:
    """Cuts and visibility on one registered mesh."""

    def __init__(self, path: str, *, scale: float = 1.0, where: str = "params.mesh") -> None:
        self.cutter = MeshCutter(load_mesh(path, scale=scale, where=where))
        self.path = path

    def update(self, T_mesh_cam: np.ndarray, pose: CirclePose, arc_cam: np.ndarray, ends_cam: np.ndarray) -> AidResult:
        """The aid for a needle ``pose`` (camera frame) seen from the camera at ``T_mesh_cam``."""
        R, t = T_mesh_cam[:3, :3], T_mesh_cam[:3, 3]
        origin, normal = R @ pose.center + t, R @ pose.normal
        segs = self.cutter.cut(origin, normal)
        visible = self.cutter.visible(segs, t) if len(segs) else np.zeros(0, bool)
        line = np.zeros((0, 3))
        kept = polylines(segs[visible]) if visible.any() else []
        if kept:
            line = min(kept, key=lambda pl: float(np.min(np.linalg.norm(pl - origin, axis=1))))
        to_cam = lambda P: (np.asarray(P).reshape(-1, 3) - t) @ R  # mesh frame -> camera frame
        ends_mesh = ends_cam @ R.T + t
        arc_mesh = arc_cam @ R.T + t
        return AidResult(to_cam(segs).reshape(-1, 2, 3), visible, to_cam(line),
                         self.cutter.distance(ends_mesh), float(np.min(self.cutter.distance(arc_mesh))))
