"""Workspace-sampling data collection (paper 001, IV-B/C): render, estimate and score every frame.

A unit of work (:class:`BatchSpec`) is a dataset, the camera model, the error sources, the pipeline
configurations and a batch of camera views (the poses the robot's FK gives at the IK solution of each
sampling position, or "unreachable" with the robot's reason).  :func:`sample_batch` runs anywhere
(this process, a spawned process, a Dask worker): it builds its own pybullet world from the
session's ``[sim]`` table (cached per process), renders ``frames`` images per view with the
dataset's conditions, runs every configuration on the *same* images (the paper processed one
recorded data set through four configurations), and returns FrameRecords.  Everything random is
drawn from the unit's seed, so results do not depend on which executor ran the unit.

Error sources, each switchable (:class:`ErrorSources`) and reported:
  calibration     the pipeline uses K/dist from a simulated chessboard calibration (corner noise
                  0.25 px) rather than the renderer's truth;
  lens_distortion the camera really distorts (radial + tangential), so what the calibration
                  misses remains as residual distortion;
  ground_truth    "grid": T_cam_target measured through the ArUco grid under the target with the
                  calibrated K: the board registered to the world once per dataset from many views
                  (ground_truth.register_board, :func:`register_unit`), seen from each camera pose the
                  robot reports; "truth": the simulator's pose; both errors are kept in the details, and
                  the grid-vs-truth gap is reported (with what a single view's grid would have given);
  target_sag_mm   the printed target bends (cylindrical sag), while the model assumes it flat;
  motion_blur     the dataset's motion blur (robot settling) is applied.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import multiprocessing
import os
import shutil
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Sequence

import cv2
import numpy as np

from surgapp.errors import ConfigError
from surgapp.geometry import compose, invert, make_T, mean_T
from surgapp.session.workers import make_temp_dir

from .accuracy import is_accurate, pose_errors
from .correspondences import CorrespondenceTruth, correspondence_truth
from .datasets import Dataset
from . import live_preview
from .effects import Layout, camera_effects, make_layout, scene_effects
from .ground_truth import GridGroundTruth, GroundTruthError, Sighting, register_board
from .pipeline import PoseConfig, PosePipeline
from .records import NAN, FrameRecord
from .target_model import TargetModel, TargetModelError, build_target_model

Mat = tuple[tuple[float, ...], ...]


def as_tuple(T: np.ndarray) -> Mat:
    return tuple(tuple(float(v) for v in row) for row in np.asarray(T, float))


# ---------------------------------------------------------------------------------------------- specs

@dataclass(frozen=True)
class ErrorSources:
    """The real setup's error sources, each switchable (see the module docstring)."""

    calibration: str = "simulated"   # "simulated" | "exact"
    lens_distortion: bool = True
    ground_truth: str = "grid"       # "grid" | "truth"
    target_sag_mm: float = 1.0
    motion_blur: bool = True

    def __post_init__(self) -> None:
        if self.calibration not in ("simulated", "exact"):
            raise ConfigError(f"params.calibration: {self.calibration!r} is not 'simulated' or 'exact'")
        if self.ground_truth not in ("grid", "truth"):
            raise ConfigError(f"params.ground_truth: {self.ground_truth!r} is not 'grid' or 'truth'")
        if not 0 <= self.target_sag_mm <= 20:
            raise ConfigError(f"params.target_sag_mm: {self.target_sag_mm} outside 0-20 mm")


@dataclass(frozen=True)
class CameraModel:
    """The true camera (what the renderer and lens do) and the calibration the pipeline uses."""

    size: tuple[int, int]
    K_true: Mat
    dist_true: tuple[float, ...]
    K_est: Mat
    dist_est: tuple[float, ...]
    calibration_rms_px: float = 0.0

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        return (np.array(self.K_true), np.array(self.dist_true), np.array(self.K_est), np.array(self.dist_est))

    def to_json(self) -> dict:
        K, d, Ke, de = self.arrays()
        return {"size": list(self.size), "K_true": K.tolist(), "dist_true": d.tolist(), "K_est": Ke.tolist(),
                "dist_est": de.tolist(), "calibration_rms_px": self.calibration_rms_px,
                "focal_error_pct": float(100 * (Ke[0, 0] / K[0, 0] - 1)),
                "principal_point_error_px": float(np.hypot(Ke[0, 2] - K[0, 2], Ke[1, 2] - K[1, 2]))}


