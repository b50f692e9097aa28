"""Augmented cues (paper 003, "Augmented visualization", Fig. 8): the semi-transparent square of the needle's
plane reprojected over the video, the fitted ellipse, the pose's axes, the cut line of the navigation aid,
and a degenerate state (the plane nearly edge-on) shown as such.

``annotate`` draws them on the image recorded each frame (with the segmentation mask tinted); ``visuals``
gives the same as surgapp visuals for the GUI's AR view.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from surgapp.plugin.visuals import Overlay2D, Polyline, Status, as_points
from surgapp.vision.circle_pose import CirclePose, plane_basis
from surgapp_needle_ar.edge_on import largest_sigma
from surgapp_needle_ar.ellipse import Lens

#: the plane counts as edge-on when its normal is more than this from the line of sight
DEGENERATE_DEG = 80.0
_COLOURS = {"paper": (0, 200, 255), "ours": (255, 160, 0)}  # BGR
#: the plane square's colour (RGB, 0-1) in the AR view by where the pose came from: a band pose (the edge-on band's
#: silhouette alone, several mm uncertain) must not look like a measured one
PLANE_RGB = {"band": (1.0, 0.45, 0.0), "predicted": (0.55, 0.75, 1.0)}
MEASURED_RGB = (0.0, 1.0, 1.0)


def plane_square(pose: CirclePose, ref: np.ndarray | None = None) -> np.ndarray:
    """The square enclosing the needle's circle in its plane: 4 corners (camera frame, m)."""
    u, v = plane_basis(pose.normal, ref)
    r = pose.radius
    return np.array([pose.center + r * (su * u + sv * v) for su, sv in ((-1, -1), (1, -1), (1, 1), (-1, 1))])


def degenerate(pose: CirclePose) -> bool:
    """Is the needle's plane nearly edge-on to the camera?"""
    view = pose.center / np.linalg.norm(pose.center)
    return math.degrees(math.acos(min(1.0, abs(float(view @ pose.normal))))) > DEGENERATE_DEG


def annotate(image: np.ndarray, lens: Lens, *, results: dict, primary: str, line_cam: np.ndarray | None = None,
             text: str = "") -> np.ndarray:
    """The recorded frame: mask tinted, each method's ellipse, the primary method's plane and axes, the cut line."""
    out = image.copy()
    for method, r in results.items():
        colour = _COLOURS.get(method, (255, 255, 255))
        x0, y0, x1, y1 = r.window
        cv2.rectangle(out, (x0, y0), (x1 - 1, y1 - 1), colour, 1)
        if method == primary and r.segmentation.found:
            m = r.segmentation.mask > 0  # the mask of the segmentation's own window (a band the search window cut
            sx0, sy0, sx1, sy1 = r.segmentation.window  # is segmented again over the whole frame)
            roi = out[sy0:sy1, sx0:sx1]
            roi[m] = (0.5 * roi[m] + 0.5 * np.array([255, 0, 255])).astype(np.uint8)
        if r.fit is not None:
            pts = lens.distort_px(r.fit.ellipse.points(72))
            cv2.polylines(out, [np.round(pts).astype(np.int32)], True, colour, 1, cv2.LINE_AA)
    r = results[primary]
    if r.pose is not None:
        sq = lens.project(plane_square(r.pose))
        layer = out.copy()
        edge_on = degenerate(r.pose)
        cv2.fillPoly(layer, [np.round(sq).astype(np.int32)], (0, 0, 255) if edge_on else (255, 255, 0), cv2.LINE_AA)
        cv2.addWeighted(layer, 0.3, out, 0.7, 0, dst=out)
        band = getattr(r, "source", "") == "band"
        cv2.polylines(out, [np.round(sq).astype(np.int32)], True, (0, 115, 255) if band else (255, 255, 0),
                      2 if band else 1, cv2.LINE_AA)
        u, v = plane_basis(r.pose.normal)
        axes = lens.project(np.array([r.pose.center, r.pose.center + 0.006 * u, r.pose.center + 0.006 * v,
                                      r.pose.center + 0.006 * r.pose.normal]))
        for k, c in zip((1, 2, 3), ((0, 0, 255), (0, 255, 0), (255, 0, 0))):
            cv2.line(out, tuple(np.round(axes[0]).astype(int)), tuple(np.round(axes[k]).astype(int)), c, 2,
                     cv2.LINE_AA)
        if band:
            cv2.putText(out, f"BAND POSE (image only){_sigma_text(r)}", (10, 76), cv2.FONT_HERSHEY_SIMPLEX, 0.6,
                        (0, 115, 255), 2)
        if edge_on:
            cv2.putText(out, "DEGENERATE: plane edge-on", (10, 50), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 255), 2)
    elif r.edge_on:  # left unposed: nearly edge-on (FrameResult.edge_on)
        cv2.putText(out, "DEGENERATE: plane edge-on, not posed", (10, 50), cv2.FONT_HERSHEY_SIMPLEX, 0.6,
                    (0, 0, 255), 2)
    if line_cam is not None and len(line_cam) >= 2:
        cv2.polylines(out, [np.round(lens.project(line_cam)).astype(np.int32)], False, (0, 255, 255), 2,
                      cv2.LINE_AA)
    if text:
        cv2.putText(out, text, (10, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 2)
    return out


def sigma_mm(result) -> float | None:
    """The centre's largest stated 1-sigma (mm) of a pose with a covariance (``FrameResult.covariance``)."""
    C = getattr(result, "covariance", None)
    if C is None:
        return None
    return 1e3 * largest_sigma(np.asarray(C)[:3, :3])


def _sigma_text(result) -> str:
    s = sigma_mm(result)
    return "" if s is None else f", sigma {s:.1f} mm"


def visuals(camera_frame: str, needle_frame: str, lens: Lens, result, line_cam: np.ndarray | None,
            status: dict, level: str) -> list:
    """The AR view's items: the plane square and cut line (3D, camera frame), the ellipse (2D), a Status.  The
    square is cyan for a measured pose, light blue for one leaning on the track's prediction and orange for a band
    pose (``PLANE_RGB``)."""
    items: list = [Status("needle_ar/status", "needle", status, level)]
    if result.pose is not None:
        sq = plane_square(result.pose)
        kind = "band" if result.source == "band" else "predicted" if result.predicted else ""
        items.append(Polyline("needle_ar/plane", camera_frame, as_points(np.vstack([sq, sq[:1]])),
                              color=PLANE_RGB.get(kind, MEASURED_RGB)))
    if result.fit is not None:
        items.append(Overlay2D("needle_ar/ellipse", camera_frame,
                               lines=(as_points(lens.distort_px(result.fit.ellipse.points(48))),),
                               color=(255, 160, 0)))
    if line_cam is not None and len(line_cam) >= 2:
        items.append(Polyline("needle_ar/cut", camera_frame, as_points(line_cam), color=(1.0, 1.0, 0.0)))
    return items
