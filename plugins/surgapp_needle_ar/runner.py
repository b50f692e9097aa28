"""The needle_ar run: every camera frame through both methods (the paper's and ours, same frames), the
primary method's pose published in the registry (camera and, with a tracker, world), the navigation aid,
the recording, then the simulated experiments and the results.

Per frame: read the tracker (when configured), track with each method, grade against the simulator's truth
at the image's stamp (when simulated), publish, cut the organ mesh, record the annotated image, the states
as events and the poses; every ``full_frame_every``-th frame also times the full-frame search.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from surgapp.errors import ConfigError
from surgapp.plugin import Results
from surgapp.results.stats import describe
from surgapp.vision.calibration import CameraCalibration
from surgapp_needle_ar import cues
from surgapp_needle_ar.disambiguation import NeedleGeometry
from surgapp_needle_ar.ellipse import Lens
from surgapp_needle_ar.evaluation import Evaluation
from surgapp_needle_ar.hybrid import HybridTracking, WorldPose, hand_eye
from surgapp_needle_ar.segmentation import Thresholds, hue_histogram
from surgapp_needle_ar.tracking import METHODS, NeedleTracker
from surgapp_needle_ar.validation import DISCARDED, INIT, LOST, TRACKED

_STATE_CODE = {INIT: 0, TRACKED: 1, DISCARDED: 2, LOST: 3}


@dataclass(frozen=True)
class Sequence:
    """A named stretch of the stream (session-clock seconds); the trackers restart at its start."""

    name: str
    start_s: float
    end_s: float


def needle_geometry(config: dict) -> NeedleGeometry:
    return NeedleGeometry(config["radius_mm"] / 1000.0, config["wire_mm"] / 1000.0, math.radians(config["arc_deg"]),
                          grasp=config["grasp_fraction"], ring=config["ring_fraction"])


def thresholds(config: dict) -> Thresholds:
    return Thresholds(config["h_min"], config["h_max"], config["s_min"], config["i_min"], config["min_area_px"])


def parse_sequences(items: list) -> list[Sequence]:
    """``[{name, start_s, end_s}]`` -> Sequences (none: the whole stream is one sequence "all")."""
    out = []
    for i, s in enumerate(items):
        where = f"params.sequences[{i}]"
        if not isinstance(s, dict) or set(s) - {"name", "start_s", "end_s"} or "name" not in s:
            raise ConfigError(f"{where}: expected {{name = \"free\", start_s = 0.0, end_s = 12.0}}, got {s!r}")
        start, end = float(s.get("start_s", 0.0)), float(s.get("end_s", math.inf))
        if not end > start >= 0:
            raise ConfigError(f"{where}: need 0 <= start_s < end_s, got {start} .. {end}")
        out.append(Sequence(str(s["name"]), start, end))
    return out or [Sequence("all", 0.0, math.inf)]


def camera_calibration(camera: Any) -> CameraCalibration:
    """The camera's measured calibration; bad input naming ``camera_calib`` when it has none or a guess."""
    calib = getattr(camera, "calibration", None)
    if not isinstance(calib, CameraCalibration) or calib.approximate:
        what = "approximate intrinsics (guessed from the image size)" if isinstance(calib, CameraCalibration) \
            else "no calibration"
        raise ConfigError(f"devices.camera: the camera has {what}; the needle's pose needs a measured lens model: "
                          f"calibrate the endoscope with the camera_calib plugin and give its file as "
                          f"devices.camera.calibration")
    return calib


