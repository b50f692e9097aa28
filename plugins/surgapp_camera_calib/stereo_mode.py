"""``mode = "stereo"``: camera roles ``left`` and ``right`` see the board at once; each camera is calibrated
from its own images of the pairs, then ``cv2.stereoCalibrate`` (intrinsics kept) and ``cv2.stereoRectify``
give the pair's R, T, baseline and rectification.

A pair is taken (live) when the board is still in both images and adds coverage in either, or (batch)
whenever both see a usable board.  Outputs: ``artifacts/calibration_left.json`` / ``_right.json`` (+ .yaml),
``artifacts/stereo.json`` (both intrinsics and the pair) and ``artifacts/stereo_frames.json`` (the registry
edge ``T_<left>_<right>``, loadable with ``FrameRegistry.load``; ``params.frames_file`` writes it there too).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from surgapp.errors import ConfigError, EndOfStream
from surgapp.plugin import Results
from surgapp.results.fileio import atomic_write_json
from surgapp.vision.boards import parse_board
from surgapp.vision.calibrate import calibrate_views, usable_view
from surgapp.vision.calibration import approximate_calibration
from surgapp.vision.coverage import ViewSelector
from surgapp.vision.detection import detect_board
from surgapp.vision.errors import pose_error
from surgapp.vision.pnp import PnPError, solve_pnp
from surgapp.vision.stereo import common_points, stereo_calibrate
from surgapp_camera_calib.intrinsics import resolve_selection, sim_truth, to_calibration
from surgapp_camera_calib.outputs import write_calibration, write_edge


def run_stereo(ctx: Any, config: dict) -> Results:
    """See the module docstring."""
    if config["model"] == "fisheye":
        raise ConfigError("params.model: stereo mode calibrates pinhole or rational lenses (cv2.stereoCalibrate); "
                          "calibrate fisheye cameras one by one in intrinsics mode")
    left, right = ctx.device("left"), ctx.device("right")
    spec = parse_board(config["board"], "params.board")
    selection = resolve_selection(config["selection"], ctx.session, "left")
    pairs, frames, size = _capture(ctx, left, right, spec, selection, config)
    if len(pairs) < config["min_views"]:
        raise ConfigError(f"stereo: only {len(pairs)} views with the board seen by both cameras in {frames} frame "
                          f"pairs; at least {config['min_views']} needed: hold the board where both cameras see it, "
                          f"still, in more poses")
    outcomes = {}
    for side, k in (("left", 0), ("right", 1)):
        outcomes[side] = calibrate_views([p[k][0] for p in pairs], [p[k][1] for p in pairs], size,
                                         model=config["model"], reject_factor=config["reject_factor"],
                                         min_views=config["min_views"])
    used = sorted(set(outcomes["left"].final.views) & set(outcomes["right"].final.views))
    obj, pl, pr = [], [], []
    for k in used:
        (_, i_l, ids_l), (_, i_r, ids_r) = pairs[k][0], pairs[k][1]
        o, a, b = common_points(ids_l, i_l, ids_r, i_r, spec.object_points())
        if usable_view(o):
            obj.append(o), pl.append(a), pr.append(b)
    fl, fr = outcomes["left"].final, outcomes["right"].final
    pair = stereo_calibrate(obj, pl, pr, fl.K, fl.dist, fr.K, fr.dist, size)
    calibs = {side: to_calibration(outcomes[side], spec.to_table(), device=f"{side} camera")
              for side in ("left", "right")}
    files = []
    for side, calib in calibs.items():
        files += write_calibration(calib, ctx.artifacts, "", False, stem=f"calibration_{side}")
    doc = {"left": calibs["left"].to_dict(), "right": calibs["right"].to_dict(), **pair.to_dict(),
           "frames": {"left": left.frame, "right": right.frame}}
    files.append(atomic_write_json(ctx.artifacts / "stereo.json", doc))
    files += _save_frames(ctx, left.frame, right.frame, pair, config)
    data = {"T_left_right": pair.T_left_right.tolist(), "baseline_m": pair.baseline_m, "stereo_rms_px": pair.rms_px,
            "views": pair.views, "pairs_taken": len(pairs), "frames": frames,
            "left": {"K": fl.K.tolist(), "dist": fl.dist.tolist(), "rms_px": fl.rms_px,
                     "views_rejected": len(outcomes["left"].rejected)},
            "right": {"K": fr.K.tolist(), "dist": fr.dist.tolist(), "rms_px": fr.rms_px,
                      "views_rejected": len(outcomes["right"].rejected)},
            "files": [str(f) for f in files]}
    metrics = {"baseline_mm": 1e3 * pair.baseline_m, "stereo_rms_px": pair.rms_px, "views": pair.views}
    truth = _truth(ctx, left, right, outcomes, pair)
    if truth is not None:
        data["truth"] = truth
        metrics.update(baseline_error_mm=truth["baseline_error_mm"], pose_error_mm=truth["pose_error_mm"],
                       pose_error_deg=truth["pose_error_deg"])
    return Results(data=data, metrics=metrics)


def _capture(ctx: Any, left: Any, right: Any, spec: Any, selection: str, config: dict) -> tuple[list, int, tuple]:
    """Board views of both cameras at once: [((obj, img, ids) left, (obj, img, ids) right), ...]."""
    pairs: list = []
    selectors: dict = {}
    size = None
    n = 0
    limit = config["max_frames"]
    if limit:
        ctx.progress.total(limit)
    while not limit or n < limit:
        ctx.check_cancelled()
        try:
            fl, fr = left.grab(), right.grab()
        except EndOfStream:
            break
        n += 1
        ctx.progress.advance()
        shapes = {fl.image.shape[:2], fr.image.shape[:2]}
        if len(shapes) != 1:
            raise ConfigError(f"stereo: the cameras deliver {fl.image.shape[1]}x{fl.image.shape[0]} and "
                              f"{fr.image.shape[1]}x{fr.image.shape[0]}; stereo calibration needs one image size")
        if size is None:
            size = (fl.image.shape[1], fl.image.shape[0])
            selectors = {"left": ViewSelector(size, still_px=config["still_px"], min_new_cells=config["min_new_cells"]),
                         "right": ViewSelector(size, still_px=config["still_px"],
                                               min_new_cells=config["min_new_cells"])}
        obs = {side: detect_board(f.image, spec, refine=config["refine"]) for side, f in (("left", fl), ("right", fr))}
        ok = all(o.found and usable_view(o.object_points) for o in obs.values())
        if selection == "all":
            take = ok
        else:
            poses = {side: _rough_pose(o, size) if ok else None for side, o in obs.items()}
            d = {side: selectors[side].offer(obs[side].ids if ok else np.zeros(0),
                                             obs[side].image_points if ok else np.zeros((0, 2)), poses[side])
                 for side in obs}
            take = ok and d["left"].still and d["right"].still and (d["left"].taken or d["right"].taken)
        if take:
            pairs.append(tuple((o.object_points, o.image_points, o.ids) for o in (obs["left"], obs["right"])))
            _record(ctx, len(pairs) - 1, fl, fr, obs, config["record_images"])
        if config["max_views"] and len(pairs) >= config["max_views"]:
            break
    return pairs, n, size


def _rough_pose(obs: Any, size: tuple[int, int]) -> np.ndarray | None:
    try:
        return solve_pnp(obs.object_points, obs.image_points, approximate_calibration(size).K, None, method="ippe",
                         refine=False).T
    except PnPError:
        return None


def _record(ctx: Any, k: int, fl: Any, fr: Any, obs: dict, images: bool) -> None:
    rec = ctx.recorder
    rec.set_frame(int(fl.index))
    rec.set_time(float(fl.stamp))
    for side, f in (("left", fl), ("right", fr)):
        if images:
            rec.log_image(f"calib/stereo/{side}", f.image)
        rec.log_points2d(f"calib/stereo/{side}/corners", obs[side].image_points, colors=[(0, 200, 0)])
    rec.log_text("calib/log", f"stereo view {k} taken at frame {fl.index}")


def _save_frames(ctx: Any, left: str, right: str, pair: Any, config: dict) -> list[Path]:
    return write_edge(ctx, left, right, pair.T_left_right, source="camera_calib stereo", config=config,
                      meta={"baseline_m": pair.baseline_m, "rms_px": pair.rms_px, "views": pair.views},
                      note=f"stereo calibration ({pair.views} views, cv2.stereoCalibrate)", name="stereo_frames.json")


def _truth(ctx: Any, left: Any, right: Any, outcomes: dict, pair: Any) -> dict | None:
    truths = {side: sim_truth(cam, outcomes[side]) for side, cam in (("left", left), ("right", right))}
    if any(t is None for t in truths.values()) or ctx.world is None:
        return None
    T_true = ctx.frames.lookup(left.frame, right.frame)
    e = pose_error(pair.T_left_right, T_true)
    return {"T_left_right": T_true.tolist(), "baseline_m": float(np.linalg.norm(T_true[:3, 3])),
            "baseline_error_mm": 1e3 * (pair.baseline_m - float(np.linalg.norm(T_true[:3, 3]))),
            "pose_error_mm": e.translation_mm, "pose_error_deg": e.rotation_deg,
            "left": {k: truths["left"][k] for k in ("focal_error_pct", "principal_point_error_px")},
            "right": {k: truths["right"][k] for k in ("focal_error_pct", "principal_point_error_px")}}
