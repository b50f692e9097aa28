"""``mode = "hand_eye"``: a camera on a robot (eye-in-hand) or a fixed camera and a robot-held board
(eye-to-hand); N robot poses with the board's pose in each, all of OpenCV's hand-eye methods, the mount saved
as a registry calibration file.

The pose set is planned automatically from where the robot starts (the board in view):

1. four probe poses: small rotations (about 1/3 of ``rotation_spread_deg``) about the hand's x, y and z axes
   around a point ahead of the camera, so the board stays in view whatever the mount is; a provisional
   solution from them (Park) gives the mount well enough to aim;
2. the rest: camera viewpoints on a cone around the start's line of sight to the board centre, tilted by
   ``rotation_spread_deg`` in directions spread by the golden angle, spun about the line of sight
   (+-20 deg) and 0.85-1.15 times as far, so relative rotations have well spread axes; each reached by IK
   through the provisional
   mount.  Unreachable poses and poses where the board is not seen are skipped (and counted).

The pose set's rotation spread is checked (``surgapp.vision.hand_eye.pose_spread``) and a degenerate set is
warned about.  In simulation the true mount comes from the registry (the simulator mounts the camera), and
every method's error against it is reported.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from surgapp.errors import ConfigError, MotionRefused
from surgapp.geometry import invert
from surgapp.plugin import Results
from surgapp.vision.boards import parse_board
from surgapp.vision.detection import detect_board
from surgapp.vision.errors import pose_error
from surgapp.vision.hand_eye import pose_spread, refine_reprojection, solve_hand_eye, spread_warning
from surgapp.vision.pnp import PnPError, solve_pnp
from surgapp_camera_calib.outputs import write_edge

SPIN_DEG = 20.0
DISTANCE_FACTORS = (1.0, 0.85, 1.15, 0.9, 1.1)  # of the start's distance to the board centre
GOLDEN_DEG = 137.508
MIN_BOARD_POINTS = 12
TOOL_STILL_MM, TOOL_STILL_DEG = 2.0, 1.5  # a Polaris-class tracker's sample-to-sample noise is ~0.4 mm / 0.4 deg


def run_hand_eye(ctx: Any, config: dict) -> Results:
    """See the module docstring."""
    spec = parse_board(config["board"], "params.board")
    setup = config["setup"]
    if config["tracker_tool"]:
        station, hands, boards, skipped, (parent, child), truth_parent = _tracked_stations(ctx, config, spec)
    else:
        station, hands, boards, skipped = _robot_stations(ctx, config, spec)
        parent, child = _edge(ctx.device("robot"), ctx.device("camera"), spec, setup)
        truth_parent = parent
    spread_info = pose_spread(hands)
    warnings = [w for w in [spread_warning(spread_info)] if w]
    for w in warnings:
        ctx.log.warning("camera_calib: %s", w)
    solutions = solve_hand_eye(hands, boards, setup=setup)
    start = solutions["shah"] if solutions["shah"].T is not None else solutions["li"]
    if start.T is not None:
        solutions["reprojection"] = refine_reprojection(hands, station.objects, station.images, station.K,
                                                        station.dist, start.T, start.T_other, setup=setup,
                                                        T_camera_board=boards,
                                                        refine_intrinsics=config["refine_intrinsics"])
    chosen = solutions[config["hand_eye_method"]]
    if chosen.T is None:
        raise ConfigError(f"params.hand_eye_method: {chosen.method} failed on these poses ({chosen.failure}); "
                          f"choose another method")
    truth = _sim_truth(ctx, truth_parent, child, setup)
    methods = {}
    for name, s in solutions.items():
        if s.T is None:
            methods[name] = {"failed": s.failure}
            continue
        row = {"T": s.T.tolist(), "residual_rotation_deg": s.residual_rotation_deg,
               "residual_translation_mm": 1e3 * s.residual_translation_m}
        if s.reprojection_rms_px is not None:
            row["reprojection_rms_px"] = s.reprojection_rms_px
        if "K" in s.meta:
            row["K"] = s.meta["K"]
        if truth is not None:
            e = pose_error(s.T, truth)
            row.update(error_rotation_deg=e.rotation_deg, error_translation_mm=e.translation_mm)
        methods[name] = row
    files = save_mount(ctx, parent, child, chosen, config, len(hands))
    data = {"setup": setup, "poses": len(hands), "skipped": skipped, "T": {f"T_{parent}_{child}": chosen.T.tolist()},
            "method": chosen.method, "methods": methods, "warnings": warnings,
            "pose_spread": {"max_rotation_deg": spread_info.max_rotation_deg, "axis_spread": spread_info.axis_spread},
            "files": [str(f) for f in files]}
    metrics = {"poses": len(hands), "residual_translation_mm": 1e3 * chosen.residual_translation_m}
    if truth is not None:
        data["truth"] = {f"T_{parent}_{child}": truth.tolist()}
    if station.board_errors:
        err = np.asarray(station.board_errors)
        data.setdefault("truth", {})["board_pose_error"] = {
            "rotation_deg_median": float(np.median(err[:, 0])), "translation_mm_median": float(np.median(err[:, 1])),
            "rotation_deg_max": float(err[:, 0].max()), "translation_mm_max": float(err[:, 1].max())}
        metrics.update(error_translation_mm=methods[chosen.method]["error_translation_mm"],
                       error_rotation_deg=methods[chosen.method]["error_rotation_deg"])
    return Results(data=data, metrics=metrics)


def _robot_stations(ctx: Any, config: dict, spec: Any) -> tuple:
    """The planned robot pose set (module docstring): (station, T_base_hand list, T_camera_board list, skipped)."""
    robot, camera = ctx.device("robot"), ctx.device("camera")
    station = _Station(ctx, robot, camera, spec, config["record_images"], _board_body(ctx, config["board_frame"]))
    first = station.measure(0)
    if first is None:
        raise ConfigError("hand-eye: the board is not in view at the robot's start pose; move the robot so the "
                          "camera sees the whole board, then run again")
    hands, boards = [first[0]], [first[1]]
    setup = config["setup"]
    spread = np.radians(config["rotation_spread_deg"])
    standoff = config["standoff_m"] or float(np.linalg.norm(first[1][:3, 3]))
    skipped = {"unreachable": 0, "board_not_seen": 0}
    for T in probe_poses(hands[0], standoff, spread / 3, setup):
        _visit(station, T, hands, boards, skipped)
    if len(hands) < 3:
        raise ConfigError(f"hand-eye: the board was seen at only {len(hands)} of the probe poses; start closer "
                          f"to the board's centre or lower params.rotation_spread_deg")
    X0 = solve_hand_eye(hands, boards, setup=setup, methods=["park"])["park"].T
    for T in planned_poses(hands[0], boards[0], X0, spec, config["poses"] - len(hands), spread, setup):
        if len(hands) >= config["poses"]:
            break
        _visit(station, T, hands, boards, skipped)
        ctx.check_cancelled()
    return station, hands, boards, skipped


def _tracked_stations(ctx: Any, config: dict, spec: Any) -> tuple:
    """A camera carrying a tracked tool, moved by hand: a station whenever the board is still in the image,
    the tool is tracked, and the tool's orientation differs by 5+ deg from every station's.  Returns (station,
    T_tracker_tool list, T_camera_board list, skipped, (tool, camera) edge, the tool's registry frame)."""
    if config["setup"] != "eye_in_hand":
        raise ConfigError("params.setup: with a tracker the camera carries the tracked tool (eye_in_hand)")
    tracker, camera = ctx.device("tracker"), ctx.device("camera")
    tool = config["tracker_tool"]
    station = _Station(ctx, None, camera, spec, config["record_images"], _board_body(ctx, config["board_frame"]))
    hands: list = []
    boards: list = []
    skipped = {"tool_not_tracked": 0, "board_not_seen": 0}
    previous, previous_tool = None, None
    for frame in ctx.frames_of("camera", config["max_frames"] or None):
        sample = tracker.read().tools.get(tool)
        if sample is None or not sample.visible:
            skipped["tool_not_tracked"] += 1
            previous = previous_tool = None
            continue
        obs = detect_board(frame.image, spec, station.calibration)
        # still in the image and in the tracker (the sample may come a moment after the frame)
        still = previous is not None and _still(previous, obs, config["still_px"]) and \
            _tool_still(previous_tool, sample.T_tracker_tool)
        previous, previous_tool = obs, sample.T_tracker_tool
        if not still or any(_angle_deg(sample.T_tracker_tool, H) < 5.0 for H in hands):
            continue
        m = station.measure_frame(frame, obs, sample.T_tracker_tool, len(hands))
        if m is None:
            skipped["board_not_seen"] += 1
            continue
        hands.append(m[0])
        boards.append(m[1])
        if len(hands) >= config["poses"]:
            break
    if len(hands) < 3:
        raise ConfigError(f"hand-eye: only {len(hands)} stations with the board still in view and the tool "
                          f"{tool!r} tracked; hold the camera still in more orientations")
    table = (ctx.session or {}).get("devices", {}).get("tracker", {}).get("tools", {})
    truth_parent = table.get(tool, tool) if isinstance(table, dict) else tool
    return station, hands, boards, skipped, (tool, camera.frame), truth_parent


def _still(a: Any, b: Any, still_px: float) -> bool:
    common, ia, ib = np.intersect1d(a.ids, b.ids, return_indices=True)
    if len(common) < max(4, len(b.ids) // 2):
        return False
    return float(np.max(np.linalg.norm(a.image_points[ia] - b.image_points[ib], axis=1))) < still_px


def _tool_still(A: np.ndarray | None, B: np.ndarray) -> bool:
    """Two tracker samples of a still tool: within TOOL_STILL_MM / TOOL_STILL_DEG (a few times the noise)."""
    return A is not None and float(np.linalg.norm(A[:3, 3] - B[:3, 3])) < TOOL_STILL_MM * 1e-3 and \
        _angle_deg(A, B) < TOOL_STILL_DEG


def _angle_deg(A: np.ndarray, B: np.ndarray) -> float:
    return float(np.degrees(Rotation.from_matrix(A[:3, :3].T @ B[:3, :3]).magnitude()))


def _visit(station: "_Station", T_base_hand: np.ndarray, hands: list, boards: list, skipped: dict) -> None:
    if not station.move(T_base_hand):
        skipped["unreachable"] += 1
        return
    m = station.measure(len(hands))
    if m is None:
        skipped["board_not_seen"] += 1
        return
    hands.append(m[0])
    boards.append(m[1])


def probe_poses(T_base_hand0: np.ndarray, standoff: float, angle: float, setup: str) -> list[np.ndarray]:
    """Rotations by ``angle`` about the hand's x, y and z axes around a point ``standoff`` ahead of it (eye-in-hand)
    or about the hand's own origin (eye-to-hand: the board rides on the hand)."""
    pivot = np.eye(4)
    if setup == "eye_in_hand":
        pivot[2, 3] = standoff
    out = []
    for axis in np.eye(3):
        R = np.eye(4)
        R[:3, :3] = Rotation.from_rotvec(axis * angle).as_matrix()
        out.append(T_base_hand0 @ pivot @ R @ invert(pivot))
    return out


def planned_poses(T_base_hand0: np.ndarray, T_camera_board0: np.ndarray, X: np.ndarray, spec: Any, n: int,
                  spread: float, setup: str) -> list[np.ndarray]:
    """``n`` hand poses: viewpoints on a cone of half-angle ``spread`` about the start's line of sight to the
    board centre, golden-angle azimuths, alternating spin; through the provisional mount ``X``.  A few extra
    candidates are appended for the ones IK refuses."""
    w, h = spec.extent
    centre = T_camera_board0 @ np.array([w / 2, h / 2, 0.0, 1.0])
    c = centre[:3]
    out = []
    for k in range(n + 6):
        tilt = spread * (0.55 + 0.45 * ((k % 3) / 2))  # three rings: 55 %, 78 %, 100 % of the spread
        az = np.radians(GOLDEN_DEG * k)
        spin = np.radians(SPIN_DEG) * (1 if k % 2 else -1)
        axis = np.array([np.cos(az), np.sin(az), 0.0])
        R = Rotation.from_rotvec(axis * tilt).as_matrix() @ Rotation.from_rotvec([0, 0, spin]).as_matrix()
        M = np.eye(4)  # camera_k in camera_0 coordinates: rotated about the board centre ...
        M[:3, :3] = R
        M[:3, 3] = c - R @ c
        step = np.eye(4)  # ... then nearer or farther along its line of sight (the distance varies too)
        step[2, 3] = (1.0 - DISTANCE_FACTORS[k % len(DISTANCE_FACTORS)]) * float(np.linalg.norm(c))
        M = M @ step
        if setup == "eye_in_hand":
            out.append(T_base_hand0 @ X @ M @ invert(X))
        else:  # the board moves instead, as if the fixed camera had moved by M
            out.append(_eye_to_hand_pose(T_base_hand0, X, M))
    return out


def _eye_to_hand_pose(T_base_hand0: np.ndarray, T_base_camera: np.ndarray, M: np.ndarray) -> np.ndarray:
    """The hand pose that moves the board as if the camera had moved by ``M`` (camera_0 frame)."""
    return T_base_camera @ invert(M) @ invert(T_base_camera) @ T_base_hand0


def _edge(robot: Any, camera: Any, spec: Any, setup: str) -> tuple[str, str]:
    if setup == "eye_in_hand":
        return robot.tool_link, camera.frame
    return robot.base_frame, camera.frame


def _board_body(ctx: Any, name: str) -> str | None:
    """The sim body carrying the board (``params.board_frame`` or the first ChArUco/chessboard target)."""
    if ctx.world is None:
        return None
    if name:
        ctx.world.body(name)
        return name
    for body in ctx.world.bodies():
        texture = ctx.world.body(body).texture
        if texture is not None and texture.kind in ("charuco", "chessboard"):
            return body
    return None


def _sim_truth(ctx: Any, parent: str, child: str, setup: str) -> np.ndarray | None:
    """The simulator's true mount: the simulated camera's true pose (the registry's camera edge may be a
    calibration the session loaded) in the parent frame the simulator publishes."""
    if ctx.world is None:
        return None
    from surgapp.sim.camera import SimCamera
    camera = ctx.devices.get("camera")
    try:
        if isinstance(camera, SimCamera):
            return invert(ctx.frames.lookup("world", parent)) @ camera.pose()
        return ctx.frames.lookup(parent, child)
    except Exception:  # noqa: BLE001 - no such path in this registry: no truth to report
        return None


def save_mount(ctx: Any, parent: str, child: str, solution: Any, config: dict, poses: int) -> list:
    """The mount as a registry calibration file: artifacts/hand_eye.json and ``params.frames_file``."""
    meta = {"method": f"cv2 {solution.method}", "poses": poses, "setup": config["setup"],
            "residual_rotation_deg": solution.residual_rotation_deg,
            "residual_translation_mm": 1e3 * solution.residual_translation_m}
    return write_edge(ctx, parent, child, solution.T, source="camera_calib hand-eye", meta=meta, config=config,
                      note=f"hand-eye calibration ({config['setup']}, {poses} poses, {solution.method})",
                      name="hand_eye.json")


class _Station:
    """Moves the robot, grabs a frame, measures the board and records the view."""

    def __init__(self, ctx: Any, robot: Any, camera: Any, spec: Any, record_images: bool,
                 board_body: str | None) -> None:
        self.ctx, self.robot, self.camera, self.spec = ctx, robot, camera, spec
        self.record_images = record_images
        self.board_body = board_body
        self.board_errors: list[tuple[float, float]] = []  # simulation: each board pose's (deg, mm) error
        self.objects: list[np.ndarray] = []  # each kept view's board corners and their image points
        self.images: list[np.ndarray] = []
        self.K, self.dist = None, None

    def move(self, T_base_hand: np.ndarray) -> bool:
        try:
            self.robot.move_to_pose(T_base_hand, link=self.robot.tool_link)
            return True
        except MotionRefused as exc:
            self.ctx.log.info("camera_calib: pose skipped: %s", exc)
            return False

    @property
    def calibration(self) -> Any:
        return self.camera.calibration

    def measure(self, n: int) -> tuple[np.ndarray, np.ndarray] | None:
        """(T_base_hand, T_camera_board) at the robot's current pose, or None when the board is not seen well."""
        frame = self.camera.grab()
        T_base_hand = self.robot.fk()[self.robot.tool_link]
        return self.measure_frame(frame, detect_board(frame.image, self.spec, self.calibration), T_base_hand, n)

    def measure_frame(self, frame: Any, obs: Any, T_base_hand: np.ndarray, n: int) -> tuple | None:
        """(T_base_hand, T_camera_board) from a frame's board detection, or None when too little of it is seen."""
        calib = self.calibration
        if len(obs) < MIN_BOARD_POINTS:
            return None
        try:
            pnp = solve_pnp(obs.object_points, obs.image_points, frame.K, frame.dist, method="sqpnp",
                            fisheye=getattr(calib, "fisheye", False))
        except PnPError:
            return None
        if self.K is not None and not (np.array_equal(self.K, frame.K) and np.array_equal(self.dist, frame.dist)):
            raise ConfigError("hand-eye: the camera's intrinsics changed during the run; use one calibration")
        self.K, self.dist = frame.K, frame.dist
        self.objects.append(obs.object_points)
        self.images.append(obs.image_points)
        rec = self.ctx.recorder
        rec.set_frame(n)
        rec.set_time(frame.stamp)
        if self.record_images:
            rec.log_image(f"calib/hand_eye/{frame.frame}", frame.image, K=frame.K)
        rec.log_points2d(f"calib/hand_eye/{frame.frame}/corners", obs.image_points, colors=[(0, 200, 0)])
        rec.log_scalar("calib/stats/hand_eye_pnp_rms_px", pnp.rms_px)
        if self.board_body is not None:
            true = self.ctx.frames.lookup(frame.frame, self.board_body) @ self.spec.T_centred_board()
            e = pose_error(pnp.T, true)
            self.board_errors.append((e.rotation_deg, e.translation_mm))
        self.ctx.progress.advance()
        return T_base_hand, pnp.T