def run(ctx: Any, config: dict) -> Results:
    """The whole run (see the module docstring)."""
    camera = ctx.device("camera")
    lens = Lens(camera_calibration(camera))
    needle = needle_geometry(config)
    th = thresholds(config)
    sequences = parse_sequences(config["sequences"])
    size = tuple(int(v) for v in lens.calibration.size)
    trackers = {m: NeedleTracker(m, lens, size, needle, th, search_px=config["search_px"],
                                 margin_px=config["margin_px"], max_change=config["max_change"],
                                 lambda_ratio=config["lambda_ratio"],
                                 depth_range=tuple(v / 1000.0 for v in config["working_range_mm"]),
                                 fps=float(getattr(camera, "fps", 0) or 30.0),
                                 ring_hue=tuple(config["ring_hue"])) for m in METHODS}
    primary = config["method"]
    truth = SimTruth.create(ctx.world, camera, config)
    hybrid, hand_eye_source = _hybrid(ctx, camera, config)
    aid, mesh_source = _mesh_aid(ctx, config)
    evaluation = Evaluation()
    log = _Log(ctx, primary)
    full_ms: list[float] = []
    aid_rows: list[dict] = []
    world_rows: list[dict] = []
    seq_index, n, ever_found = -1, 0, False
    tracker_dev = ctx.devices.get("tracker") if hybrid is not None else None
    fps = float(getattr(camera, "fps", 0) or 0)
    if not config["max_frames"] and fps and math.isfinite(sequences[-1].end_s):
        ctx.progress.total(int(round(sequences[-1].end_s * fps)))

    for frame in ctx.frames_of("camera", config["max_frames"] or None):
        if tracker_dev is not None:
            tracker_dev.read()
        k = _sequence_at(sequences, frame.stamp)
        if k is None:
            if frame.stamp >= sequences[-1].end_s:
                break
            continue
        if k != seq_index:
            seq_index = k
            for t in trackers.values():
                t.reset()
            log.event(f"sequence {sequences[k].name} starts at {frame.stamp:.2f} s")
        seq = sequences[k].name
        results = {m: t.process(frame.image, stamp=frame.stamp) for m, t in trackers.items()}
        if n % config["full_frame_every"] == 0:
            full = trackers[primary].process(frame.image, window=(0, 0, *size), update=False, stamp=frame.stamp)
            full_ms.append(full.ms)
        gt = truth.at(frame) if truth is not None else None
        for m, r in results.items():
            evaluation.add(sequence=seq, frame=frame.index, stamp=frame.stamp, method=m, result=r, truth=gt)
        ever_found = ever_found or any(r.segmentation.found for r in results.values())
        if not ever_found and n + 1 >= config["no_green_frames"]:
            _no_green(ctx, frame, trackers[primary].window.window(), n + 1, config)
        r = results[primary]
        T_cam_needle, meta = _publish(ctx, frame, results, lens, primary)
        world = hybrid.update(frame.stamp, T_cam_needle, meta=meta) if hybrid is not None else None
        if world is not None:
            world_rows.append(_world_row(world, truth.T_world_needle if gt is not None else None, frame, seq))
        line_cam, aid_row = _aid_step(aid, hybrid, config, frame, r, lens, gt)
        if aid_row is not None:
            aid_rows.append({"sequence": seq, "frame": frame.index, **aid_row})
        log.frame(n, frame, results, lens, line_cam, world, seq, config["record_every"])
        n += 1

    log.series(evaluation)
    experiments = {}
    if config["experiments"] and truth is not None:
        from surgapp_needle_ar.experiments import run_experiments
        experiments = run_experiments(ctx, camera, lens, needle, th, config)
    return _results(ctx, config, evaluation, sequences, full_ms, world_rows, aid_rows, experiments,
                    lens, hand_eye_source, mesh_source, n)


def _sequence_at(sequences: list[Sequence], stamp: float) -> int | None:
    for k, s in enumerate(sequences):
        if s.start_s <= stamp < s.end_s:
            return k
    return None


# ---------------------------------------------------------------------------------------------- truth

class SimTruth:
    """The simulator's truth for each image (the needle body's pose and the visible share of its wire)."""

    def __init__(self, world: Any, camera: Any, needle_body: str, frames: Any) -> None:
        self.world, self.camera, self.body, self.frames = world, camera, needle_body, frames
        self.T_world_needle: np.ndarray | None = None  # at the last image graded

    @classmethod
    def create(cls, world: Any, camera: Any, config: dict) -> "SimTruth | None":
        if world is None or not hasattr(camera, "K_true"):
            return None
        from surgapp.sim.needle import needle_model
        needle_model(world, config["needle_body"])  # ConfigError naming the body when missing
        return cls(world, camera, config["needle_body"], camera.frames)

    def at(self, frame: Any):
        from surgapp.sim.needle import needle_truth
        T_wc = self.frames.lookup("world", self.camera.frame, stamp=frame.stamp)
        T_wn = self.T_world_needle = self.frames.lookup("world", self.body, stamp=frame.stamp)
        return needle_truth(self.world, self.body, T_wc, self.camera.K_true, self.camera.dist_true,
                            self.camera.size, T_world_needle=T_wn)


