"""``mode = "intrinsics"``: capture board views, calibrate, write the calibration files, report.

The result is a ``surgapp.vision.calibration.CameraCalibration`` written to ``artifacts/calibration.json``
and ``artifacts/calibration.yaml`` (OpenCV FileStorage, readable by OpenCV's own tools) and, with
``params.save_to``, there too: any camera backend loads it with ``calibration = "PATH"``.  In simulation
the run also reports its errors against the camera's true K (``results.json`` ``truth``).
"""

from __future__ import annotations

import datetime as dt
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from surgapp.errors import Cancelled, ConfigError, DeviceError
from surgapp.plugin import Results
from surgapp.vision.boards import parse_board
from surgapp.vision.calibrate import CalibrationOutcome, calibrate_views, reprojections
from surgapp.vision.calibration import CameraCalibration
from surgapp_camera_calib.capture import Capture, View, frames_until, nothing_found_message
from surgapp_camera_calib.outputs import write_calibration
from surgapp_camera_calib.recording import CalibView, coverage_image
from surgapp_camera_calib.review import write_views


def run_intrinsics(ctx: Any, config: dict, role: str = "camera") -> Results:
    """Calibrate the camera of ``role``; see the module docstring."""
    camera = ctx.device(role)
    spec = parse_board(config["board"], "params.board")
    view = CalibView(ctx, getattr(camera, "frame", role) or role, config["record_images"])
    capture = Capture(spec, resolve_selection(config["selection"], ctx.session, role),
                      still_px=config["still_px"], min_new_cells=config["min_new_cells"], on_view=view.view_taken,
                      refine=config["refine"])
    try:
        for frame, decision in frames_until(ctx.frames_of(role, config["max_frames"] or None), capture,
                                            config["max_views"]):
            view.frame_status(frame, decision, len(capture.views), capture.selector.coverage,
                              capture.selector.covered)
    except (Cancelled, KeyboardInterrupt):  # a live capture ends when the user stops it: calibrate what we have
        if len(capture.views) < config["min_views"]:
            raise
        ctx.log.info("camera_calib: capture stopped by the user after %d views; calibrating", len(capture.views))
    except DeviceError as exc:
        if _backend(ctx.session, role) == "playback":  # a corrupt or odd-sized file the user gave: bad input
            raise ConfigError(f"{exc}; a calibration needs readable images of one size (remove or fix that "
                              f"file)") from None
        raise
    outcome = calibrate_capture(capture, config)
    for warning in outcome.warnings:
        ctx.log.warning("camera_calib: %s", warning)
    views = capture.views
    reprojected = [reprojections(outcome.final, outcome.model, views[k].object_points, pos)
                   for pos, k in enumerate(outcome.final.views)]
    view.calibrated(views, outcome, reprojected, coverage_image(outcome.size, views, outcome.final.views))
    calib = to_calibration(outcome, spec.to_table(), device=_device_name(ctx.session, role, camera))
    files = write_calibration(calib, ctx.artifacts, config["save_to"], config["overwrite"])
    summary = capture_summary(capture)
    data = results_data(outcome, views, calib, summary)
    data["views_file"] = str(write_views(ctx.artifacts, views, outcome.size, spec.to_table(), calib.device, config,
                                         summary))
    truth = sim_truth(camera, outcome)
    if truth is not None:
        data["truth"] = truth
    data["files"] = [str(p) for p in files]
    ctx.recorder.log_text("calib/log", f"calibrated from {len(outcome.final.views)} views: RMS "
                                       f"{outcome.final.rms_px:.3f} px, fx {calib.K[0, 0]:.2f} fy {calib.K[1, 1]:.2f}")
    metrics = {"rms_px": data["rms_px"], "views_used": data["views_used"], "views_rejected": data["views_rejected"],
               "fx": float(calib.K[0, 0]), "fy": float(calib.K[1, 1])}
    if truth is not None:
        metrics.update(focal_error_pct=truth["focal_error_pct"],
                       principal_point_error_px=truth["principal_point_error_px"])
    return Results(data=data, metrics=metrics)


def resolve_selection(selection: str, session: Any, role: str) -> str:
    """``auto``: every usable view (``all``) for a folder of images, ``live`` selection for any stream (a video,
    a camera, a surgapp recording).  A folder of photos gets ``all`` under ``live`` too: each photo is a still
    view of its own, and stillness cannot be judged between two unrelated photos (so a live session switched
    to an image folder just works)."""
    if selection == "all":
        return selection
    table = (session or {}).get("devices", {}).get(role, {})
    path = table.get("path")
    folder = table.get("backend") == "playback" and path and Path(path).expanduser().is_dir() \
        and not (Path(path).expanduser() / "camera.json").exists()
    return "all" if folder else "live"