def camera_model(size: tuple[int, int], K_true: np.ndarray, dist_true: np.ndarray, errors: ErrorSources,
                 seed: int, calibrated: tuple[np.ndarray, np.ndarray, float] | None = None) -> CameraModel:
    """The run's camera: true K and (switchable) lens distortion; the pipeline's K/dist from a simulated
    ChArUco calibration (``calibrated``: the camera device's own, when it matches) or the exact truth."""
    from surgapp.sim.calibration import simulate_calibration

    dist = np.asarray(dist_true, float) if errors.lens_distortion else np.zeros(5)
    if errors.calibration == "exact":
        K_est, dist_est, rms = np.asarray(K_true, float), dist, 0.0
    elif calibrated is not None and errors.lens_distortion:
        K_est, dist_est, rms = calibrated
    else:
        cal = simulate_calibration(np.asarray(K_true, float), dist, tuple(size), seed=seed)
        K_est, dist_est, rms = cal.K, cal.dist, cal.rms_px
    return CameraModel(tuple(int(v) for v in size), as_tuple(K_true), tuple(map(float, dist)), as_tuple(K_est),
                       tuple(float(v) for v in np.ravel(dist_est)), float(rms))


@dataclass(frozen=True)
class GroundTruthBoard:
    """The ArUco grid board the target lies on (ground truth)."""

    dictionary: str = "DICT_4X4_100"  # 64 markers
    markers_x: int = 8
    markers_y: int = 8
    marker_len_m: float = 0.028
    sep_m: float = 0.008
    lift_m: float = 0.0005  # the target print's thickness above the board


@dataclass(frozen=True)
class SceneSpec:
    """What a worker needs to build its world: the session's [sim] table, the target body, a dataset."""

    sim: str                  # the [sim] table as JSON (hashable, picklable)
    target_body: str
    T_world_target: Mat       # sim target frame (image centre, z out of the face)
    dataset: Dataset
    board: GroundTruthBoard = GroundTruthBoard()
    layout_seed: int = 0
    target_sag_mm: float = 0.0

    @property
    def cache_key(self) -> str:
        return hashlib.sha256(json.dumps([self.sim, self.target_body, self.T_world_target, asdict(self.dataset),
                                          asdict(self.board), self.layout_seed, self.target_sag_mm],
                                         sort_keys=True).encode()).hexdigest()


@dataclass(frozen=True)
class View:
    """One sampling position: its grid indices and the camera pose the robot reached (None: unreachable)."""

    layer: int
    row: int
    col: int
    T_world_cam: Mat | None
    reason: str = ""

    @property
    def key(self) -> str:
        return f"L{self.layer}-r{self.row}-c{self.col}"


@dataclass(frozen=True)
class BatchSpec:
    """A unit of work: render and evaluate ``views`` of one scene with every configuration."""

    scene: SceneSpec
    camera: CameraModel
    errors: ErrorSources
    configurations: tuple[str, ...]
    views: tuple[View, ...]
    frames: int
    keep_images: int = 0        # frames per view returned as JPEG for the recording
    ransac_reproj_px: float = 6.0
    score_correspondences: bool = False  # details carry each pose's CorrespondenceTruth (Table III's diagnosis)
    T_world_board: Mat | None = None     # the grid's registered pose (ground truth); None: each view's own grid


@dataclass(frozen=True)
class FrameDetail:
    """What the records do not hold: truth errors, counts, why a frame failed, the poses (for the recording)."""

    layer: int
    row: int
    col: int
    frame: int
    configuration: str
    err_rot_deg_truth: float
    err_trans_mm_truth: float
    n_keypoints: int
    n_matches: int
    reason: str
    T_cam_target_est: Mat | None
    seconds: float
    truth: CorrespondenceTruth | None = None   # were the matches and inliers true? (correspondences.py)


@dataclass(frozen=True)
class ViewInfo:
    """Per position: ground-truth source and its error against the simulator, the kept images."""

    layer: int
    row: int
    col: int
    reachable: bool
    reason: str
    gt_source: str                 # "grid" | "truth" | "truth (grid not seen)" | ""
    grid_frames: int               # frames in which the grid was detected
    gt_err_rot_deg: float          # grid ground truth vs simulator truth
    gt_err_trans_mm: float
    T_cam_target_true: Mat | None
    T_world_cam: Mat | None
    images: tuple[bytes, ...] = ()  # JPEG of the first ``keep_images`` frames
    keypoints: tuple = ()           # per kept frame and configuration: (config, keypoints, inliers, outline)
    view_grid_err_rot_deg: float = NAN    # what this view's own grid (mean over its frames) would have given
    view_grid_err_trans_mm: float = NAN