# ---------------------------------------------------------------------------------------------- devices

def _hybrid(ctx: Any, camera: Any, config: dict) -> tuple[HybridTracking | None, str]:
    tracker = ctx.devices.get("tracker")
    tool = config["tracker_tool"]
    if tracker is None or not tool:
        return None, "no tracker"
    if tool not in getattr(tracker, "tools", []):
        raise ConfigError(f"params.tracker_tool: {tool!r} is not a tool of the tracker; its tools: "
                          f"{', '.join(getattr(tracker, 'tools', [])) or 'none'}")
    observed = getattr(tracker, "tool_frames", {}).get(tool)
    T, source = hand_eye(ctx.frames, tool=tool, camera_frame=camera.frame, observed=observed,
                         path=config["hand_eye"])
    return HybridTracking(ctx.frames, tracker_frame=tracker.frame, tool=tool, camera_frame=camera.frame,
                          T_tool_camera=T, max_age_s=config["max_age_s"]), source


def _mesh_aid(ctx: Any, config: dict):
    source = config["mesh"]
    if not source:
        return None, "none"
    from surgapp_needle_ar.mesh_aid import MeshAid
    if source.startswith("sim:"):
        if ctx.world is None:
            raise ConfigError(f"params.mesh: {source!r} names a simulated organ but the session has no [sim] world")
        from surgapp.sim.needle import organ_mesh_file
        return MeshAid(str(organ_mesh_file(ctx.world, source[4:]))), source
    return MeshAid(source, scale=config["mesh_scale"]), source


def _no_green(ctx: Any, frame: Any, window: tuple, frames: int, config: dict) -> None:
    """No green component in ``frames`` frames: the hue histogram of the search area into the recording, then
    bad input (exit 2): the video does not show the needle's colour, which the user fixes (white balance, the
    hue range), not a fault of the run."""
    import rerun as rr
    hist = hue_histogram(frame.image, window)
    if ctx.recorder.enabled:
        ctx.recorder.rec.log("needle_ar/hue_histogram", rr.BarChart(hist.astype(np.float64)))
        ctx.recorder.log_text("needle_ar/events", f"no green component in {frames} frames; hue histogram "
                              f"(10 deg bins, S >= 0.05) of the search area {window}: {hist.tolist()}", "ERROR")
    peak = f"peak near {10 * int(np.argmax(hist)) + 5} deg" if hist.sum() else "no saturated pixel"
    raise ConfigError(f"devices.camera: no green component in the first {frames} frames (params.no_green_frames; "
                      f"search area hue histogram at needle_ar/hue_histogram in the recording, {peak}; needle hue "
                      f"range params.h_min-h_max {config['h_min']:g}-{config['h_max']:g} deg): check the camera's "
                      f"white balance and the needle colour, or widen params.h_min/h_max")


# ---------------------------------------------------------------------------------------------- per frame

def _publish(ctx: Any, frame: Any, results: dict, lens: Lens, primary: str) -> tuple[np.ndarray | None, dict]:
    """``T_<camera>_needle_<method>`` for each method's valid pose; returns the primary method's T and the meta
    published with it (its kind, and its sigma when it has a covariance), for the hybrid pose."""
    out, out_meta = None, {}
    for m, r in results.items():
        if r.pose is None:
            continue
        T = pose_T(r.pose, r.fit, lens)
        meta = {"kind": r.source}  # a band pose: the band's silhouette alone, a guess with its sigma, not measured
        sigma = cues.sigma_mm(r)  # the centre's largest stated 1-sigma, when it states a covariance
        if sigma is not None:
            meta["sigma_mm"] = round(sigma, 2)
        ctx.frames.set(frame.frame, f"needle_{m}", T, stamp=frame.stamp,
                       source=f"needle_ar {m}" + (" band (image only)" if r.source == "band" else ""), meta=meta)
        if m == primary:
            out, out_meta = T, meta
    return out, out_meta