def calibrate_capture(capture: Capture, config: dict) -> CalibrationOutcome:
    """Calibrate from the captured views; ConfigError naming what to fix when there is too little to go on."""
    views = capture.views
    if not views:
        if capture.stats.frames == 0:
            raise ConfigError("the camera delivered no frame; check devices.camera (an empty folder or video?)")
        if capture.stats.frames_with_board == 0:
            raise ConfigError(nothing_found_message(capture.spec, capture.stats))
    if len(views) < config["min_views"]:
        cut = config["max_frames"] and capture.stats.frames >= config["max_frames"]
        raise ConfigError(f"only {len(views)} usable board view{'s' if len(views) != 1 else ''} in "
                          f"{capture.stats.frames} frames (the board was seen in {capture.stats.frames_with_board}); "
                          f"at least {config['min_views']} are needed: "
                          + (f"params.max_frames = {config['max_frames']} stopped the capture, set it to 0 to use "
                             f"the whole stream" if cut else "show the board in more poses (tilted, near and far, "
                                                             "across the image) or lower params.min_views"))
    return calibrate_views([v.object_points for v in views], [v.image_points for v in views], capture.stats.size,
                           model=config["model"], reject_factor=config["reject_factor"],
                           min_views=config["min_views"])


def to_calibration(outcome: CalibrationOutcome, board: dict, *, device: str) -> CameraCalibration:
    """The final pass as the one calibration type, with how it was obtained."""
    final, first = outcome.final, outcome.passes[0]
    std = None if final.std_intrinsics is None else {k: final.std_intrinsics[k] for k in ("fx", "fy", "cx", "cy")}
    meta = {"views_used": len(final.views), "views_rejected": len(outcome.rejected),
            "first_pass": {"views": len(first.views), "rms_px": first.rms_px}, "method": _method(outcome.model),
            "warnings": list(outcome.warnings)}
    if final.std_intrinsics is not None:
        meta["std_dist"] = final.std_intrinsics["dist"]
    return CameraCalibration(K=final.K, dist=final.dist, size=outcome.size, model=outcome.model,
                             rms_px=final.rms_px, per_view_rms_px=final.per_view_rms_px, std_intrinsics=std,
                             board=board, date=dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
                             device=device, source="camera_calib", meta=meta)


def _method(model: str) -> str:
    return {"fisheye": "cv2.fisheye.calibrate", "rational": "cv2.calibrateCameraExtended"}.get(
        model, "cv2.calibrateCamera + intrinsic_std_devs")


def capture_summary(capture: Capture) -> dict:
    """What the capture saw, for results.json (and views.json, so a re-calibration reports the same)."""
    return {"frames": capture.stats.frames, "frames_with_board": capture.stats.frames_with_board,
            "coverage_pct": 100.0 * capture.selector.coverage if capture.selector else 0.0}


def results_data(outcome: CalibrationOutcome, views: list[View], calib: CameraCalibration,
                 summary: dict, dropped: Sequence[int] = ()) -> dict:
    """results.json: the fields the issue fixes, then both passes and every view (``dropped``: views the user
    dropped after the run, see ``review.py``)."""
    final, first = outcome.final, outcome.passes[0]
    used = {k: pos for pos, k in enumerate(final.views)}
    first_rms = dict(zip(first.views, first.per_view_rms_px))
    return {
        "K": calib.K.tolist(), "dist": calib.dist.tolist(), "rms_px": final.rms_px,
        "image_size": list(outcome.size), "views_used": len(final.views), "views_rejected": len(outcome.rejected),
        "per_view_rms_px": list(final.per_view_rms_px),
        "std_intrinsics": calib.std_intrinsics,
        "model": outcome.model, "warnings": list(outcome.warnings),
        "first_pass": {"K": first.K.tolist(), "dist": first.dist.tolist(), "rms_px": first.rms_px,
                       "views": len(first.views), "per_view_rms_px": list(first.per_view_rms_px)},
        "passes": len(outcome.passes),
        "rejected_frames": [views[k].frame_index for k in outcome.rejected],
        "views": [{"frame": v.frame_index, "corners": int(len(v.ids)), "first_pass_rms_px": first_rms.get(k),
                   "rms_px": final.per_view_rms_px[used[k]] if k in used else None,
                   "tilt_deg": float(final.tilts_deg[used[k]]) if k in used else None,
                   "used": k in used, "dropped": k in dropped} for k, v in enumerate(views)],
        "views_dropped": list(dropped),
        **summary,
    }


def sim_truth(camera: Any, outcome: CalibrationOutcome) -> dict | None:
    """Errors against a simulated camera's true intrinsics (None for any other camera)."""
    from surgapp.sim.camera import SimCamera
    if not isinstance(camera, SimCamera):
        return None
    K, Kt = outcome.final.K, camera.K_true
    fx, fy = 100 * (K[0, 0] / Kt[0, 0] - 1), 100 * (K[1, 1] / Kt[1, 1] - 1)
    dc = K[:2, 2] - Kt[:2, 2]
    return {"focal_error_pct": float(max(abs(fx), abs(fy))), "principal_point_error_px": float(np.hypot(*dc)),
            "fx_error_pct": float(fx), "fy_error_pct": float(fy), "cx_error_px": float(dc[0]),
            "cy_error_px": float(dc[1]), "K_true": Kt.tolist(), "dist_true": camera.dist_true.tolist(),
            "noise_sigma": float(camera.noise_sigma)}


def _backend(session: Any, role: str) -> str:
    return str((session or {}).get("devices", {}).get(role, {}).get("backend", ""))


def _device_name(session: Any, role: str, camera: Any) -> str:
    table = (session or {}).get("devices", {}).get(role, {})
    where = table.get("source", table.get("path", ""))
    return f"{table.get('backend', getattr(camera, 'backend', ''))}{':' + str(where) if where != '' else ''}"
