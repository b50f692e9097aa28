"""The whole procedure of paper 004 on the session's devices: steps 1-3, then the validation and the peer.

Reads top-down: ``run`` calls each step, records what it found, and assembles results.json.  Ground truth
(the simulator's frames) is only read to grade: it never enters a computation.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from surgapp.errors import ConfigError, PluginError
from surgapp.geometry import invert
from surgapp.kinematics.psm import PsmKinematics
from surgapp.results.tables import write_table
from surgapp.vision.boards import parse_board
from surgapp.vision.detection import detect_board
from surgapp.vision.errors import pose_error

from surgapp_dvrk_calib import calibration_file
from surgapp_dvrk_calib import frames as F
from surgapp_dvrk_calib import grasp, peer, step1_camera_marker, step2_kinematics, step3_update, stereo_view
from surgapp_dvrk_calib.confirm import confirmer_for
from surgapp_dvrk_calib.grasp import Grasper
from surgapp_dvrk_calib.board_view import BoardPose, BoardView
from surgapp_dvrk_calib.staging import ManualStaging, SimStaging
from surgapp_dvrk_calib.validation import Truth, Validator, reaching_summary, rotation_summary


@dataclass
class Timer:
    seconds: dict = field(default_factory=dict)

    def __call__(self, name: str, t0: float) -> None:
        self.seconds[name] = round(time.perf_counter() - t0, 4)


def run(ctx: Any, config: dict) -> tuple[dict, dict]:
    camera, tracker, robot = ctx.device("camera"), ctx.device("tracker"), ctx.device("psm")
    for role, dev, attr in (("psm", robot, "set_model"),):
        if not hasattr(dev, attr):
            raise ConfigError(f"devices.{role}: backend {getattr(dev, 'backend', '?')!r} cannot load an identified "
                              f"kinematic model (it has no set_model); use sim-psm or dvrk")
    timer = Timer()
    calib = camera.calibration
    T_Md_D = np.asarray(config["board_marker_offset"], float)
    T_tip_Mt = np.asarray(config["tip_marker_offset"], float)
    F.set_board_offset(ctx.frames, T_Md_D)
    staging = _staging(ctx, config)
    truth = _truth(ctx, camera, tracker, robot)

    results: dict[str, Any] = {}
    if config["calibration_file"]:
        saved = calibration_file.load(config["calibration_file"], robot_id=config["robot_id"], tool=config["tool"],
                                      like=_nominal(robot))
        T_Mc_C, T_Mp_P, table, sweep = saved["T_Mc_C"], saved["T_Mp_P"], saved["table"], None
        results["loaded_calibration"] = str(config["calibration_file"])
        staging.end_board_motion()
    else:
        T_Mc_C, T_Mp_P, table, sweep = _offline_steps(ctx, config, robot, staging, truth, calib, T_Md_D, T_tip_Mt,
                                                      timer, results)
        calibration_file.save(ctx.artifacts / "dvrk_calibration.json", robot_id=config["robot_id"],
                              tool=config["tool"], T_Mc_C=T_Mc_C, T_Mp_P=T_Mp_P, table=table, camera=camera.frame,
                              note=f"session {ctx.session.get('name', '')}, seed {ctx.seed}")
    F.set_camera_marker(ctx.frames, T_Mc_C)
    F.set_base_marker(ctx.frames, T_Mp_P)
    robot.set_model(table)
    results["dh_identified"] = _dh_table(_nominal(robot), truth.get("true_table"), table)
    if truth.get("true_table") is not None:
        results["dh_identified"]["fk_error_vs_true"] = _fk_error(table, truth["true_table"], robot.joint_limits, ctx.seed)
        results["dh_identified"]["nominal_fk_error_vs_true"] = _fk_error(_nominal(robot), truth["true_table"],
                                                                         robot.joint_limits, ctx.seed)

    # --- step 3 ---------------------------------------------------------------------------------------
    t0 = time.perf_counter()
    T_P_C, snap = step3_update.update(ctx.frames, tracker, config["snapshot_frames"])
    timer("step3", t0)
    hand_eye = {"frames": snap.frames, "dropped": snap.dropped}
    if truth.get("T_P_C") is not None:
        hand_eye["g_PC_error"] = _err(T_P_C, truth["T_P_C"]())

    results["hand_eye"] = hand_eye
    peers = {}
    if config["peer"] and sweep is not None:
        t0 = time.perf_counter()
        Q = np.array([s.q for s in sweep])
        M = np.array([s.T_N_Mt for s in sweep])
        for name, T_N_P in peer.base_in_tracker(Q, M, _nominal(robot), max_samples=config["peer_samples"]).items():
            peers[name] = invert(T_N_P) @ snap.T_N_Mc @ T_Mc_C  # g_PN g_NMc g_McC
        timer("peer_calibration", t0)

    # --- validation -------------------------------------------------------------------------------------
    if config["validate"]:
        t0 = time.perf_counter()
        kin = PsmKinematics(table)
        nominal_kin = PsmKinematics(_nominal(robot))
        val = Validator(robot, kin, Truth(config["truth_tip"], config["truth_poi_grid"]), staging)
        poi = BoardView(parse_board({"name": "poi", **config["poi_board"]}, "params.poi_board"))
        if config["stereo"]:
            poi.stereo = _stereo_pair(ctx, staging, poi, calib, config["stereo_views"])
            results["stereo"] = {"baseline_mm": 1000 * poi.stereo[1].baseline_m, "rms_px": poi.stereo[1].rms_px,
                                 "views": poi.stereo[1].views}
        reaches, turns, peer_reaches, peer_turns = [], [], {k: [] for k in peers}, {k: [] for k in peers}
        per_pose = max(1, math.ceil(config["rotation_trials"] * len(config["angles_deg"]) / config["board_poses"]
                                    / len(config["angles_deg"])))
        rng = np.random.default_rng(ctx.seed + 17)
        ctx.progress.message("validation: reaching and rotation")
        for k, board in enumerate(_board_poses(ctx, staging, poi, calib, config["board_poses"])):
            robot.set_model(table)
            reaches += val.reach(k, board, T_P_C, config["points_per_pose"])
            angles = [a for a in config["angles_deg"] for _ in range(per_pose)]
            turns += val.turn(k, board, T_P_C, angles, lambda n: int(rng.integers(n)))
            robot.set_model(_nominal(robot))
            pv = Validator(robot, nominal_kin, val.truth, staging)
            for name, T in peers.items():
                peer_reaches[name] += pv.reach(k, board, T, config["points_per_pose"])
                peer_turns[name] += pv.turn(k, board, T, list(config["angles_deg"]), lambda n: int(rng.integers(n)))
        robot.set_model(table)
        timer("validation", t0)
        grasp_rows: list = []
        right = None
        if staging.has_needle() and "camera_right" in ctx.devices and (config["grasp_trials"] or
                                                                          config["grasps_per_update"]):
            pair = poi.stereo or _stereo_pair(ctx, staging, poi, calib, config["stereo_views"])
            right = (ctx.device("camera_right"), pair[0], pair[1].T_left_right)
            results["grasp_stereo"] = {"baseline_mm": 1000 * pair[1].baseline_m, "rms_px": pair[1].rms_px}
        grasper = Grasper(robot, camera, calib, ctx.frames, staging, radius=config["needle_radius_m"],
                          arc=math.radians(config["needle_arc_deg"]), wire=config["needle_wire_m"], right=right)
        if staging.has_needle() and config["grasp_trials"]:
            t0 = time.perf_counter()
            ctx.progress.message("needle grasps")
            grasp_rows += [grasper.trial(k) for k in range(config["grasp_trials"])]
            staging.park_needle()
            timer("grasps", t0)
        if reaches:
            ctx.recorder.log_series("dvrk_calib/reaching", "point", np.arange(len(reaches)),
                                    error_mm=[r.error_mm for r in reaches])
        if turns:
            ctx.recorder.log_series("dvrk_calib/rotation", "trial", np.arange(len(turns)),
                                    error_deg=[t.error_deg for t in turns])
        results["reaching"] = reaching_summary(reaches)
        results["rotation"] = rotation_summary(_trim(turns, config))
        results["refused_targets"] = val.refused
        results["peer"] = {name: {"reaching_rms_mm": reaching_summary(peer_reaches[name]).get("rms_mm"),
                                  "reaching_max_mm": reaching_summary(peer_reaches[name]).get("max_mm"),
                                  "rotation_mean_deg": rotation_summary(peer_turns[name]).get("mean_deg"),
                                  "points": len(peer_reaches[name])} for name in peers}
        if peers and results["reaching"].get("rms_mm"):
            best = min(v["reaching_rms_mm"] for v in results["peer"].values() if v["reaching_rms_mm"] is not None)
            results["peer_ratio"] = best / results["reaching"]["rms_mm"]

        if config["update_configurations"]:
            t0 = time.perf_counter()
            ctx.progress.message("online update after passive-joint moves")
            upd, after = [], []
            for c in range(config["update_configurations"]):
                staging.move_passive_joints()
                T_P_C, _ = step3_update.update(ctx.frames, tracker, config["snapshot_frames"])
                for k, board in enumerate(_board_poses(ctx, staging, poi, calib, config["update_sets"])):
                    upd += val.reach(100 * (c + 1) + k, board, T_P_C, config["points_per_pose"])
                if staging.has_needle():
                    after += [grasper.trial(100 * (c + 1) + k) for k in range(config["grasps_per_update"])]
                    staging.park_needle()
            timer("update_validation", t0)
            results["update"] = {**reaching_summary(upd), "configurations": config["update_configurations"]}
        else:
            after = []
        results["grasps"] = _grasp_results(ctx, grasp_rows, after, staging)
    else:
        results["grasps"] = {"status": "not run: params.validate = false"}
    results["timing"] = timer.seconds
    metrics = {k: v for k, v in {
        "reaching_rms_mm": results.get("reaching", {}).get("rms_mm"),
        "reaching_max_mm": results.get("reaching", {}).get("max_mm"),
        "rotation_mean_deg": results.get("rotation", {}).get("mean_deg"),
        "update_rms_mm": results.get("update", {}).get("rms_mm"),
        "grasps": results["grasps"].get("success"),
        "grasps_after_update": results["grasps"].get("after_update", {}).get("success"),
        "peer_ratio": results.get("peer_ratio")}.items() if v is not None}
    return results, metrics


def _offline_steps(ctx: Any, config: dict, robot: Any, staging: Any, truth: dict, calib: Any, T_Md_D: np.ndarray,
                   T_tip_Mt: np.ndarray, timer: Timer, results: dict) -> tuple:
    """Steps 1 and 2 (the offline part): g_McC, g_MpP, the identified table and the sweep samples."""
    confirm = confirmer_for(ctx, robot)  # a real arm that may not move stops here, before step 1's handwork
    # --- step 1: the camera's marker
    t0 = time.perf_counter()
    ctx.progress.message("step 1: board seen by the camera and the tracker")
    view = BoardView(parse_board({"name": "calib", **config["board"]}, "params.board"))
    samples, dropped = step1_camera_marker.collect(ctx, lambda fr: _board(view, fr, calib), config["step1_samples"])
    t_collect = time.perf_counter()
    s1 = step1_camera_marker.solve(samples, T_Md_D, alpha=config["alpha_m_per_rad"], dropped=dropped)
    timer("step1_solve", t_collect)
    timer("step1", t0)
    step1 = s1.summary()
    if truth.get("T_Mc_C") is not None:
        step1["g_McC_error"] = _err(s1.T_Mc_C, truth["T_Mc_C"])
        step1["closed_form_g_McC_error"] = _err(s1.closed_form_T_Mc_C, truth["T_Mc_C"])
    ctx.log.info("step 1: %d samples, %d outliers, residual %.3f mm / %.3f deg", s1.samples, len(s1.outliers),
                 s1.translation_rms_mm, s1.rotation_rms_deg)
    p_x, r_x = step1_camera_marker.residuals(s1.T_Mc_C, samples, T_Md_D)
    ctx.recorder.log_series("dvrk_calib/step1", "sample", np.arange(len(samples)),
                            translation_mm=1000 * np.linalg.norm(p_x, axis=1),
                            rotation_deg=np.degrees(np.linalg.norm(r_x, axis=1)))
    staging.end_board_motion()

    # --- step 2: the PSM's base and kinematics
    t0 = time.perf_counter()
    ctx.progress.message("step 2: joint sweeps with the tooltip marker")
    stops = step2_kinematics.plan_sweeps(robot.joint_limits, insertion=config["sweep_insertion_m"],
                                         insertions=tuple(config["sphere_insertions_m"]),
                                         arc_points=config["arc_points"], wrist_grid=config["wrist_grid"],
                                         random_poses=config["random_poses"], seed=ctx.seed)
    sweep, dropped2 = step2_kinematics.collect(ctx, stops, frames_per_stop=config["frames_per_stop"], confirm=confirm)
    if confirm is not None:
        step2_kinematics.ask_before_moving(robot, "home", [robot.home_q], confirm)
    robot.home()
    t_fit = time.perf_counter()
    s2 = step2_kinematics.identify(sweep, _nominal(robot), T_tip_Mt, dropped=dropped2)
    ctx.recorder.log_points3d("dvrk_calib/step2/Mt_in_N", np.array([s.T_N_Mt[:3, 3] for s in sweep]))
    timer("step2_identify", t_fit)
    timer("step2", t0)
    step2 = s2.summary()
    if truth.get("T_N_P") is not None:
        step2["g_NP_error"] = _err(s2.T_N_P, truth["T_N_P"])
        step2["g_NP_geometric_error"] = _err(s2.T_N_P_geometric, truth["T_N_P"])
    results["step1"], results["step2"] = step1, step2
    return s1.T_Mc_C, s2.T_Mp_P, s2.table, sweep


# --- helpers ----------------------------------------------------------------------------------------------

def _grasp_results(ctx: Any, before: list, after: list, staging: Any) -> dict:
    """results.json `grasps`: before any passive-joint move, and `after_update`; every trial in a table."""
    if not staging.has_needle():
        return {"status": "not run: the world has no needle with collision = true (params.staging.needle)"}
    out = {**grasp.summary(before), "after_update": grasp.summary(after)}
    rows = before + after
    if rows:
        write_table([r.row() for r in rows], ctx.artifacts / "grasps")
        ctx.recorder.log_series("dvrk_calib/grasps", "trial", np.arange(len(rows)),
                                success=[float(r.success) for r in rows])
    return out


def _nominal(robot: Any) -> Any:
    return robot.nominal if hasattr(robot, "nominal") else robot.kin.nominal


def _board(view: BoardView, frame: Any, calib: Any) -> tuple[np.ndarray, float, int] | str:
    found = view(frame, calib)
    return found if isinstance(found, str) else (found.T_C_D, found.rms_px, len(found.ids))


def _board_poses(ctx: Any, staging: Any, view: BoardView, calib: Any, n: int, attempts: int = 4):
    """Place the validation board ``n`` times and yield its pose seen by the camera (a failed view: re-place)."""
    camera = ctx.device("camera")
    got = tries = 0
    while got < n:
        ctx.check_cancelled()
        tries += 1
        if tries > attempts * n:
            raise PluginError(f"validation: the camera found the validation board in only {got} of {tries - 1} "
                              f"placements; check its table (params.poi_board) and that it lies in view")
        staging.place_poi_board()
        ctx.device("psm").home()  # the shaft out of the camera's view of the board
        frame = camera.grab()
        found = view(frame, calib)
        if isinstance(found, BoardPose) and view.stereo is not None:
            found = _binocular(view, found, calib, ctx.device("camera_right").grab(), *view.stereo)
        if isinstance(found, BoardPose):
            got += 1
            yield found


def _stereo_pair(ctx: Any, staging: Any, view: BoardView, calib: Any, n: int) -> tuple:
    """(right camera's calibration, the pair's StereoCalibration) from ``n`` static placements of the board."""
    right = ctx.device("camera_right")
    views = []
    for _ in range(n):
        staging.place_poi_board()
        views.append((ctx.device("camera").grab(), right.grab()))  # the board is still: the same scene twice
    return right.calibration, stereo_view.calibrate_pair(views, view.spec, calib, right.calibration)


def _binocular(view: BoardView, left: BoardPose, calib_l: Any, frame_r: Any, calib_r: Any, pair: Any) -> BoardPose | str:
    """The left detection's corners triangulated with the right image's (only the corners both found)."""
    obs = detect_board(frame_r.image, view.spec, calib_r)
    ids, points = stereo_view.triangulate(left.ids, left.image_points, obs.ids, obs.image_points,
                                          calib_l, calib_r, pair)
    if len(ids) < view.min_corners:
        return "too few corners in both images"
    return BoardPose(left.T_C_D, left.rms_px, ids, view.spec.object_points()[ids], None, points)


def _trim(turns: list, config: dict) -> list:
    """At most ``rotation_trials`` per commanded angle (the paper's 100)."""
    out, count = [], {}
    for t in turns:
        if count.get(t.commanded_deg, 0) < config["rotation_trials"]:
            out.append(t)
            count[t.commanded_deg] = count.get(t.commanded_deg, 0) + 1
    return out


def _staging(ctx: Any, config: dict) -> Any:
    if ctx.world is None:
        return ManualStaging()
    names = config["staging"]
    needle = names["needle"] if names["needle"] in ctx.world.bodies() else None
    return SimStaging(ctx.world, ctx.frames, np.random.default_rng(ctx.seed + 5), poi_board=names["poi_board"],
                      calib_board=names["calib_board"], camera_holder=names["camera_holder"],
                      robot_body=names["robot_body"], camera_frame=ctx.device("camera").frame, needle=needle,
                      backgrounds=tuple(config["grasp_backgrounds"]) if needle else ())


def _truth(ctx: Any, camera: Any, tracker: Any, robot: Any) -> dict:
    """What the simulator knows (None entries on a real setup): for grading only."""
    if ctx.world is None:
        return {}
    tools = getattr(tracker, "tool_frames", {})
    frames = ctx.frames
    out: dict[str, Any] = {"true_table": getattr(robot, "true", None)}
    try:
        out["T_Mc_C"] = frames.lookup(tools[F.MC], camera.frame)
        out["T_N_P"] = frames.lookup(tracker.frame, robot.base_frame)
        out["T_P_C"] = lambda: frames.lookup(robot.base_frame, camera.frame)
    except Exception as err:  # a truth frame is missing: grade what can be graded
        ctx.log.warning("dvrk_calib: simulator truth incomplete (%s)", err)
    return out


def _err(T: np.ndarray, T_true: np.ndarray) -> dict:
    e = pose_error(T, T_true)
    return {"translation_mm": e.translation_mm, "rotation_deg": e.rotation_deg}


def _dh_table(nominal: Any, true: Any, identified: Any) -> dict:
    rows = []
    for j in range(nominal.n):
        for f in ("alpha", "a", "theta", "d"):
            unit = 1000.0 if f in ("a", "d") else 1.0
            row = {"joint": j + 1, "field": f, "unit": "mm" if unit > 1 else "rad",
                   "nominal": getattr(nominal.joints[j], f) * unit,
                   "identified": getattr(identified.joints[j], f) * unit}
            if true is not None:
                row["true"] = getattr(true.joints[j], f) * unit
            rows.append(row)
    return {"convention": "modified DH (dVRK)", "rows": rows}


def _fk_error(table: Any, true: Any, limits: np.ndarray, seed: int, n: int = 300) -> dict:
    """Tip position/orientation difference of two tables over seeded joint samples (insertion 6-22 cm)."""
    rng = np.random.default_rng(seed + 3)
    lim = np.asarray(limits, float)[:6]
    Q = rng.uniform(0.8 * lim[:, 0], 0.8 * lim[:, 1], size=(n, 6))
    Q[:, 2] = rng.uniform(0.06, 0.22, n)
    dp, dr = [], []
    for q in Q:
        e = pose_error(table.fk(q), true.fk(q))
        dp.append(e.translation_mm)
        dr.append(e.rotation_deg)
    return {"rms_mm": float(np.sqrt(np.mean(np.square(dp)))), "max_mm": float(np.max(dp)),
            "mean_deg": float(np.mean(dr))}
