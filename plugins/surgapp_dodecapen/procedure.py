"""One dodecapen run, top-down: the pen model (object calibration), the tip (pivot calibration), tracking
with the filter and the virtual instrument, and the evaluation against the simulator's truth.

In a simulation the plugin stages the paper's experiments through ``ctx.world`` (the turning video, the
pivot motion, the trials at fixed distances with scripted hand motions); its measurements use the camera
and the registry alone.  On a real camera the same steps read consecutive frames of the stream.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from surgapp.errors import ConfigError, EndOfStream
from surgapp.plugin import Results
from surgapp.plugin.visuals import Status, Text
from surgapp.vision.detection import debias_marker_corners, make_detector, marker_bits, refine_markers_on_edges
from surgapp.vision.filters import PoseKalmanFilter

from surgapp_dodecapen import evaluation
from surgapp_dodecapen.controls import JAW_KEY
from surgapp_dodecapen.instrument import (InstrumentMapping, InstrumentSettings, draw_tool, tool_visuals)
from surgapp_dodecapen.object_calibration import View, calibrate, corner_errors
from surgapp_dodecapen.pen_model import PenModel, load_model, nominal_model, save_model
from surgapp_dodecapen.tracking import PenTracker, Track, TrackerSettings

CALIB_DISTANCE_M = 0.22
PIVOT_DISTANCE_M = 0.28


@dataclass
class _Truth:
    """The simulator's pen: its body frame name and as-built marker corners / tip."""

    body: str
    corners: dict
    tip: np.ndarray