@dataclass(frozen=True)
class BatchResult:
    records: tuple[FrameRecord, ...]
    details: tuple[FrameDetail, ...]
    views: tuple[ViewInfo, ...]
    render_s: float = 0.0
    pipeline_s: float = 0.0
    renderer: str = ""        # the world's renderer ("egl" | "tiny"): every unit of a run should share one


# ---------------------------------------------------------------------------------------------- worker state

_WORLDS: dict[str, "SceneWorld"] = {}
_MODELS: dict[tuple, TargetModel] = {}


def target_image(ds: Dataset) -> np.ndarray:
    """The dataset's target photo as RGB uint8 (enhanced as configured); clear errors for bad files."""
    from surgapp.sim.textures import make_texture
    try:
        tex = make_texture(ds.target)
    except ConfigError as exc:
        raise TargetModelError(f"dataset {ds.name}: {exc}") from None
    rgb = tex.image
    if ds.enhance == "clahe":
        lab = cv2.cvtColor(rgb, cv2.COLOR_RGB2LAB)
        lab[:, :, 0] = cv2.createCLAHE(3.0, (8, 8)).apply(lab[:, :, 0])
        rgb = cv2.cvtColor(lab, cv2.COLOR_LAB2RGB)
    return np.ascontiguousarray(rgb)


def target_model_for(ds: Dataset, detector: str) -> TargetModel:
    """The feature model of the dataset's target for ``detector`` (built once per process)."""
    key = (ds.target, ds.enhance, ds.width_m, detector)
    if key not in _MODELS:
        rgb = target_image(ds)
        try:
            _MODELS[key] = build_target_model(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), ds.width_m, detector)
        except TargetModelError as exc:
            raise TargetModelError(f"dataset {ds.name} ({ds.target}): {exc}") from None
    return _MODELS[key]


def T_simtarget_model(width_m: float, height_m: float) -> np.ndarray:
    """Sim target frame (centre, y up, z out) <- model frame (top-left corner, y down, z into the print)."""
    return make_T(np.diag([1.0, -1.0, -1.0]), [-width_m / 2, height_m / 2, 0.0])


class SceneWorld:
    """A worker's pybullet world: the session's [sim] bodies, the grid board and the dataset's target."""

    def __init__(self, scene: SceneSpec) -> None:
        from surgapp.sim.world import SimWorld
        table = json.loads(scene.sim)
        table["bodies"] = [b for b in table.get("bodies", []) if b.get("name") != scene.target_body]
        self.world = SimWorld.from_config(table, seed=scene.layout_seed)
        ds = scene.dataset
        rgb = target_image(ds)
        self.width_m = ds.width_m
        self.height_m = ds.width_m * rgb.shape[0] / rgb.shape[1]
        T_world_target = np.array(scene.T_world_target)
        self.T_world_target = T_world_target
        self.T_world_model = compose(T_world_target, T_simtarget_model(self.width_m, self.height_m))
        g = scene.board
        self.grid = GridGroundTruth(g.dictionary, g.markers_x, g.markers_y, g.marker_len_m, g.sep_m)
        bw, bh = self.grid.size_m
        if bw < self.width_m + 2 * g.marker_len_m or bh < self.height_m + 2 * g.marker_len_m:
            raise ConfigError(f"the ArUco grid ({bw:.3f} x {bh:.3f} m) must stick out at least one marker "
                              f"around the {self.width_m:.3f} x {self.height_m:.3f} m target; enlarge it")
        margin = g.marker_len_m / 2
        board_img = self.grid.generate_image(px_per_m=4000.0, margin_m=margin)
        # board frame (first marker's corner, y down, z in) -> the board plane's sim frame (centre, y up, z out)
        T_world_boardplane = compose(T_world_target, make_T(np.eye(3), [0, 0, -g.lift_m]))
        self.world.add_textured_plane(board_img, (bw + 2 * margin, bh + 2 * margin), T_world_boardplane,
                                      "aruco_grid", collision=False)
        self.T_world_board = compose(T_world_boardplane, T_simtarget_model(bw, bh))
        self._tmp = make_temp_dir("glenoid")
        if scene.target_sag_mm > 0:
            obj = _curved_target_obj(self._tmp / "target.obj", self.width_m, self.height_m, scene.target_sag_mm / 1000)
            self.world.add_mesh("glenoid_target", str(obj), T_world_target, texture=rgb, collision=False)
        else:
            self.world.add_textured_plane(rgb, (self.width_m, self.height_m), T_world_target, "glenoid_target",
                                          collision=False)
        self.layout: Layout = make_layout(ds, self.height_m, np.random.default_rng(scene.layout_seed))
        self._remaps: dict = {}

    def remap(self, camera: CameraModel):
        from surgapp.sim.degrade import DistortionRemap
        key = (camera.K_true, camera.dist_true, camera.size)
        if key not in self._remaps:
            K, d, _, _ = camera.arrays()
            self._remaps[key] = DistortionRemap.build(K, d, camera.size) if np.any(d != 0) else None
        return self._remaps[key]

    def close(self) -> None:
        """Release the pybullet world (and with it the process's EGL renderer) and the temporary files."""
        self.world.close()
        shutil.rmtree(self._tmp, ignore_errors=True)


