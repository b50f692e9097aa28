"""What a glenoid run logs to its rerun recording (and shows in the GUI) while the protocol runs.

Camera images with keypoints, inliers and the re-projected target outline; estimated vs true poses and each
dataset's wound edge in 3D; factors, SVM decisions and R as time series; navigation stops, paths and the
failure events, with the GUI's live R and "hand over to the surgeon" state.
"""

from __future__ import annotations

import math
from typing import Any

import cv2
import numpy as np

from . import metrics
from .navigation import FAILURE_FLAGGED, FAILURE_MESSAGE, STATUS_KEY
from .protocol import Protocol
from .records import to_arrays


class RunRecording:
    """The run's recording: each protocol callback (batch, stop, trial) logs what it saw."""

    def __init__(self, ctx: Any, protocol: Protocol) -> None:
        self.ctx, self.p, self.r = ctx, protocol, ctx.recorder
        self.frame = 0
        self.K = np.array(protocol.camera.K_est)
        self.dist = np.array(protocol.camera.dist_est)
        self.outline = None
        self._wound_edges()

    def _wound_edges(self) -> None:
        """Each dataset's wound edge in the 3D view, where it stands above the target."""
        from .effects import wound_edge_outline
        T = self.p.rig.T_world_target
        for ds in self.p.datasets:
            if ds.wound_edge_height_m > 0:
                pts = wound_edge_outline(ds) @ T[:3, :3].T + T[:3, 3]
                self.r.log_lines3d(f"glenoid/3d/scene/{ds.name}/wound_edge", [pts], colors=[200, 90, 90])

    def _outline_px(self, ds, T_cam_model) -> np.ndarray:
        from .experiment import target_model_for
        det = self.p.configurations[0].split("-")[0]
        corners = target_model_for(ds, det).outline_m()
        loop = np.vstack([corners, corners[:1]])
        from surgapp.vision.pnp import project
        return project(loop, T_cam_model, self.K, self.dist)

    def batch(self, res: Any, ds: Any) -> None:
        """Camera images with keypoints, inliers and the re-projected outline; estimated vs true pose in 3D."""
        conf0 = self.p.configurations[0]
        details = {(d.layer, d.row, d.col, d.frame, d.configuration): d for d in res.details}
        for v in res.views:
            for f, jpg in enumerate(v.images):
                self.r.set_frame(self.frame)
                self.frame += 1
                img = cv2.imdecode(np.frombuffer(jpg, np.uint8), cv2.IMREAD_COLOR)
                self.r.log_image("glenoid/camera", img, K=self.K)
                for (ff, conf, kps, inl) in v.keypoints:
                    if ff != f or conf != conf0:
                        continue
                    self.r.log_points2d("glenoid/camera/keypoints", kps, colors=[120, 120, 255], radii=1.0)
                    self.r.log_points2d("glenoid/camera/inliers", inl, colors=[0, 255, 0], radii=2.0)
                d = details.get((v.layer, v.row, v.col, f, conf0))
                if v.T_world_cam is not None:
                    self.r.log_transform("glenoid/3d/camera", np.array(v.T_world_cam))
                    self.r.log_transform("glenoid/3d/camera/target_true", np.array(v.T_cam_target_true))
                if d is not None and d.T_cam_target_est is not None:
                    T = np.array(d.T_cam_target_est)
                    self.r.log_lines2d("glenoid/camera/outline", [self._outline_px(ds, T)], colors=[255, 200, 0])
                    self.r.log_transform("glenoid/3d/camera/target_est", T)
                self.r.log_text("glenoid/events", f"{ds.name} {v.layer}/{v.row}/{v.col}: "
                                + (d.reason or "pose") if d else f"{ds.name} {v.layer}/{v.row}/{v.col}: no detail")
            if not v.reachable:
                self.r.log_text("glenoid/events", f"{ds.name} position L{v.layer}-r{v.row}-c{v.col} unreachable: "
                                f"{v.reason}", level="WARN")

    def predictions(self, records: list) -> None:
        """Factors, SVM decision and the consensus R per position as time series (sequence = record order)."""
        import rerun as rr
        by_cell: dict[tuple, list] = {}
        for r in records:
            if r.reachable:
                by_cell.setdefault((r.dataset, r.configuration), []).append(r)
        for (ds, conf), rs in by_cell.items():
            ok = [r for r in rs if r.ok]
            if not ok:
                continue
            idx = np.arange(len(ok))
            base = f"glenoid/scalars/{ds}/{conf}"
            for name in ("f1", "f2", "f3", "decision", "predicted", "err_rot_deg", "err_trans_mm"):
                vals = np.array([float(getattr(r, name)) for r in ok])
                self.r.rec.send_columns(f"{base}/{name}", indexes=[rr.TimeColumn("pose", sequence=idx)],
                                        columns=rr.Scalars.columns(scalars=vals))
        pos = metrics.positions(to_arrays(records))
        for i, p in enumerate(pos):
            if p["defined"]:
                self.r.set_frame(i)
                self.r.log_scalar(f"glenoid/scalars/R/{p['dataset']}/{p['configuration']}", p["R"])
                self.r.log_scalar(f"glenoid/scalars/R_gt/{p['dataset']}/{p['configuration']}", p["R_gt"])

    def stop(self, dataset: str, trial: int, where: Any, ev: Any, T_world_cam: np.ndarray | None) -> None:
        """A navigation stop: R against the threshold, the image, the path so far; the GUI's live view."""
        from surgapp.plugin.visuals import Status, Text
        d, s, res = where
        self.r.set_frame(self.frame)
        self.frame += 1
        thr = self.p.nav.threshold
        R = ev.R
        txt = "R undefined (no pose)" if R is None else f"R = {R:.2f}"
        if not ev.reachable:
            txt = f"unreachable: {res}"
        self.r.log_text("glenoid/events", f"trial {trial} ({dataset}) direction {d} at "
                        f"{self.p.nav.distances[s]:.2f} m: {txt} (threshold {thr})",
                        level="INFO" if ev.passes(thr) else "WARN")
        # an undefined R (no pose at this stop) is logged as NaN: a visible gap in the plot, not a missing stop
        self.r.log_scalar(f"glenoid/scalars/nav/trial{trial}/R", math.nan if R is None else R)
        self.r.log_scalar(f"glenoid/scalars/nav/trial{trial}/threshold", thr)
        if T_world_cam is not None:
            self.r.log_points3d(f"glenoid/3d/nav/trial{trial}/stops", T_world_cam[None, :3, 3],
                                colors=[0, 200, 0] if ev.passes(thr) else [230, 60, 0], radii=0.006)
        if hasattr(res, "views") and res.views and res.views[0].images:
            img = cv2.imdecode(np.frombuffer(res.views[0].images[0], np.uint8), cv2.IMREAD_COLOR)
            self.r.log_image("glenoid/camera", img, K=self.K)
        if self.ctx.visuals is not None:
            state = f"navigating (trial {trial}, dataset {dataset})"
            self.ctx.visuals.put(Text("glenoid.R", f"{txt}  threshold {thr:.2f}", (10, 10),
                                      (0.3, 1.0, 0.3) if ev.passes(thr) else (1.0, 0.6, 0.2)),
                                 Text("glenoid.state", state, (10, 34)),
                                 Status(STATUS_KEY, "navigation", {
                                     "R": math.nan if R is None else float(R), "R_defined": R is not None,
                                     "threshold": float(thr), "passes": bool(ev.passes(thr)), "state": state,
                                     "handover": False, "trial": int(trial), "dataset": str(dataset)},
                                     level="ok" if ev.passes(thr) else "warn"))

    def trial(self, t: dict) -> None:
        from surgapp.plugin.visuals import Status, Text
        pts = []
        for p in t["path"]:
            from .workspace import T_A_cam
            T = self.p.rig.T_world_target @ T_A_cam(p["theta_deg"], p["phi_deg"], p["distance_m"])
            pts.append(T[:3, 3])
        if pts:
            self.r.log_lines3d(f"glenoid/3d/nav/trial{t['trial']}/path", [np.array(pts)], colors=[0, 255, 0])
        if t["outcome"] == FAILURE_FLAGGED:
            self.r.log_text("glenoid/events", f"trial {t['trial']} ({t['dataset']}): {t['message']}", level="ERROR")
            state = f"HAND OVER TO THE SURGEON — {FAILURE_MESSAGE}"
        else:
            self.r.log_text("glenoid/events", f"trial {t['trial']} ({t['dataset']}): {t['message']}")
            state = f"target reached (trial {t['trial']})"
        if self.ctx.visuals is not None:
            failed = t["outcome"] == FAILURE_FLAGGED
            last = t["path"][-1]["R"] if t["path"] else None
            self.ctx.visuals.put(Text("glenoid.state", state, (10, 34), (1.0, 0.2, 0.2) if failed else (0.3, 1.0, 0.3)),
                                 Status(STATUS_KEY, "navigation", {
                                     "R": math.nan if last is None else float(last), "R_defined": last is not None,
                                     "threshold": float(self.p.nav.threshold), "passes": not failed, "state": state,
                                     "handover": failed, "trial": int(t["trial"]), "dataset": str(t["dataset"]),
                                     "message": str(t["message"])},
                                     level="error" if failed else "ok"))