class Procedure:
    def __init__(self, ctx: Any, config: dict) -> None:
        self.ctx, self.config = ctx, config
        self.camera = ctx.device("camera")
        self._check_calibration()
        self.scope = ctx.devices.get("scope")
        self.scope_frame_img = None
        self._pen_items_cache: dict[bool, tuple[PenModel, list]] = {}  # predicting -> (model, its items)
        self.scope_ended = False
        self.scope_reader = None  # a live scope shown in the AR view (ctx.live_view) while tracking a stream
        self.K, self.dist = np.asarray(self.camera.K, float), np.asarray(self.camera.dist, float)
        self.truth = self._truth()
        self.frame_index = 0
        self.results: dict = {}

    # ------------------------------------------------------------------ top level

    def run(self) -> Results:
        model = self._model()
        model = self._tip(model)
        self.results["model"] = {"ids": list(model.ids), "source": model.source,
                                 "tip_m": None if model.tip is None else model.tip.tolist()}
        path = save_model(self.ctx.artifacts / "pen_model.json", model)
        if self.config["save_model"]:
            save_model(Path(self.config["save_model"]), model)
        self.ctx.log.info("dodecapen: model written to %s", path)
        captures = self._track(model)
        if self.truth is not None:
            rows = evaluation.accuracy_rows(captures)
            self.results["accuracy"] = rows
            self.results["summary"] = {**evaluation.summary(rows, captures), **self.filter_summary}
            self.results["tip"] = {**self.results.get("tip", {}), "uncertainty": evaluation.tip_uncertainty(captures)}
        else:
            self.results["summary"] = self.filter_summary
        metrics = {k: v for k, v in self.results["summary"].items() if isinstance(v, (int, float))}
        return Results(data=self.results, metrics=metrics)

    # ------------------------------------------------------------------ checks and truth

    def _check_calibration(self) -> None:
        calib = getattr(self.camera, "calibration", None)
        if calib is None or getattr(calib, "approximate", False):
            raise ConfigError("devices.camera: the pen camera has no calibration (approximate intrinsics); "
                              "calibrate it with the camera_calib plugin (surgapp run camera_calib ...) and give "
                              "devices.camera.calibration = \"PATH\"")

    def _truth(self) -> _Truth | None:
        world = self.ctx.world
        name = self.config["pen_body"]
        if world is None or name not in world.bodies():
            return None
        geometry = world.body(name).meta.get("pen")
        if geometry is None:
            return None
        return _Truth(name, {m: geometry.corners[k] for k, m in enumerate(geometry.ids)}, geometry.tip)

    # ------------------------------------------------------------------ model and tip

    def _model(self) -> PenModel:
        c = self.config
        if c["model"] == "nominal":
            return nominal_model(c["edge_m"], c["marker_size_m"], c["dictionary"], tuple(c["ids"]), c["pen_length_m"])
        if c["model"] != "calibrate":
            return load_model(c["model"])
        self._stage("turning", CALIB_DISTANCE_M)
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, c["dictionary"]))
        detector = make_detector(dictionary, c["refine"])
        views = []
        for frame in self._frames(c["calibration_frames"]):
            gray = cv2.cvtColor(frame.image, cv2.COLOR_BGR2GRAY)
            corners, ids, _ = detector.detectMarkers(gray)
            if ids is None:
                continue
            cs = [c4.reshape(4, 2).astype(np.float64) for c4 in corners]
            if c["refine"] == "edges":  # as tracking does: fitted on the edges, the edge shift corrected
                refined = refine_markers_on_edges(gray, np.array(cs), frame.K, frame.dist)
                known = [k for k, m in enumerate(ids.reshape(-1)) if int(m) < len(dictionary.bytesList)]
                if known:
                    bits = np.array([marker_bits(dictionary, int(ids.reshape(-1)[k])) for k in known])
                    refined[known] = debias_marker_corners(gray, refined[known], bits)[0]
                cs = list(refined)
            views.append(View(tuple(int(i) for i in ids.reshape(-1)), np.array(cs)))
            self._record_image("dodecapen/camera", frame, cs, ids.reshape(-1), None, None)
        cal = calibrate(views, self.K, self.dist, c["marker_size_m"], c["dictionary"],
                        reference=None if c["reference_marker"] < 0 else c["reference_marker"])
        rows = []
        if self.truth is not None:
            errors = corner_errors(cal.model, self.truth.corners)
            rows = [{"id": m, "corner_error_mm": round(1000 * e, 4)} for m, e in sorted(errors.items())]
            nominal = nominal_model(c["edge_m"], c["marker_size_m"], c["dictionary"], tuple(c["ids"]), None)
            before = corner_errors(nominal, self.truth.corners)
        self.results["object_calibration"] = {
            "markers": rows, "refinement_rms_px": round(cal.refinement_rms_px, 4),
            "initial_rms_px": round(cal.initial_rms_px, 4), "reference": cal.reference, "views": len(views),
            "views_used": cal.views_used, "tree": [list(e) for e in cal.tree],
            "max_corner_error_mm": max((r["corner_error_mm"] for r in rows), default=None),
            "nominal_max_corner_error_mm": round(1000 * max(before.values()), 4) if rows else None,
            "markers_calibrated": list(cal.model.ids)}
        missing = sorted(set(c["ids"]) - set(cal.model.ids))
        if missing:
            self.ctx.log.warning("dodecapen: markers %s were never seen in the calibration video; they are not "
                                 "in the model", missing)
        self.ctx.log.info("dodecapen: object calibration of %d markers from %d views, refinement RMS %.3f px",
                          len(cal.model.ids), len(views), cal.refinement_rms_px)
        return cal.model

    def _tip(self, model: PenModel) -> PenModel:
        c = self.config
        if not c["pivot"]:
            if model.tip is None:
                self.ctx.log.warning("dodecapen: the model has no tip and pivot = false: the instrument follows "
                                     "the model frame's origin")
            return model
        from surgapp.kinematics.pivot import pivot_calibration
        self._stage("pivot", PIVOT_DISTANCE_M)
        tracker = PenTracker(model, self.K, self.dist, self._tracker_settings())
        poses = []
        for frame in self._frames(c["pivot_frames"]):
            t = tracker(frame.image)
            if t.found:
                poses.append(t.T)
        if len(poses) < 3:
            raise ConfigError(f"pivot calibration: the pen was tracked in {len(poses)} of {c['pivot_frames']} frames; "
                              "keep it in view while turning it about its tip")
        result = pivot_calibration(np.array(poses))
        tip = {"pivot_rms_mm": round(result.rms_mm, 4), "poses": result.poses,
               "rotation_spread_deg": round(result.rotation_spread_deg, 2), "tip_m": result.tip.tolist()}
        tip.update(_sksurgery_pivot(np.array(poses), result.tip))
        if self.truth is not None:
            T_body_model, _ = evaluation.truth_offset(model, self.truth.corners)
            true_tip = np.linalg.inv(T_body_model)[:3, :3] @ self.truth.tip + np.linalg.inv(T_body_model)[:3, 3]
            tip["error_mm"] = round(1000 * float(np.linalg.norm(result.tip - true_tip)), 4)
        self.results["tip"] = tip
        self.ctx.log.info("dodecapen: pivot calibration RMS %.3f mm from %d poses", result.rms_mm, result.poses)
        return model.with_tip(result.tip, pivot_rms_mm=result.rms_mm, tip_covariance_m2=result.tip_covariance.tolist())

    # ------------------------------------------------------------------ tracking

    def _tracker_settings(self) -> TrackerSettings:
        c = self.config
        return TrackerSettings(roi=c["roi"], refine=c["refine"], max_oblique_deg=c["max_oblique_deg"])

    def _track(self, model: PenModel) -> list[evaluation.Capture]:
        c = self.config
        std = getattr(getattr(self.camera, "calibration", None), "std_intrinsics", None)
        tracker = PenTracker(model, self.K, self.dist, self._tracker_settings(),
                             None if std is None else np.array([std["fx"], std["fy"], std["cx"], std["cy"]]))
        kf = PoseKalmanFilter(max_predict_s=c["max_predict_s"])
        self.instrument = InstrumentSettings(incision=tuple(c["incision"]), offset=tuple(c["tool_offset"]),
                                             scale=c["tool_scale"], shaft_length=c["shaft_length_m"],
                                             roll_opens_jaws_deg=c["roll_opens_jaws_deg"])
        mapping = InstrumentMapping(self.instrument, R_map=self._R_map())
        streamer = self._streamer()
        # a live scope (a second camera) is the AR view's picture at its own rate, the pen camera is read alone
        self.scope_reader = self.ctx.live_view("scope") if self.scope is not None and self._streaming() else None
        T_body_model = evaluation.truth_offset(model, self.truth.corners)[0] if self.truth is not None else None
        captures: list[evaluation.Capture] = []
        counts = {"frames": 0, "hidden": 0, "raw": 0, "filtered": 0, "lost": 0, "longest_bridge": 0, "reasons": {}}
        self._gap = 0
        try:
            for capture, frames in self._trials():
                tracker.reset()
                if capture is not None:  # the simulator moved the pen to a new trial: start afresh
                    kf = PoseKalmanFilter(max_predict_s=c["max_predict_s"])
                    mapping.reset()
                for frame in frames:
                    track = tracker(frame.image, prior=None)
                    out = kf.step(track.T, frame.stamp, track.covariance)
                    self._publish(frame, track, out)
                    state = None
                    if out.T is not None:
                        tip = model.tip if model.tip is not None else np.zeros(3)
                        mapping.jaw_key = JAW_KEY.is_open()  # the panel's key (GUI runs)
                        state = mapping.update(out.T, tip)
                        self.ctx.frames.set(self.config["incision_frame"], "instrument", state.T_world_instrument,
                                            stamp=frame.stamp, source="dodecapen")
                    if streamer is not None:
                        streamer.send()
                    if capture is not None:
                        self._evaluate(capture, frame, track, T_body_model, model)
                    self._count(counts, track, out)
                    self._record(frame, track, out, state, model)
                if capture is not None:
                    captures.append(capture)
        finally:
            if self.scope_reader is not None:
                self.scope_reader.close()
            if streamer is not None:
                streamer.close()
        n = max(counts["frames"], 1)
        visible = max(counts["frames"] - counts["hidden"], 1)
        self.filter_summary = {"frames": counts["frames"], "dropout_frames": counts["hidden"],
                               "raw_tracked_pct": round(100 * counts["raw"] / visible, 2),  # of frames showing the pen
                               "filtered_tracked_pct": round(100 * counts["filtered"] / n, 2),
                               "lost_frames": counts["lost"],
                               "longest_bridged_gap_frames": counts["longest_bridge"],
                               "max_predict_s": c["max_predict_s"], "not_tracked_reasons": counts["reasons"]}
        return captures

    def _trials(self):
        """(capture or None, frame iterator) per trial: the simulation protocol, or one live stream."""
        c = self.config
        if self._streaming():
            yield None, self._frames(c["max_frames"] or None, show=self.scope is None)
            return
        rng = np.random.default_rng([self.ctx.seed, 15])
        for d in c["distances_m"]:
            for k in range(c["captures"]):
                self._stage("hand", d, rng)
                yield evaluation.Capture(d, k), self._frames(c["frames_per_capture"], dropout=c["dropout_frames"],
                                                              rng=rng)

    def _streaming(self) -> bool:
        """True for a stream the plugin only reads (a real, recorded or opencv camera); False when it stages
        the simulation protocol (the simulator's pen moved, hidden and graded)."""
        return self.truth is None or self.ctx.world is None

    def _frames(self, n: int | None, dropout: int = 0, rng: np.random.Generator | None = None, *, show: bool = True):
        """Up to ``n`` frames of the pen camera (simulation: the pen hidden for ``dropout`` frames once).

        A stream goes through the core's camera loop (``ctx.frames_of``): in a GUI run a live camera is read
        on its own thread, every frame shown in the AR view, the newest handed here.  ``show=False`` (tracking
        with a scope): the scope is the view's picture, the pen camera is not shown."""
        if self._streaming():
            self.hidden = False
            for frame in self.ctx.frames_of("camera", n, show=show):
                self.frame_index += 1
                yield frame
            return
        start = int(rng.integers(1, max(2, (n or 2) - dropout))) if dropout and rng is not None else -1
        count = 0
        while n is None or count < n:
            self.ctx.check_cancelled()
            hidden = 0 <= count - start < dropout
            self.hidden = hidden
            if hidden:
                self._hide_pen(True)
            try:
                frame = self.camera.grab()
            except EndOfStream as end:
                self.ctx.log.info("dodecapen: the pen camera ended: %s", end)
                return
            finally:
                if hidden:
                    self._hide_pen(False)
            count += 1
            self.frame_index += 1
            yield frame

    # ------------------------------------------------------------------ staging (simulation only)

    def _stage(self, what: str, distance: float, rng: np.random.Generator | None = None) -> None:
        world = self.ctx.world
        if world is None or self.truth is None:
            self.ctx.log.info("dodecapen: %s step: turn the pen in front of the camera now", what)
            return
        from surgapp.sim import pen as simpen
        T_world_cam = self.ctx.frames.lookup("world", self.camera.frame)
        centre = simpen.views_facing(T_world_cam, distance)
        body = world.body(self.truth.body)
        T0 = np.eye(4)
        T0[:3, 3] = centre
        t = world.clock()
        if what == "turning":
            motion = simpen.TurningMotion(t0=t, tilt_axis=tuple(T_world_cam[:3, 0]))
        elif what == "pivot":  # upright (the pen pointing down), its centre at the distance
            motion = simpen.PivotMotion(tip=tuple(self.truth.tip), t0=t)
        else:
            from scipy.spatial.transform import Rotation
            T0[:3, :3] = Rotation.random(random_state=int(rng.integers(2**31))).as_matrix()
            motion = simpen.HandMotion.random(rng, amplitude=0.02, turn_rate=90.0, tremor=0.0003)
        body.motions = [motion]
        world.set_body_pose(self.truth.body, T0, _keep_T0=False)
        body.motions = [motion]
        world.sync()

    def _hide_pen(self, hidden: bool) -> None:
        """Simulation dropout: move the pen far behind the camera for one frame, then back."""
        world = self.ctx.world
        body = world.body(self.truth.body)
        if hidden:
            self._saved_motions = body.motions
            body.motions = []
            T = world.body_pose(self.truth.body)
            T[:3, 3] += 100.0
            world._reset_base(body, T)
        else:
            body.motions = self._saved_motions
            world.sync()
        world.publish(world.clock(), force=True)  # the truth follows the pen out of view and back

    # ------------------------------------------------------------------ per frame

    def _evaluate(self, capture: evaluation.Capture, frame: Any, track: Track, T_body_model: np.ndarray,
                  model: PenModel) -> None:
        T_cam_body = self.ctx.frames.lookup(frame.frame, self.truth.body, stamp=frame.stamp)
        if np.linalg.norm(T_cam_body[:3, 3]) > 10:
            return  # the pen was hidden (a simulated dropout): not a trial frame
        T_true = T_cam_body @ T_body_model
        tip = None
        if track.found and model.tip is not None and track.tip_covariance is not None:
            true_tip = T_cam_body[:3, :3] @ self.truth.tip + T_cam_body[:3, 3]
            model_tip = T_true[:3, :3] @ model.tip + T_true[:3, 3]  # the model's tip where the true pose puts it
            tip = evaluation.TipSample(track.tip, track.tip_covariance, true_tip, track.tip_covariance_pose, model_tip)
        capture.add(track.T, T_true, track.ms, tip)

    def _count(self, counts: dict, track: Track, out: Any) -> None:
        counts["frames"] += 1
        counts["hidden"] += getattr(self, "hidden", False)
        counts["raw"] += track.found
        counts["filtered"] += out.status in ("tracking", "predicting")
        counts["lost"] += out.status == "lost"
        if not track.found and not getattr(self, "hidden", False):
            reason = track.reason.split(";")[0].split(" (")[0]
            counts["reasons"][reason] = counts["reasons"].get(reason, 0) + 1
        self._gap = 0 if track.found else self._gap + 1
        if out.status == "predicting":
            counts["longest_bridge"] = max(counts["longest_bridge"], self._gap)

    def _publish(self, frame: Any, track: Track, out: Any) -> None:
        frames = self.ctx.frames
        if track.found:
            frames.set(frame.frame, "dodecapen_raw", track.T, stamp=frame.stamp, source="dodecapen")
        if out.T is not None:
            frames.set(frame.frame, "dodecapen", out.T, stamp=frame.stamp, source="dodecapen filter")

    def _record(self, frame: Any, track: Track, out: Any, state: Any, model: PenModel) -> None:
        rec = self.ctx.recorder
        rec.set_frame(self.frame_index)
        rec.set_time(frame.stamp)
        rec.log_scalar("dodecapen/stats/tracking_ms", track.ms)
        rec.log_scalar("dodecapen/stats/markers", float(len(track.ids)))
        if track.found:
            rec.log_scalar("dodecapen/stats/tip_sigma_mm", 1000 * track.tip_sigma_m)
            rec.log_scalar("dodecapen/stats/reprojection_px", track.rms_px)
        if out.T is not None:
            rvec = cv2.Rodrigues(out.T[:3, :3])[0].ravel()
            for k, axis in enumerate("xyz"):
                rec.log_scalar(f"dodecapen/stats/filtered_t{axis}_mm", 1000 * out.T[k, 3])
                rec.log_scalar(f"dodecapen/stats/filtered_r{axis}_deg", float(np.degrees(rvec[k])))
            if track.found:
                rraw = cv2.Rodrigues(track.T[:3, :3])[0].ravel()
                for k, axis in enumerate("xyz"):
                    rec.log_scalar(f"dodecapen/stats/raw_t{axis}_mm", 1000 * track.T[k, 3])
                    rec.log_scalar(f"dodecapen/stats/raw_r{axis}_deg", float(np.degrees(rraw[k])))
        lost = out.status in ("lost", "waiting")
        self._scope_frame()
        self._visuals(frame, track, out, state, lost, model)  # before the images: the view should not wait for JPEGs
        if self.frame_index % self.config["record_every"] == 0:
            self._record_image("dodecapen/camera", frame, list(track.corners), np.array(track.detected), track, model)
        if state is not None:
            rec.log_scalar("dodecapen/stats/instrument_depth_mm", 1000 * state.depth_m)
            rec.log_scalar("dodecapen/stats/instrument_roll_deg", state.roll_deg)
        self._scope(state, lost)

    def _record_image(self, entity: str, frame: Any, corners: list, ids: np.ndarray, track: Track | None,
                      model: PenModel | None) -> None:
        img = frame.image.copy()
        if len(corners):
            cv2.aruco.drawDetectedMarkers(img, [np.asarray(c, np.float32).reshape(1, 4, 2) for c in corners],
                                          np.asarray(ids, np.int32).reshape(-1, 1))
        if track is not None and track.found and model is not None:
            pts = model.corners.reshape(-1, 3)
            px = cv2.projectPoints(pts, cv2.Rodrigues(track.T[:3, :3])[0], track.T[:3, 3], frame.K, frame.dist)[0]
            for quad in px.reshape(-1, 4, 2):
                cv2.polylines(img, [np.round(quad * 4).astype(np.int32)], True, (255, 200, 0), 1, cv2.LINE_AA, 2)
            if model.tip is not None:
                cv2.drawFrameAxes(img, frame.K, frame.dist, cv2.Rodrigues(track.T[:3, :3])[0], track.T[:3, 3], 0.02, 1)
        self.ctx.recorder.set_frame(self.frame_index)
        self.ctx.recorder.log_image(entity, img, K=frame.K)

    def _scope_frame(self) -> None:
        """Every scope_every frames: the next scope frame (a live scope's newest; the last one kept when the
        scope video ends before the pen camera)."""
        if self.scope is None or self.frame_index % self.config["scope_every"] or self.scope_ended:
            return
        reader = self.scope_reader
        try:
            if reader is None:
                self.scope_frame_img = self.scope.grab()
            else:
                self.scope_frame_img = reader.latest() or self.scope_frame_img
                if isinstance(reader.error, EndOfStream):
                    raise reader.error
        except EndOfStream:
            self.scope_ended = True
            self.ctx.log.warning("dodecapen: the scope video ended before the pen camera; the overlay keeps "
                                 "its last frame")

    def _scope(self, state: Any, lost: bool) -> None:
        """Every scope_every frames: the scope frame with the tool drawn over it, to the recording."""
        if self.scope is None or self.frame_index % self.config["scope_every"]:
            return
        f = self.scope_frame_img
        if f is None or state is None:
            return
        try:
            T_scope_parent = self.ctx.frames.lookup(f.frame, self.config["incision_frame"])
        except Exception:
            T_scope_parent = np.eye(4)
        img = draw_tool(f.image, state, self.instrument, T_scope_parent, f.K, f.dist, lost=lost)
        self.ctx.recorder.log_image("dodecapen/scope", img, K=f.K)

    def _visuals(self, frame: Any, track: Track, out: Any, state: Any, lost: bool, model: PenModel) -> None:
        """The AR view's items, computed on ``frame``: the virtual instrument (drawn through the scope), the
        pen model where the filter puts it (in the pen camera), the pen's state as Text and a typed Status."""
        sink = self.ctx.visuals
        if sink is None:
            return
        items = tool_visuals(state, self.instrument) if state is not None else []
        if out.T is not None:
            items += self._pen_items(model, predicting=out.status == "predicting")
        sigma = 1000 * track.tip_sigma_m if track.found else float("inf")
        items.append(Text(key="dodecapen/status", text=("PEN LOST" if lost else
                                                        f"pen {out.status}: {len(track.ids)} markers, "
                                                        f"tip +-{sigma:.2f} mm")))
        items.append(Status(key="dodecapen/state", title="DodecaPen",
                            fields={"frame": int(frame.index), "status": out.status, "markers": len(track.ids),
                                    "tip_sigma_mm": sigma, "tracking_ms": track.ms, "lost": lost,
                                    "jaw_deg": state.jaw_deg if state is not None else 0.0},
                            level="error" if lost else "warn" if out.status == "predicting" else "ok"))
        if self.scope is None or self.scope_reader is not None:
            # the pen camera's frame (its picture, or a live camera's newer one) or the live scope's picture
            # carries these items; either way the view pairs them with this frame's stamp
            sink.replace("dodecapen/", items, frame=frame)
        else:  # a scope the plugin reads itself: its frame is the picture
            sink.replace("dodecapen/", items)
            sink.show_frame(self.scope_frame_img if self.scope_frame_img is not None else frame)

    def _pen_items(self, model: PenModel, *, predicting: bool) -> list:
        """The pen model in its registry frame ``dodecapen`` (the filtered pose): each marker's outline, the
        tip and the line to it; the same objects every frame (only the pose moves)."""
        cached = self._pen_items_cache.get(predicting)
        if cached is None or cached[0] is not model:
            from surgapp.plugin.visuals import Points, Polyline, as_points
            colour = (1.0, 0.55, 0.1) if predicting else (0.0, 0.78, 1.0)
            items: list = [Polyline(key=f"dodecapen/pen/marker_{m}", frame="dodecapen",
                                    points=as_points(np.vstack([model.corners[k], model.corners[k][:1]])),
                                    color=colour, width=2.0) for k, m in enumerate(model.ids)]
            if model.tip is not None:
                centre = model.corners.reshape(-1, 3).mean(axis=0)
                items += [Polyline(key="dodecapen/pen/shaft", frame="dodecapen", points=as_points([centre, model.tip]),
                                   color=colour, width=3.0),
                          Points(key="dodecapen/pen/tip", frame="dodecapen", points=as_points([model.tip]),
                                 color=(1.0, 0.2, 0.2), radius=0.0015)]
            self._pen_items_cache[predicting] = (model, items)
        return self._pen_items_cache[predicting][1]

    def _R_map(self) -> np.ndarray:
        """Pen-camera axes -> incision-frame axes: the scope's orientation (pen right = screen right)."""
        if self.scope is None:
            return np.eye(3)
        try:
            return self.ctx.frames.lookup(self.config["incision_frame"], self.scope.frame)[:3, :3]
        except Exception:
            return np.eye(3)

    def _streamer(self) -> Any:
        if not self.config["igtl_port"]:
            return None
        from surgapp.devices.igtl import IGTLStreamer
        return IGTLStreamer(self.ctx.frames, [(self.config["incision_frame"], "instrument", "Instrument"),
                                              (self.camera.frame, "dodecapen", "DodecaPen")],
                            port=self.config["igtl_port"])


def _sksurgery_pivot(poses: np.ndarray, tip: np.ndarray) -> dict:
    """The same poses through scikit-surgerycalibration's pivot calibration, when installed."""
    try:
        from sksurgerycalibration.algorithms.pivot import pivot_calibration
    except ImportError:
        return {"sksurgery": None}
    offset, _, residual = pivot_calibration(poses)
    return {"sksurgery": {"pivot_rms_mm": round(1000 * float(residual), 4),
                          "tip_difference_mm": round(1000 * float(np.linalg.norm(np.ravel(offset) - tip)), 6)}}