def _curved_target_obj(path: Path, w: float, h: float, sag: float, n: int = 16) -> Path:
    """An OBJ of the target bent about its vertical axis: z = sag (1 - (2x / w)^2), edges on z = 0.

    Written by hand because pybullet's EGL renderer only draws OBJ files (no procedural meshes)."""
    lines = []
    for j in range(n + 1):
        for i in range(n + 1):
            x, y = -w / 2 + w * i / n, -h / 2 + h * j / n
            lines.append(f"v {x:.9f} {y:.9f} {sag * (1 - (2 * x / w) ** 2):.9f}")
    for j in range(n + 1):
        for i in range(n + 1):
            lines.append(f"vt {i / n:.6f} {j / n:.6f}")
    lines.append("vn 0 0 1")
    for j in range(n):
        for i in range(n):
            a, b, c, d = (j * (n + 1) + i + 1, j * (n + 1) + i + 2, (j + 1) * (n + 1) + i + 2, (j + 1) * (n + 1) + i + 1)
            lines.append(f"f {a}/{a}/1 {b}/{b}/1 {c}/{c}/1")
            lines.append(f"f {a}/{a}/1 {c}/{c}/1 {d}/{d}/1")
    path.write_text("\n".join(lines) + "\n")
    return path


def scene_world(scene: SceneSpec) -> SceneWorld:
    """The process's world for ``scene``, built on first use and cached (see :func:`keep_worlds`).

    One world at a time: the process's single EGL client stays with the first open world, so a second
    one would render with TinyRenderer -- a sweep worker moving on to the next dataset closes the last
    dataset's world first, and every dataset renders the same way whichever worker ran it."""
    key = scene.cache_key
    if key not in _WORLDS:
        close_worlds()
        _WORLDS[key] = SceneWorld(scene)
    return _WORLDS[key]


def close_worlds() -> None:
    """Close every cached world of this process (they are rebuilt on demand)."""
    while _WORLDS:
        _WORLDS.popitem()[1].close()


_KEEP_DEPTH = 0


@contextlib.contextmanager
def keep_worlds():
    """Keep cached worlds open across units run in this process until the block ends, then close them.

    pybullet's EGL renderer serves one open world per process (surgapp/sim/world.py), so in the main
    process a unit closes its world when it ends unless it runs inside this block: a caller running
    many units here (a navigation trial) wraps them in it to build the world once.  Sweep worker
    processes keep their world until a unit needs another (see :func:`scene_world`)."""
    global _KEEP_DEPTH
    _KEEP_DEPTH += 1
    try:
        yield
    finally:
        _KEEP_DEPTH -= 1
        if _KEEP_DEPTH == 0 and not _in_worker_process():
            close_worlds()


def _in_worker_process() -> bool:
    return multiprocessing.parent_process() is not None


