"""What the GUI's AR view shows while the workspace sampling renders in worker processes.

Every few frames (``surgapp.session.preview.due``) a worker sends the rendered frame with the first
configuration's keypoints and RANSAC inliers and a line naming the view; batch runs send nothing.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from surgapp.session import preview

CAMERA = "sampling"
TEXT_AT = (10, 60)  # below the plugin's own R and state lines (10, 10) and (10, 34)
MAX_POINTS = 400  # keypoints drawn per frame (a KAZE frame can hold thousands)


def offer(img: np.ndarray, K: np.ndarray, dist: np.ndarray, estimates: dict[str, Any], title: str,
          T_world_cam: np.ndarray | None = None) -> None:
    """Send this frame (and where the camera was) to the live view if one is due (cheap no-op otherwise)."""
    if not preview.due():
        return
    from surgapp.plugin.visuals import Overlay2D, Text, as_points
    name, est = next(iter(estimates.items()))
    found = f"pose from {est.n_inliers} inliers" if est.ok else (est.reason or "no pose")
    items = [Text("glenoid/sampling", f"{title} · {name}: {est.n_keypoints} keypoints, {found}", TEXT_AT, size=15),
             Overlay2D("glenoid/keypoints", CAMERA, points=as_points(np.asarray(est.keypoints_px)[:MAX_POINTS]),
                       color=(120, 170, 120))]
    if est.ok:
        items.append(Overlay2D("glenoid/inliers", CAMERA, points=as_points(est.inlier_image_pts[:MAX_POINTS]),
                               color=(0, 255, 0)))
    preview.send(img, K, dist, CAMERA, items, T_world_camera=T_world_cam)
