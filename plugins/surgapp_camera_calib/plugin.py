"""The camera_calib plugin: calibrate any camera from a board (intrinsics), a camera against a robot or tracker
(hand-eye), or a stereo pair, and write calibrations the other sessions load.

Modes (``params.mode``):

- ``intrinsics`` (default): views of ``params.board`` from the ``camera`` role, taken automatically when the
  board is still and adds coverage (live) or every usable one (an image folder); calibrateCamera with the std devs
  and per-view errors of calibrateCameraExtended (``surgapp.vision.calibrate``), outlier views removed and the solve repeated; ``artifacts/calibration.json`` + ``.yaml`` and optionally
  ``params.save_to`` (see ``intrinsics.py``);
- ``hand_eye``: a robot (or a tracker) and a camera, N poses, all of OpenCV's hand-eye methods, the mount
  saved as a registry calibration file (``hand_eye_mode.py``);
- ``stereo``: camera roles ``left`` and ``right`` (``stereo_mode.py``).

This module stays light (stdlib + the plugin contract): the work is imported inside ``run``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from surgapp.errors import ConfigError
from surgapp.plugin import DeviceRole, Param, Plugin, Results

MODES = ("intrinsics", "hand_eye", "stereo")
SELECTIONS = ("auto", "live", "all")


class CameraCalibPlugin(Plugin):
    name = "camera_calib"
    title = "Camera calibration"
    description = ("Calibrates a camera's intrinsics from a chessboard or ChArUco board (live, video, image folder "
                   "or simulation), a camera's mount on a robot or tracker (hand-eye), or a stereo pair; writes "
                   "calibration files every camera backend and the frame registry load.")
    params = (
        Param("mode", str, "intrinsics", "what to calibrate", choices=MODES),
        Param("board", dict, {}, "the board: {kind = \"chessboard\", cols = 9, rows = 6, square_length_m = 0.025} "
              "(inner corners) or {kind = \"charuco\", cols = 5, rows = 7, square_length_m = 0.04, marker_length_m "
              "= 0.02, dictionary = \"DICT_6X6_250\"} (squares)"),
        Param("model", str, "pinhole", "lens model: pinhole (5 coefficients), rational (8) or fisheye (cv2.fisheye)",
              choices=("pinhole", "rational", "fisheye")),
        Param("max_frames", int, 0, "stop after this many frames (0: until the stream ends or max_views)", min=0),
        Param("max_views", int, 0, "stop once this many views are taken (0: no limit)", min=0),
        Param("selection", str, "auto", "which views: live (board still + new coverage), all (every usable "
              "view), auto (all for an image folder, live otherwise)", choices=SELECTIONS),
        Param("still_px", float, 1.0, "live selection: the board counts as still when its corners moved less than "
              "this since the previous frame", min=0.01, unit="px"),
        Param("min_new_cells", int, 2, "live selection: a view must reach this many new cells of an 8 x 6 grid "
              "over the image (or a new tilt / distance bin)", min=0),
        Param("refine", str, "none", "corner refinement of the views calibrated from: none (OpenCV's corners, "
              "as its own calibration sample has them) or edges (each corner re-fitted on the square edges through "
              "it: on exact renders 0.07 % truer focal, 2.4x the calibration time)", choices=("none", "edges")),
        Param("min_views", int, 6, "fewest usable views to calibrate from", min=4),
        Param("reject_factor", float, 3.0, "a view whose RMS is above this x the median (and 0.2 px above it) "
              "is an outlier: removed and the calibration repeated", min=1.0),
        Param("save_to", str, "", "also write the calibration here (.json, .yaml, .yml or .xml)"),
        Param("overwrite", bool, False, "replace an existing save_to file (the old one is kept as .bak)"),
        Param("record_images", bool, True, "log every taken view's image with its corners and re-projections"),
        # hand-eye
        Param("setup", str, "eye_in_hand", "hand-eye: camera on the robot (eye_in_hand) or fixed, looking at a "
              "robot-held board (eye_to_hand)", choices=("eye_in_hand", "eye_to_hand")),
        Param("poses", int, 15, "hand-eye: robot poses to visit", min=3),
        Param("rotation_spread_deg", float, 25.0, "hand-eye: tilt of the camera's viewing direction between "
              "poses, about the board's centre", min=1.0, max=60.0, unit="deg"),
        Param("standoff_m", float, 0.0, "hand-eye: camera-to-board distance of the planned poses (0: from the "
              "start pose)", min=0.0, unit="m"),
        Param("board_frame", str, "", "hand-eye (simulation): the sim body carrying the board, for the truth and "
              "the pose plan (default: the first charuco/chessboard target)"),
        Param("hand_eye_method", str, "reprojection", "hand-eye: the method whose result is saved (reprojection: "
              "every corner's re-projection error minimised through the robot poses, from Shah's solution)",
              choices=("reprojection", "tsai", "park", "horaud", "andreff", "daniilidis", "shah", "li")),
        Param("refine_intrinsics", bool, True, "hand-eye, reprojection method: re-estimate fx and fy with the mount "
              "(the robot's known motions fix the scale; principal point and distortion kept)"),
        Param("tracker_tool", str, "", "hand-eye with a tracker instead of a robot: the tracked tool on the camera"),
        Param("frames_file", str, "", "hand-eye / stereo: also save the registry calibration here"),
    )
    devices = (
        DeviceRole("camera", "camera", optional=True, help="the camera to calibrate (intrinsics, hand-eye)",
                   needs_calibration=False),
        DeviceRole("robot", "robot", optional=True, help="hand-eye: the robot carrying the camera or the board"),
        DeviceRole("tracker", "tracker", optional=True, help="hand-eye: a tracker seeing a tool on the camera"),
        DeviceRole("left", "camera", optional=True, help="stereo: left camera", needs_calibration=False),
        DeviceRole("right", "camera", optional=True, help="stereo: right camera", needs_calibration=False),
    )
    panel = "surgapp_camera_calib.panel:create"
    requires = ("numpy", "cv2", "scipy", "surgapp.vision.calibrate", "surgapp.vision.hand_eye",
                "surgapp_camera_calib.intrinsics")

    def validate(self, params: Any) -> dict:
        config = super().validate(params)
        if not config["board"]:
            raise ConfigError("params.board: missing; e.g. board = {kind = \"chessboard\", cols = 9, rows = 6, "
                              "square_length_m = 0.025} (inner corners)")
        from surgapp.vision.boards import parse_board
        parse_board(config["board"], "params.board")
        for key, suffixes in (("save_to", (".json", ".yaml", ".yml", ".xml")), ("frames_file", (".json",))):
            if config[key] and Path(config[key]).suffix.lower() not in suffixes:
                raise ConfigError(f"params.{key}: {config[key]!r} needs one of the suffixes {', '.join(suffixes)}")
            check_output(config[key], config["overwrite"], f"params.{key}")
        return config

    def blueprint(self) -> Any:
        import rerun.blueprint as rrb
        return rrb.Blueprint(rrb.Horizontal(
            rrb.Spatial2DView(origin="calib/views", name="views: corners (green), re-projections (red)"),
            rrb.Vertical(rrb.Spatial2DView(origin="calib/coverage", name="coverage"),
                         rrb.TimeSeriesView(origin="calib/stats", name="per-view RMS (px)"))))

    def run(self, ctx: Any, config: dict) -> Results:
        if config["mode"] == "intrinsics":
            from surgapp_camera_calib.intrinsics import run_intrinsics
            return run_intrinsics(ctx, config)
        if config["mode"] == "hand_eye":
            from surgapp_camera_calib.hand_eye_mode import run_hand_eye
            return run_hand_eye(ctx, config)
        from surgapp_camera_calib.stereo_mode import run_stereo
        return run_stereo(ctx, config)


def check_output(path: str, overwrite: bool, key: str) -> None:
    """Refuse, before any work, an output file that exists (unless overwrite) or has an unknown suffix."""
    if not path:
        return
    p = Path(path).expanduser()
    if p.is_dir():
        raise ConfigError(f"{key}: {p} is a folder; give a file name such as {p / 'calibration.json'}")
    if p.exists() and not overwrite:
        raise ConfigError(f"{key}: {p} exists; choose another file or set params.overwrite = true (the old file is "
                          f"kept as {p.name}.bak)")
    if not p.parent.exists():
        raise ConfigError(f"{key}: the folder {p.parent} does not exist")
