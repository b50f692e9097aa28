"""The dvrk_calib plugin: paper 004's camera-to-PSM calibration and its validation.

Steps (one module each): ``step1_camera_marker`` (g_McC from a tracked board, eq. 4-5), ``step2_kinematics``
(joint sweeps -> axes, P, g_MpP, an identified DH table), ``step3_update`` (g_PC from one averaged tracker
snapshot, eq. 3), ``validation`` (reaching, rotation, online update), ``peer`` (OpenCV hand-eye with the
nominal kinematics).  Frames carry the paper's names in the registry (``frames``).  The module is light:
everything heavy is imported in ``run``.
"""

from __future__ import annotations

from typing import Any

from surgapp.errors import ConfigError
from surgapp.plugin import DeviceRole, Param, Plugin, Results

PAPER_G_MDD = [[0.0, 0.0, -1.0, 0.0], [-1.0, 0.0, 0.0, -0.08], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
DEFAULT_BOARD = {"kind": "charuco", "cols": 6, "rows": 5, "square_length_m": 0.01, "marker_length_m": 0.007,
                 "dictionary": "DICT_4X4_50"}
DEFAULT_POI_BOARD = {"kind": "charuco", "cols": 6, "rows": 5, "square_length_m": 0.012, "marker_length_m": 0.008,
                     "dictionary": "DICT_5X5_50"}
DEFAULT_TIP_MARKER = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.03], [0.0, 0.0, 1.0, -0.03], [0.0, 0.0, 0.0, 1.0]]
STAGING = {"poi_board": "poi_board", "calib_board": "calib_board", "camera_holder": "endoscope_holder",
           "robot_body": "psm", "needle": "needle"}