def _configure_worker() -> None:
    """One core per sweep worker: OpenCV, BLAS (the matcher) and Mesa's llvmpipe (the EGL renderer)
    single-threaded, so two workers on two cores do not oversubscribe them (the sweep's parallelism
    is across units)."""
    if _in_worker_process() and cv2.getNumThreads() != 1:
        from threadpoolctl import threadpool_limits
        cv2.setNumThreads(1)
        threadpool_limits(1)
        os.environ.setdefault("LP_NUM_THREADS", "1")


# ---------------------------------------------------------------------------------------------- the unit

def render_frame(sw: SceneWorld, spec: BatchSpec, T_world_cam: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One camera frame: ideal render, the dataset's scene effects, lens distortion, camera effects."""
    ds = spec.scene.dataset
    K, _, _, _ = spec.camera.arrays()
    remap = sw.remap(spec.camera)
    K_r, size_r = (remap.K_render, remap.render_size) if remap is not None else (K, spec.camera.size)
    ideal = sw.world.render(T_world_cam, K_r, size_r)
    T_cam_A = compose(invert(T_world_cam), sw.T_world_target)  # effects live on the target face (z = 0, z out)
    img = scene_effects(ideal, ds, sw.layout, K_r, T_cam_A, rng)
    if remap is not None:
        img = remap.apply(img)
    cam_ds = ds if spec.errors.motion_blur else replace(ds, motion_blur_px=(0.0, 0.0))
    return camera_effects(img, cam_ds, rng)


def _estimate_all(pipelines: dict[str, PosePipeline], img: np.ndarray, K: np.ndarray, dist: np.ndarray) -> dict:
    """Every configuration's estimate of ``img``; detection + matching run once per detector
    (configurations differing only in PnP share them; the results equal separate ``estimate`` calls)."""
    shared: dict[tuple, Any] = {}
    out = {}
    for name, pl in pipelines.items():
        key = pl.feature_key
        if key not in shared:
            shared[key] = pl.features(img)
        out[name] = pl.estimate_from(shared[key], K, dist)
    return out


def sample_batch(spec: BatchSpec, seed: np.random.SeedSequence) -> BatchResult:
    """Render and evaluate every view of the unit (the sweep's unit function; see the module docstring)."""
    _configure_worker()
    with keep_worlds():
        return _sample_batch(spec, seed)


def _sample_batch(spec: BatchSpec, seed: np.random.SeedSequence) -> BatchResult:
    import time

    sw = scene_world(spec.scene)
    K_true, dist_true, K_est, dist_est = spec.camera.arrays()
    pipelines = {}
    for name in spec.configurations:
        cfg = PoseConfig.from_name(name, ransac_reproj_px=spec.ransac_reproj_px)
        pipelines[name] = PosePipeline(target_model_for(spec.scene.dataset, cfg.detector), cfg)
    rngs = [np.random.default_rng(s) for s in seed.spawn(len(spec.views))]
    records: list[FrameRecord] = []
    details: list[FrameDetail] = []
    infos: list[ViewInfo] = []
    t_render = t_pipe = 0.0
    ds = spec.scene.dataset.name
    for view, rng in zip(spec.views, rngs):
        if view.T_world_cam is None:
            for name in spec.configurations:
                records.extend(FrameRecord(ds, name, view.layer, view.row, view.col, f, False, False, NAN, NAN, NAN,
                                           NAN, NAN, False) for f in range(spec.frames))
            infos.append(ViewInfo(view.layer, view.row, view.col, False, view.reason or "unreachable", "", 0,
                                  NAN, NAN, None, None))
            continue
        T_world_cam = np.array(view.T_world_cam)
        T_true = compose(invert(T_world_cam), sw.T_world_model)
        estimates: list[dict] = []
        grid_poses = []
        images = []
        for f in range(spec.frames):
            t0 = time.perf_counter()
            img = render_frame(sw, spec, T_world_cam, rng)
            t1 = time.perf_counter()
            t_render += t1 - t0
            if f < spec.keep_images:
                images.append(cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 85])[1].tobytes())
            if spec.errors.ground_truth == "grid" or f < 3:
                try:
                    grid_poses.append(sw.grid.estimate(img, K_est, dist_est).T_cam_board)
                except GroundTruthError:
                    pass
            t2 = time.perf_counter()
            estimates.append(_estimate_all(pipelines, img, K_est, dist_est))
            t_pipe += time.perf_counter() - t2
            live_preview.offer(img, K_est, dist_est, estimates[-1], f"{ds} {view.layer}-{view.row}-{view.col} #{f}",
                               T_world_cam)
        T_board_model = compose(invert(sw.T_world_board), sw.T_world_model)  # the print's place on the board
        view_err = pose_errors(compose(mean_T(grid_poses), T_board_model), T_true) if grid_poses else (NAN, NAN)
        T_cam_model_grid = None
        gt_err = (NAN, NAN)
        if spec.T_world_board is not None:
            T_cam_model_grid = compose(invert(T_world_cam), np.array(spec.T_world_board), T_board_model)
            gt_err = pose_errors(T_cam_model_grid, T_true)
        elif grid_poses:
            T_cam_model_grid = compose(mean_T(grid_poses), T_board_model)
            gt_err = view_err
        if spec.errors.ground_truth == "grid" and T_cam_model_grid is not None:
            T_gt, source = T_cam_model_grid, "grid"
        else:
            T_gt = T_true
            source = "truth" if spec.errors.ground_truth == "truth" else "truth (grid not seen)"
        kept = []
        for f, per_conf in enumerate(estimates):
            for name, est in per_conf.items():
                if est.ok:
                    er, et = pose_errors(est.T_cam_target, T_gt)
                    er_t, et_t = pose_errors(est.T_cam_target, T_true)
                    f1, f2, f3 = (float(v) for v in est.factors)
                else:
                    er = et = er_t = et_t = f1 = f2 = f3 = NAN
                records.append(FrameRecord(ds, name, view.layer, view.row, view.col, f, True, bool(est.ok),
                                           f1, f2, f3, er, et, bool(est.ok and is_accurate(et, er))))
                details.append(FrameDetail(view.layer, view.row, view.col, f, name, er_t, et_t, est.n_keypoints,
                                           est.n_matches, est.reason, as_tuple(est.T_cam_target) if est.ok else None,
                                           float(sum(est.timings.values())),
                                           correspondence_truth(est, T_true, K_true, dist_true, K_est, dist_est)
                                           if spec.score_correspondences else None))
                if f < spec.keep_images:
                    kept.append((f, name, est.keypoints_px.astype(np.float32),
                                 est.inlier_image_pts.astype(np.float32) if est.ok else np.zeros((0, 2), np.float32)))
        infos.append(ViewInfo(view.layer, view.row, view.col, True, "", source, len(grid_poses), gt_err[0], gt_err[1],
                              as_tuple(T_true), view.T_world_cam, tuple(images), tuple(kept), *view_err))
    return BatchResult(tuple(records), tuple(details), tuple(infos), t_render, t_pipe, sw.world.renderer)