def pose_T(pose, fit, lens: Lens) -> np.ndarray:
    """The needle frame in the camera: origin at the centre, z the normal, x toward the seen arc's middle."""
    from surgapp_needle_ar.disambiguation import backproject
    x = None
    if fit is not None and len(fit.points):
        mid = backproject(fit.points[len(fit.points) // 2][None], pose, lens.K)[0] - pose.center
        x = mid - (mid @ pose.normal) * pose.normal
    from surgapp.vision.circle_pose import plane_basis
    u, v = plane_basis(pose.normal, x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([u, v, pose.normal])
    T[:3, 3] = pose.center
    return T


def _world_row(world: WorldPose, T_world_true: np.ndarray | None, frame: Any, seq: str) -> dict:
    """One frame of hybrid tracking: stale or not, the tool's age, the world centre error against the truth."""
    row = {"sequence": seq, "frame": frame.index, "stale": world.stale, "tool_age_s": world.age_s,
           "has_pose": world.T_world_needle is not None, "world_center_mm": math.nan}
    if T_world_true is not None and world.T_world_needle is not None:
        row["world_center_mm"] = 1e3 * float(np.linalg.norm(world.T_world_needle[:3, 3] - T_world_true[:3, 3]))
    return row


def _aid_step(aid: Any, hybrid: Any, config: dict, frame: Any, r: Any, lens: Lens, gt: Any):
    """The navigation aid for the primary pose: the plane's cut line and the tip's distance to the organ.  Not for
    a band pose: its centre is uncertain by several mm (its stated sigma), and a cut line and tip distance drawn
    from it would look measured."""
    if aid is None or r.pose is None or r.source == "band":
        return None, None
    T_mesh_cam = _camera_in_mesh(hybrid, config, frame)
    if T_mesh_cam is None:
        return None, None
    from surgapp_needle_ar.disambiguation import backproject
    arc = r.pose.points(np.linspace(0, 2 * np.pi, 36))
    ends = backproject(r.fit.ends, r.pose, lens.K) if r.fit is not None else arc[:2]
    t0 = time.perf_counter()
    a = aid.update(T_mesh_cam, r.pose, arc, ends)
    ms = (time.perf_counter() - t0) * 1e3
    return a.line_cam, {"segments": int(len(a.segments_cam)), "visible": int(a.visible.sum()),
                        "tip_distance_mm": 1e3 * float(np.min(a.end_distances_m)),
                        "min_distance_mm": 1e3 * a.min_distance_m, "ms": ms}


def _camera_in_mesh(hybrid: Any, config: dict, frame: Any) -> np.ndarray | None:
    frames = hybrid.frames if hybrid is not None else None
    if frames is None:
        return None
    try:
        return frames.lookup(config["mesh_frame"], hybrid.camera, stamp=frame.stamp)
    except Exception:
        try:
            return frames.lookup(config["mesh_frame"], hybrid.camera)
        except Exception:
            return None


class _Log:
    """What the recording gets: annotated images, per-frame state events, poses, series and the AR visuals."""

    def __init__(self, ctx: Any, primary: str) -> None:
        self.ctx, self.rec, self.primary = ctx, ctx.recorder, primary
        self._last: dict[str, str] = {}
        self.sink = ctx.visuals

    def event(self, text: str, level: str = "INFO") -> None:
        self.rec.log_text("needle_ar/events", text, level)

    def frame(self, n: int, frame: Any, results: dict, lens: Lens, line_cam: Any, world: Any, seq: str,
              every: int) -> None:
        rec = self.rec
        rec.set_frame(n)
        rec.set_time(frame.stamp)
        states = " ".join(f"{m} {r.state}{' (predicted)' if r.predicted else ''}"
                          f"{' (from the band, image only)' if r.source == 'band' else ''}"
                          f"{(' (edge-on)' if r.pose is not None else ' (edge-on, not posed)') if r.edge_on else ''}"
                          for m, r in results.items())
        rec.log_text("needle_ar/state", f"{seq}: {states}", "WARN" if results[self.primary].state == DISCARDED else "INFO")
        if world is not None and world.stale:
            rec.log_text("needle_ar/world", f"world pose stale: tracker sample {world.age_s * 1e3:.0f} ms old", "WARN")
        if n % every == 0 and rec.enabled:
            text = f"{seq} {frame.index}: {states}"
            img = cues.annotate(frame.image, lens, results=results, primary=self.primary, line_cam=line_cam, text=text)
            rec.log_image("needle_ar/camera", img, K=frame.K)
        if self.sink is not None:
            r = results[self.primary]
            band = r.source == "band"  # edge-on, posed from the band's silhouette alone: never "ok"
            level = "ok" if r.state in (TRACKED, INIT) and not band else "warn"
            sig = cues.sigma_mm(r)
            status = {"state": r.state, "predicted": bool(r.predicted), "band": band, "ms": round(r.ms, 2),
                      "source": r.source, "sigma_mm": round(sig, 2) if sig is not None else math.nan,
                      "degenerate": bool(r.pose is not None and cues.degenerate(r.pose) or r.edge_on),
                      "world_stale": bool(world is not None and world.stale)}
            self.sink.replace("needle_ar/", cues.visuals(frame.frame, f"needle_{self.primary}", lens, r, line_cam,
                                                        status, level))
            self.sink.show_frame(frame)

    def series(self, evaluation: Evaluation) -> None:
        for m in METHODS:
            rows = evaluation.of(m)
            if not rows:
                continue
            t = np.array([r["stamp"] for r in rows])
            self.rec.log_series(f"needle_ar/{m}", "time", t,
                                center_mm=np.array([r["center_mm"] for r in rows]),
                                normal_deg=np.array([r["normal_deg"] for r in rows]),
                                ms=np.array([r["ms"] for r in rows]),
                                state=np.array([_STATE_CODE[r["state"]] for r in rows], dtype=float))


# ---------------------------------------------------------------------------------------------- results

def _results(ctx: Any, config: dict, ev: Evaluation, sequences: list[Sequence], full_ms: list[float],
             world_rows: list[dict], aid_rows: list[dict], experiments: dict, lens: Lens, hand_eye_source: str,
             mesh_source: str, n: int) -> Results:
    from surgapp.results.tables import write_table
    primary = config["method"]
    tracking = {}
    for s in sequences:
        by = {m: ev.tracking(m, s.name) for m in METHODS}
        tracking[s.name] = {**by[primary], "method": primary, "by_method": by}
    accuracy = {m: {**ev.accuracy(m), "by_sequence": {s.name: ev.accuracy(m, s.name) for s in sequences}}
                for m in METHODS}
    timing = {"ms_per_frame_median": ev.timing(primary), "ms_per_frame_full_median": describe(full_ms)["median"],
              "by_method": {m: ev.timing(m) for m in METHODS}, "full_frame_samples": len(full_ms)}
    fresh = [r["world_center_mm"] for r in world_rows if not r["stale"]]
    stale = [r["world_center_mm"] for r in world_rows if r["stale"]]
    hybrid = {"hand_eye": hand_eye_source, "frames": len(world_rows),
              "stale_pct": 100 * float(np.mean([r["stale"] for r in world_rows])) if world_rows else math.nan,
              "median_world_center_mm": describe(fresh)["median"],
              "median_world_center_mm_when_stale": describe(stale)["median"]}
    if world_rows:
        write_table(world_rows, ctx.artifacts / "hybrid")
    aid = {"mesh": mesh_source, "frames": len(aid_rows),
           "median_ms": describe([r["ms"] for r in aid_rows])["median"],
           "median_visible_segments": describe([r["visible"] for r in aid_rows])["median"],
           "median_tip_distance_mm": describe([r["tip_distance_mm"] for r in aid_rows])["median"]}
    if ev.rows:
        write_table(ev.rows, ctx.artifacts / "frames")
    if aid_rows:
        write_table(aid_rows, ctx.artifacts / "mesh_aid")
    for name, table in experiments.get("tables", {}).items():
        write_table(table, ctx.artifacts / name)
    data = {"frames": n, "method": primary, "calibration": lens.calibration.source or "camera",
            "tracking": tracking, "accuracy": accuracy, "timing": timing, "hybrid": hybrid, "mesh_aid": aid,
            "experiments": experiments}
    metrics = {"frames": n}
    for m in METHODS:
        a = accuracy[m]
        metrics.update({f"{m}_median_center_mm": a["median_center_mm"], f"{m}_median_normal_deg": a["median_normal_deg"],
                        f"{m}_wrong_normal_pct": a["wrong_normal_pct"]})
    for s in sequences:
        metrics[f"{s.name}_tracked_visible_pct"] = tracking[s.name]["tracked_visible_pct"]
    metrics["ms_per_frame_median"] = timing["ms_per_frame_median"]
    return Results(data=data, metrics=metrics)