class DvrkCalibPlugin(Plugin):
    name = "dvrk_calib"
    title = "dVRK camera-to-PSM calibration (paper 004)"
    description = ("Registers the endoscope to the PSM through an optical tracker: camera-to-marker from a tracked "
                   "board, the PSM's base and identified kinematics from joint sweeps, the online update from one "
                   "snapshot; validated by reaching board corners and commanded gripper angles.")
    params = (
        Param("board", dict, DEFAULT_BOARD, "step 1's calibration board (a board table: ChArUco by default; a plain "
              "checkerboard is ambiguous under a 180-degree turn)"),
        Param("board_marker_offset", list, PAPER_G_MDD, "g_MdD, the board's machined marker-to-grid transform "
              "(4x4, m; paper eq. 2)"),
        Param("tip_marker_offset", list, DEFAULT_TIP_MARKER, "g_tipMt, the tooltip adapter's marker offset (4x4, m)"),
        Param("calibration_file", str, "", "a saved calibration (steps 1-2) to use instead of running them; "
              "refused when made for another robot_id or tool"),
        Param("robot_id", str, "sim-psm", "the PSM's id (serial) written into and checked against calibration files"),
        Param("tool", str, "large_needle_driver", "the instrument on the PSM (its kinematics are calibrated with it)"),
        Param("step1_samples", int, 500, "board samples for step 1 (the paper's 500)", min=10),
        Param("alpha_m_per_rad", float, 0.01, "eq. 5's rotation weight alpha (m per rad)", min=0.0),
        Param("sweep_insertion_m", float, 0.15, "insertion during the J1/J2/J6 sweeps", min=0.03, max=0.24, unit="m"),
        Param("sphere_insertions_m", list, [0.08, 0.12, 0.16, 0.20], "insertions of the J4/J5 sphere sweeps",
              item=float, min_len=2, min=0.03, max=0.24),
        Param("arc_points", int, 25, "stops per J1/J2/J6 arc", min=5),
        Param("wrist_grid", int, 5, "J4 x J5 grid size per sphere", min=3),
        Param("random_poses", int, 30, "extra seeded random poses for the identification (0: sweeps only)", min=0),
        Param("frames_per_stop", int, 1, "tracker readings per sweep stop", min=1),
        Param("snapshot_frames", int, 100, "tracker frames averaged in step 3 (1: the paper's single snapshot)", min=1),
        Param("validate", bool, True, "run the reaching, rotation and update validation"),
        Param("poi_board", dict, DEFAULT_POI_BOARD, "the validation board (its corners are the points of interest)"),
        Param("board_poses", int, 13, "validation board poses (the paper's 13)", min=1),
        Param("points_per_pose", int, 15, "corners reached per pose (the paper's 15)", min=1),
        Param("rotation_trials", int, 100, "rotation trials per commanded angle (the paper's 100)", min=1),
        Param("angles_deg", list, [90.0, 60.0, 30.0], "commanded gripper angles to the board", item=float,
              min_len=1, min=10.0, max=90.0),
        Param("update_configurations", int, 5, "passive-joint configurations for the online update test", min=0),
        Param("update_sets", int, 5, "board poses reached per update configuration", min=1),
        Param("grasp_trials", int, 20, "needle grasps before any passive-joint move (the paper's 20; 0: none)", min=0),
        Param("grasps_per_update", int, 5, "needle grasps after each passive-joint configuration (the paper's 5)",
              min=0),
        Param("needle_radius_m", float, 0.0085, "the needle's radius (its circle: what the image is fitted with)",
              min=0.001, unit="m"),
        Param("needle_wire_m", float, 0.001, "the needle's wire diameter", min=0.0001, unit="m"),
        Param("needle_arc_deg", float, 180.0, "the needle's arc (how much of its circle the wire covers)",
              min=30.0, max=360.0),
        Param("grasp_backgrounds", list, ["bg_white", "bg_photo", "bg_pad"], "simulation: the world bodies the "
              "needle is laid on in turn (the paper's white surface, printout of a procedure, pad)", item=str),
        Param("stereo", bool, False, "deproject the validation corners binocularly (a camera_right device, "
              "calibrated as a pair on stereo_views static board poses) instead of by mono PnP"),
        Param("stereo_views", int, 8, "static board poses for the stereo calibration", min=3),
        Param("peer", bool, True, "run OpenCV's hand-eye with the nominal kinematics on the same data"),
        Param("peer_samples", int, 60, "sweep samples the hand-eye peer uses (its solvers grow with n squared)", min=3),
        Param("truth_tip", str, "psm_true_tool_tip", "simulation: registry frame of the true tool tip"),
        Param("truth_poi_grid", str, "poi_board_grid", "simulation: registry frame of the true validation board"),
        Param("staging", dict, STAGING, "simulation: the world bodies the staging moves"),
    )
    devices = (DeviceRole("camera", "camera", help="the endoscope (sim, opencv, ...)"),
               DeviceRole("tracker", "tracker", help="tools named Mc, Mp, Md, Mt (the paper's markers)"),
               DeviceRole("psm", "robot", help="sim-psm or dvrk"),
               DeviceRole("camera_right", "camera", optional=True, help="the endoscope's right channel (stereo)"))
    panel = "surgapp_dvrk_calib.panel:create"
    requires = ("scipy", "cv2", "surgapp_dvrk_calib.procedure")

    def validate(self, params: Any) -> dict:
        config = super().validate(params)
        for key in ("board_marker_offset", "tip_marker_offset"):
            _check_T(config[key], f"params.{key}")
        for key in ("board", "poi_board"):
            if not isinstance(config[key].get("kind"), str):
                raise ConfigError(f"params.{key}: a board table needs kind = \"charuco\" | \"chessboard\" | ...")
        unknown = set(config["staging"]) - set(STAGING)
        if unknown:
            raise ConfigError(f"params.staging: unknown key(s) {sorted(unknown)}; valid: {', '.join(STAGING)}")
        config["staging"] = {**STAGING, **config["staging"]}
        return config

    def run(self, ctx: Any, config: dict) -> Results:
        from surgapp_dvrk_calib import procedure

        data, metrics = procedure.run(ctx, config)
        return Results(data=data, metrics=metrics)


def _check_T(value: Any, key: str) -> None:
    ok = isinstance(value, list) and len(value) == 4 and all(
        isinstance(r, list) and len(r) == 4 and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in r)
        for r in value)
    if not ok or [float(v) for v in value[3]] != [0.0, 0.0, 0.0, 1.0]:
        raise ConfigError(f"{key}: expected a 4x4 rigid transform as 4 rows of 4 numbers (m), last row [0, 0, 0, 1]")
    import math
    R = [[float(v) for v in r[:3]] for r in value[:3]]
    for i in range(3):
        for j in range(3):
            dot = sum(R[k][i] * R[k][j] for k in range(3))
            if not math.isclose(dot, 1.0 if i == j else 0.0, abs_tol=1e-6):
                raise ConfigError(f"{key}: the upper-left 3x3 is not a rotation matrix (columns must be orthonormal)")