@dataclass(frozen=True)
class RegistrationResult:
    """A dataset's board registration (:func:`register_unit`) and its error against the simulator's board."""

    T_world_board: Mat
    n_views: int
    n_frames: int
    n_points: int
    rms_px: float
    err_rot_deg: float
    err_trans_mm: float

    def to_json(self) -> dict:
        return {k: v for k, v in asdict(self).items() if k != "T_world_board"}


def register_unit(spec: BatchSpec, seed: np.random.SeedSequence) -> RegistrationResult:
    """Register the grid board to the world from ``spec.views`` x ``spec.frames`` frames rendered under the
    dataset's conditions, with the pipeline's calibration (the sweep's unit function for registrations)."""
    _configure_worker()
    with keep_worlds():
        sw = scene_world(spec.scene)
        _, _, K_est, dist_est = spec.camera.arrays()
        sightings = []
        rngs = [np.random.default_rng(s) for s in seed.spawn(len(spec.views))]
        for view, rng in zip(spec.views, rngs):
            if view.T_world_cam is None:
                continue
            T_world_cam = np.array(view.T_world_cam)
            for _ in range(spec.frames):
                try:
                    obj, img, _ = sw.grid.sighting(render_frame(sw, spec, T_world_cam, rng))
                except GroundTruthError:
                    continue
                sightings.append(Sighting(T_world_cam, obj, img))
        reg = register_board(sightings, K_est, dist_est, n_views=sum(v.T_world_cam is not None for v in spec.views))
        err = pose_errors(reg.T_world_board, sw.T_world_board)
        return RegistrationResult(as_tuple(reg.T_world_board), reg.n_views, reg.n_frames, reg.n_points, reg.rms_px,
                                  *err)
