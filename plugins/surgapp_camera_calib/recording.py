"""What a calibration run records and shows: every taken view with its corners and re-projections, the
coverage of the image area, per-view error bars, and a live status for the GUI panel.

Entities: ``calib/views/<camera>`` (image, ``corners`` green, ``reprojected`` red, ``errors`` lines from each
corner to its re-projection, x20) on the ``frame`` timeline at the view's frame; ``calib/coverage/<camera>``
(an image of where the kept views' corners fall); ``calib/stats/view_rms_px`` and ``.../first_pass_rms_px``
on the ``view`` timeline; text events under ``calib/log``.
"""

from __future__ import annotations

from typing import Any, Sequence

import cv2
import numpy as np

from surgapp.plugin.visuals import Overlay2D, Status, as_points

ERROR_SCALE = 20.0  # error vectors drawn this many times longer than they are


class CalibView:
    """Records to ``ctx.recorder`` and shows in ``ctx.visuals`` (both may be absent in tests)."""

    def __init__(self, ctx: Any, camera_name: str, record_images: bool = True) -> None:
        self.recorder, self.sink = ctx.recorder, ctx.visuals
        self.camera, self.record_images = camera_name, record_images

    def view_taken(self, n: int, view: Any, frame: Any) -> None:
        rec = self.recorder
        rec.set_frame(int(frame.index))
        rec.set_time(float(frame.stamp))
        base = f"calib/views/{self.camera}"
        if self.record_images:
            rec.log_image(base, frame.image)
        rec.log_points2d(f"{base}/corners", view.image_points, colors=[(0, 200, 0)], radii=1.5)
        rec.log_text("calib/log", f"view {n} taken at frame {frame.index}: {len(view.ids)} corners")

    def frame_status(self, frame: Any, decision: Any, views: int, coverage: float,
                     covered: np.ndarray | None = None) -> None:
        """The live Status; ``covered``: the selector's (rows, cols) count of kept views per image cell, sent as
        ``cells`` (rows of digits 0-9 joined by "/") for the panel's coverage map."""
        if self.sink is None:
            return
        fields = {"frame": int(frame.index), "views": int(views), "coverage_pct": round(100 * coverage, 1)}
        if covered is not None:
            fields["cells"] = "/".join("".join(str(min(int(c), 9)) for c in row) for row in covered)
        if decision is not None:
            fields.update(still=bool(decision.still), decision=decision.reason)
        self.sink.put(Status("camera_calib/capture", "capture", fields))
        self.sink.show_frame(frame)

    def overlays(self, frame: Any, image_points: np.ndarray) -> None:
        if self.sink is not None:
            self.sink.replace("camera_calib/corners", [Overlay2D(key="camera_calib/corners/now", camera=frame.frame,
                                                                 points=as_points(image_points))]
                              if len(image_points) else [])

    def calibrated(self, views: Sequence[Any], outcome: Any, reprojected: Sequence[np.ndarray],
                   coverage_image: np.ndarray) -> None:
        """Re-projections and error vectors at each used view, per-view RMS bars, the coverage image."""
        rec = self.recorder
        final = outcome.final
        base = f"calib/views/{self.camera}"
        for pos, k in enumerate(final.views):
            v = views[k]
            rec.set_frame(v.frame_index)
            rec.set_time(v.stamp)
            rec.log_points2d(f"{base}/reprojected", reprojected[pos], colors=[(230, 40, 40)], radii=1.5)
            tips = v.image_points + ERROR_SCALE * (reprojected[pos] - v.image_points)
            rec.log_lines2d(f"{base}/errors", [np.stack([a, b]) for a, b in zip(v.image_points, tips)],
                            colors=[(250, 200, 0)])
        for k in outcome.rejected:
            v = views[k]
            rec.set_frame(v.frame_index)
            rec.log_text("calib/log", f"view {k} (frame {v.frame_index}) rejected as an outlier", level="WARN")
        first = outcome.passes[0]
        rec.log_series("calib/stats", "view", np.asarray(first.views, dtype=np.int64),
                       first_pass_rms_px=np.asarray(first.per_view_rms_px))
        rec.log_series("calib/stats", "view", np.asarray(final.views, dtype=np.int64),
                       view_rms_px=np.asarray(final.per_view_rms_px))
        rec.set_frame(views[-1].frame_index)
        rec.log_image(f"calib/coverage/{self.camera}", coverage_image, compress=False)
        if self.sink is not None:
            K = final.K
            fields = {"views": len(final.views), "rejected": len(outcome.rejected), "rms_px": round(final.rms_px, 4),
                      "fx": round(K[0, 0], 2), "fy": round(K[1, 1], 2), "cx": round(K[0, 2], 2), "cy": round(K[1, 2], 2)}
            if final.std_intrinsics:
                fields.update({f"std_{k}": round(final.std_intrinsics[k], 3) for k in ("fx", "fy", "cx", "cy")})
            self.sink.put(Status("camera_calib/result", "calibration", fields,
                                 level="warn" if outcome.warnings else "ok"))


def coverage_image(size: tuple[int, int], views: Sequence[Any], used: Sequence[int]) -> np.ndarray:
    """A BGR picture of the image area: every used view's board outline (convex hull) filled faintly, so
    well-covered areas are bright and the ones no view reached stay black; corners as dots."""
    w, h = size
    acc = np.zeros((h, w), dtype=np.float32)
    for k in used:
        hull = cv2.convexHull(views[k].image_points.astype(np.float32)).astype(np.int32)
        layer = np.zeros((h, w), dtype=np.uint8)
        cv2.fillConvexPoly(layer, hull, 1)
        acc += layer
    img = np.clip(acc / max(1.0, np.percentile(acc[acc > 0], 95) if np.any(acc > 0) else 1.0) * 200, 0, 200)
    out = cv2.applyColorMap(img.astype(np.uint8), cv2.COLORMAP_VIRIDIS)
    out[acc == 0] = 0
    for k in used:
        for x, y in views[k].image_points:
            cv2.circle(out, (int(round(x)), int(round(y))), 1, (255, 255, 255), -1)
    return out
