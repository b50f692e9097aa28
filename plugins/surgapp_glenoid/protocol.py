"""The paper's protocol end to end: workspace sampling, SVM training, tables, navigation trials.

``plugin.GlenoidPlugin.run`` resolves the configuration into a :class:`Protocol` and calls
:meth:`Protocol.run`.  The heavy part (rendering and estimating every frame) goes through the core
sweep runner in units of one dataset x a batch of positions; navigation drives the robot in this
process, evaluating each stop with the same unit function.
"""

from __future__ import annotations

import contextlib
import json
import math
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from surgapp.errors import ConfigError, MotionRefused
from surgapp.geometry import compose, invert, make_T
from surgapp.session.sweep import SweepConfig, SweepRunner, Unit, unit_seed
from surgapp.session.workers import process_pool

from . import metrics
from .consensus import consensus_ratio
from .correspondences import CorrespondenceTruth
from .datasets import Dataset
from .experiment import (BatchResult, BatchSpec, CameraModel, ErrorSources, FrameDetail, GroundTruthBoard,
                         RegistrationResult, SceneSpec, View, as_tuple, register_unit, sample_batch, target_model_for,
                         keep_worlds)
from .navigation import Evaluation, FAILURE_FLAGGED, Trial, navigate
from .quality import FACTOR_SCALINGS, QualityPredictor, stratified_training_split
from .records import FrameRecord, to_arrays
from .workspace import SamplingGrid, Position, T_A_cam, approach_frame, plan_reach, positions


#: What a navigation trial runs under: "dataset" = every condition of its dataset; "lighting" = the dataset's
#: target photo and lamp only (Dataset.lighting_only), as the paper's trials changed target and lighting.
NAV_CONDITIONS = ("dataset", "lighting")


#: ``params.train_dataset`` value that trains on every dataset of the training configuration: the reading of
#: "20% of the labelled data of one experimental configuration" (IV-C) where, as everywhere in the paper,
#: "configuration" is the pipeline configuration (its Table I column), whose data spans all datasets.
TRAIN_ALL = "all"

#: ``params.svm_factors``: the factor scaling of the SVM that filters the tables and drives navigation
#: (quality.FACTOR_SCALINGS; the module docstring there says why).  "raw" is the paper's (III-D: only f3 is
#: clipped); "standardized" z-scores every factor on the training rows (clipped into their range) first: with
#: raw factors scikit-learn's RBF width (gamma = "scale", from the pooled variance of all entries) is set by f1's
#: spread (tens to hundreds of inliers) and f2 (mm) and f3 (px) hardly move the kernel, so the SVM is close to a
#: cut on the inlier count, which changes several-fold from frame to frame at one position (lamp, gain, noise);
#: "relative" is standardized with f1 as the share of the target model's features that are inliers, so that a
#: model trained on one target carries to a target with less (or more) texture.
SVM_FACTORS = FACTOR_SCALINGS

#: Layer index of a re-sampled path's first stop: stop s of a trial's path is recorded as layer PATH_LAYER + s,
#: apart from the workspace grid's layers (0, 1, ...).
PATH_LAYER = 200

#: The trained quality model shipped with the plugin (scripts/glenoid_ship_model.py makes it from a seeded run):
#: it predicts when a run has too few poses of either class to train its own (fewer than MIN_TRAIN_PER_CLASS of
#: each in the training split).
SHIPPED_MODEL = Path(__file__).with_name("svm_model.json")
MIN_TRAIN_PER_CLASS = 3

#: Frames per registration view.  The views are the nearest layer's corner, edge-middle and centre positions
#: (9), so the board is seen from every side the wound's edge leaves open, from as close as the workspace
#: goes, each twice: with the camera as the sampling holds it and rolled half a turn about its optical axis
#: (:data:`REGISTRATION_ROLLS_DEG`).  The calibration's principal-point error tilts every view's line of
#: sight the same way in the camera's frame, so views that all hold the camera the same way shift the fitted
#: board by its distance times that angle (measured: 0.97 mm in glenoid-sim's scene, 1.15 mm in a 0.4 m
#: test layer; 0.1 mm with the exact calibration); the rolled views tilt it the opposite way in the world
#: and the fit cancels it.
REGISTRATION_FRAMES = 1
#: Camera rolls (deg, about its optical axis) of each registration position; see :data:`REGISTRATION_FRAMES`.
REGISTRATION_ROLLS_DEG = (0.0, 180.0)


@dataclass(frozen=True)
class NavSpec:
    """Navigation trials: datasets, directions (theta, phi deg), stops, threshold, frames."""

    datasets: tuple[str, ...]
    configuration: str
    directions: tuple[tuple[float, float], ...]
    distances: tuple[float, ...]
    threshold: float
    frames: int
    resample_frames: int
    glare_direction: tuple[int, ...] = ()   # per trial: direction whose mirror the lamp stands at (-1: dataset's)
    conditions: tuple[str, ...] = ()        # per trial: NAV_CONDITIONS entry (default "dataset")

    def trial_dataset(self, ds: Dataset, trial_index: int) -> Dataset:
        """The conditions a trial runs under: its dataset's, with the lamp optionally mirrored onto one
        approach direction, optionally reduced to its target and lighting (``Dataset.lighting_only``)."""
        k = self.glare_direction[trial_index] if trial_index < len(self.glare_direction) else -1
        if k >= 0:
            ds = ds.with_lamp_mirroring(*self.directions[k])
        return ds if self.trial_conditions(trial_index) == "dataset" else ds.lighting_only()

    def trial_conditions(self, trial_index: int) -> str:
        return self.conditions[trial_index] if trial_index < len(self.conditions) else "dataset"


@dataclass
class Rig:
    """The devices and frames the protocol moves and observes."""

    robot: Any
    T_world_base: np.ndarray
    T_tool_cam: np.ndarray
    T_world_target: np.ndarray     # sim target frame (centre, z out)
    T_base_A: np.ndarray           # approach frame in the robot base


class Protocol:
    def __init__(self, *, datasets: list[Dataset], configurations: list[str], grid: SamplingGrid, camera: CameraModel,
                 errors: ErrorSources, sim_json: str, target_body: str, rig: Rig, seed: int,
                 train_dataset: str, train_configuration: str, train_fraction: float, nav: NavSpec,
                 sweep: SweepConfig, batch_positions: int, keep_images: int, ransac_px: float,
                 svm_model: str = "", svm_factors: str = "raw", nav_only: Sequence[Dataset] = (), log: Any = None,
                 progress: Any = None, cancel: Callable[[], bool] = lambda: False,
                 on_batch: Callable[[BatchResult, Dataset], None] | None = None,
                 on_stop: Callable[[str, int, Any, Evaluation, np.ndarray | None], None] | None = None) -> None:
        self.datasets, self.configurations, self.grid = datasets, configurations, grid
        self.nav_only = list(nav_only)  # navigated but not sampled (e.g. a hopeless trial's conditions)
        self.camera, self.errors, self.sim_json, self.target_body = camera, errors, sim_json, target_body
        self.rig, self.seed = rig, seed
        self.train_dataset, self.train_configuration, self.train_fraction = train_dataset, train_configuration, train_fraction
        self.nav, self.sweep, self.batch_positions, self.keep_images = nav, sweep, batch_positions, keep_images
        self.ransac_px, self.svm_model = ransac_px, svm_model
        if svm_factors not in SVM_FACTORS:
            raise ConfigError(f"params.svm_factors: {svm_factors!r} is not one of {', '.join(SVM_FACTORS)}")
        self.svm_factors = svm_factors
        self._nav_pool: ProcessPoolExecutor | None = None  # set while navigation_worker() is open
        self.log, self.progress, self.cancel = log, progress, cancel
        self.on_batch, self.on_stop = on_batch, on_stop
        self.timings: dict[str, float] = {}
        self.registrations: dict[str, RegistrationResult] = {}  # dataset name -> its board's registration
        self.loaded_model: QualityPredictor | None = None
        self._target_sizes: dict[str, int] = {}  # "dataset/detector" -> its target model's feature count
        if svm_model:  # fail before hours of sampling, not after
            from .factors import FACTOR_NAMES
            self.loaded_model = QualityPredictor.load(svm_model, feature_names=FACTOR_NAMES, f3_clip_px=ransac_px)
        by_name = {d.name: d for d in datasets}
        if train_dataset != TRAIN_ALL and train_dataset not in by_name:
            raise ConfigError(f"params.train_dataset: {train_dataset!r} is neither {TRAIN_ALL!r} nor among "
                              f"params.datasets {[d.name for d in datasets]}")
        if train_configuration not in configurations:
            raise ConfigError(f"params.train_configuration: {train_configuration!r} is not among "
                              f"params.configurations {configurations}")
        for n in nav.datasets:
            if n not in by_name and n not in {d.name for d in self.nav_only}:
                raise ConfigError(f"params.nav_datasets: {n!r} is not a known dataset ({list(by_name)})")
        if nav.glare_direction and len(nav.glare_direction) != len(nav.datasets):
            raise ConfigError(f"params.nav_glare_direction: give one entry per navigation trial "
                              f"({len(nav.datasets)}), got {list(nav.glare_direction)}")
        if nav.conditions and len(nav.conditions) != len(nav.datasets):
            raise ConfigError(f"params.nav_conditions: give one entry per navigation trial "
                              f"({len(nav.datasets)}), got {list(nav.conditions)}")
        for c in nav.conditions:
            if c not in NAV_CONDITIONS:
                raise ConfigError(f"params.nav_conditions: {c!r} is not one of {', '.join(NAV_CONDITIONS)} "
                                  f"(dataset = all of the dataset's conditions, lighting = its target and lamp only)")
        for k in nav.glare_direction:
            if not -1 <= k < len(nav.directions):
                raise ConfigError(f"params.nav_glare_direction: {k} is not an index into params.nav_directions "
                                  f"(0-{len(nav.directions) - 1}) or -1 (the dataset's own lamp)")
        if nav.datasets and nav.configuration not in configurations:
            raise ConfigError(f"params.nav_configuration: {nav.configuration!r} is not among params.configurations")

    # ------------------------------------------------------------------ pieces
    def scene(self, ds: Dataset) -> SceneSpec:
        return SceneSpec(self.sim_json, self.target_body, as_tuple(self.rig.T_world_target), ds, GroundTruthBoard(),
                         layout_seed=int(unit_seed(self.seed, f"layout/{ds.name}").generate_state(1)[0]),
                         target_sag_mm=self.errors.target_sag_mm)

    def dataset(self, name: str) -> Dataset:
        """A sampled or navigation-only dataset by name."""
        return next(d for d in self.datasets + self.nav_only if d.name == name)

    def check_targets(self) -> dict:
        """Build every target model up front: a missing or too plain image fails here, clearly."""
        out = {}
        for ds in self.datasets + self.nav_only:
            for conf in self.configurations:
                det = conf.split("-")[0]
                out[f"{ds.name}/{det}"] = target_model_for(ds, det).n_features
        self._target_sizes.update(out)
        return out

    def reach(self, items: list[Position]) -> list[View]:
        """Camera views for sampling positions: IK through the robot; unreachable ones kept with the reason."""
        reach = plan_reach(self.rig.robot, self.rig.T_base_A, self.rig.T_tool_cam, items)
        views = []
        for pos, r in zip(items, reach):
            T = None if not r.reachable else as_tuple(compose(self.rig.T_world_base, np.array(r.T_base_cam)))
            views.append(View(pos.layer, pos.row, pos.col, T, r.reason))
        return views

    def run_units(self, specs: list[tuple[str, BatchSpec]],
                  on_result: Callable[[int, BatchResult], None] | None = None, fn: Callable = sample_batch) -> list:
        """Run the units through the sweep; ``on_result(i, result)`` sees them in unit order as soon as each
        one and all before it are done (so the recording grows during an hours-long sweep and is the same
        whichever executor ran it)."""
        def tick(key: str) -> None:
            if self.progress is not None:
                self.progress.advance(1)
        index = {k: i for i, (k, _) in enumerate(specs)}
        arrived: dict[int, BatchResult] = {}
        next_out = 0

        def release(key: str, value: BatchResult) -> None:
            nonlocal next_out
            arrived[index[key]] = value
            while next_out in arrived:
                on_result(next_out, arrived.pop(next_out))
                next_out += 1
        runner = SweepRunner(self.sweep, progress=tick, cancel_check=self.cancel,
                             on_result=release if on_result is not None else None)
        out = runner.run(fn, [Unit(k, s) for k, s in specs], self.seed)
        self.timings["sweep_wall_s"] = self.timings.get("sweep_wall_s", 0.0) + runner.wall_s
        return out

    def batch(self, ds: Dataset, views: Sequence[View], frames: int, configurations: Sequence[str],
              keep: int, *, score_correspondences: bool = False) -> BatchSpec:
        """A unit of ``views`` of ``ds``; its ground truth is the dataset's registered board (see
        :meth:`register`), looked up by name: a trial's conditions keep the dataset's board."""
        reg = self.registrations.get(ds.name)
        return BatchSpec(self.scene(ds), self.camera, self.errors, tuple(configurations), tuple(views), frames,
                         keep, self.ransac_px, score_correspondences, reg.T_world_board if reg else None)

    def register(self, datasets: Sequence[Dataset]) -> None:
        """Register each dataset's grid board to the world (its ground truth) unless done: one unit per dataset,
        the board seen from :func:`registration_positions` under the dataset's conditions."""
        todo = [ds for ds in datasets if ds.name not in self.registrations]
        if not todo or self.errors.ground_truth != "grid":
            return
        views = self.reach(registration_positions(self.grid))
        # registered as a lab would before laying the sheet, with the robot settled: the dataset's target, lamp
        # and wound edge (Dataset.lighting_only); the sheet, fluid, instrument and settling blur hide the markers
        specs = [(f"register/{ds.name}", BatchSpec(self.scene(ds.lighting_only()), self.camera, self.errors, (),
                                                   tuple(views), REGISTRATION_FRAMES, 0, self.ransac_px))
                 for ds in todo]
        if self.progress is not None:
            self.progress.total(len(specs))
            self.progress.message(f"registering the ArUco grid of {', '.join(d.name for d in todo)}")
        t0 = time.perf_counter()
        for ds, reg in zip(todo, self.run_units(specs, fn=register_unit)):
            self.registrations[ds.name] = reg
        self.timings["registration_s"] = self.timings.get("registration_s", 0.0) + time.perf_counter() - t0

    # ------------------------------------------------------------------ the protocol
    def sample_workspace(self, datasets: Sequence[Dataset] | None = None) -> tuple[list[View], list[BatchResult]]:
        """Every grid position of every dataset (or of ``datasets`` only: units are seeded by their key, so a
        dataset's frames are the same whichever others were sampled with it)."""
        datasets = self.datasets if datasets is None else list(datasets)
        items = positions(self.grid)
        t0 = time.perf_counter()
        views = self.reach(items)
        self.timings["reach_s"] = time.perf_counter() - t0
        self.register(datasets)
        specs = []
        for ds in datasets:
            for i in range(0, len(views), self.batch_positions):
                chunk = views[i:i + self.batch_positions]
                specs.append((f"sample/{ds.name}/{i // self.batch_positions:04d}",
                              self.batch(ds, chunk, self.grid.frames_per_position, self.configurations,
                                         self.keep_images)))
        if self.progress is not None:
            self.progress.total(len(specs))
            self.progress.message(f"sampling {len(views)} positions x {len(datasets)} datasets")
        def record(i: int, res: BatchResult) -> None:
            self.on_batch(res, specs[i][1].scene.dataset)
        results = self.run_units(specs, record if self.on_batch is not None else None)
        return views, results

    def train(self, records: list[FrameRecord]) -> tuple[QualityPredictor, QualityPredictor, np.ndarray, dict]:
        """Fit the predictor (factors scaled as ``svm_factors`` says) and the other scaling as its ablation on one
        configuration's 20%; a loaded model predicts as its file says, the ablation is refitted on its rows."""
        arr = to_arrays(records)
        idx = training_cell(arr, self.train_dataset, self.train_configuration)
        y = arr["accurate"][idx].astype(int)
        counts = {"accurate": int(y.sum()), "inaccurate": int(len(y) - y.sum())}
        fallback = ""
        if self.loaded_model is None and min(counts.values()) * self.train_fraction < MIN_TRAIN_PER_CLASS:
            fallback = (f"too few poses of both classes to train on {self.train_dataset}/{self.train_configuration} "
                        f"({counts['accurate']} accurate, {counts['inaccurate']} inaccurate; the {self.train_fraction:g} "
                        f"split needs >= {MIN_TRAIN_PER_CLASS} of each): the shipped model {SHIPPED_MODEL.name} "
                        f"predicts instead")
            self.loaded_model = self._shipped_model()
            if self.log is not None:
                self.log.warning(fallback)
        Xall = np.column_stack([arr["f1"], arr["f2"], arr["f3"]])
        mf_all = self.model_features(records)
        if self.loaded_model is not None:
            model = self.loaded_model
            train_idx = np.empty(0, int)
            X_tr, y_tr, mf_tr = model.training_rows()
        else:
            tr, _ = stratified_training_split(y, self.train_fraction, seed=self.seed)
            train_idx = idx[tr]
            X_tr, y_tr, mf_tr = Xall[train_idx], arr["accurate"][train_idx], mf_all[train_idx]
            model = QualityPredictor.with_scaling(self.svm_factors, C=1.0, f3_clip_px=self.ransac_px)
            model.fit(X_tr, y_tr, mf_tr)
        # the ablation: the paper's raw factors, or (when the predictor is raw) the relative ones
        ablation = QualityPredictor.with_scaling("raw" if model.variant != "raw" else "relative", C=1.0,
                                                 f3_clip_px=self.ransac_px)
        if ablation.relative_f1 and mf_tr is None:  # a loaded raw model's rows do not say their target's size
            ablation = QualityPredictor.with_scaling("standardized", C=1.0, f3_clip_px=self.ransac_px)
        ablation.fit(X_tr, y_tr, mf_tr if ablation.relative_f1 else None)
        info = {"dataset": self.train_dataset, "configuration": self.train_configuration,
                "fraction": self.train_fraction, "factors": model.variant, "range_clip": model.range_clip,
                "n_train": int(len(y_tr)), "n_cell_poses": int(len(idx)),
                "accurate_share": float(y.mean()) if len(y) else math.nan,
                "target_model_features": dict(sorted(self._target_sizes.items())),
                "loaded_from": self.svm_model or (str(SHIPPED_MODEL) if fallback else None),
                "fallback": fallback or None}
        if self.loaded_model is not None:
            from .quality import provenance
            info["model_provenance"] = provenance(self.svm_model or SHIPPED_MODEL)
        return model, ablation, train_idx, info

    def _shipped_model(self) -> QualityPredictor:
        from .factors import FACTOR_NAMES
        from .quality import QualityModelError
        try:
            return QualityPredictor.load(SHIPPED_MODEL, feature_names=FACTOR_NAMES, f3_clip_px=self.ransac_px)
        except QualityModelError as exc:
            raise ConfigError(f"too few poses to train the quality SVM, and the shipped model cannot stand in: {exc}; "
                              f"set params.svm_model to a model trained with these settings") from None

    def predict(self, records: list[FrameRecord], model: QualityPredictor, train_idx: np.ndarray) -> list[FrameRecord]:
        """Records with SVM labels and decisions on every returned pose (training rows flagged)."""
        ok = [i for i, r in enumerate(records) if r.ok]
        out = list(records)
        train = set(int(i) for i in train_idx)
        if ok:
            X = np.array([[records[i].f1, records[i].f2, records[i].f3] for i in ok])
            mf = self.model_features([records[i] for i in ok]) if model.relative_f1 else None
            labels, dec = model.predict_with_decision(X, mf)
            for j, i in enumerate(ok):
                out[i] = replace(records[i], predicted=int(labels[j]), decision=float(dec[j]), in_training=i in train)
        return out

    def model_features(self, records: Sequence[FrameRecord]) -> np.ndarray:
        """Per record: the feature count of its dataset's target model for its configuration's detector (the
        relative f1's divisor)."""
        out = np.empty(len(records))
        for i, r in enumerate(records):
            key = f"{r.dataset}/{r.configuration.split('-')[0]}"
            if key not in self._target_sizes:
                self._target_sizes[key] = target_model_for(self.dataset(r.dataset), key.split("/")[1]).n_features
            out[i] = self._target_sizes[key]
        return out

    # ------------------------------------------------------------------ navigation
    def nav_view(self, direction: tuple[float, float], distance: float) -> tuple[View, np.ndarray | None, str]:
        """Move the robot to look at the target from ``direction`` at ``distance``; the view it reached."""
        T_base_cam = compose(self.rig.T_base_A, T_A_cam(direction[0], direction[1], distance))
        T_base_tool = compose(T_base_cam, invert(self.rig.T_tool_cam))
        try:
            q = self.rig.robot.move_to_pose(T_base_tool)
        except MotionRefused as exc:
            return View(-1, 0, 0, None, str(exc)), None, str(exc)
        T_reached = compose(self.rig.T_world_base, self.rig.robot.fk(q)[self.rig.robot.tool_link], self.rig.T_tool_cam)
        return View(-1, 0, 0, as_tuple(T_reached)), np.asarray(q), ""

    def run_trial(self, ds: Dataset, model: QualityPredictor, trial_index: int) -> tuple[Trial, list[FrameRecord]]:
        nav = self.nav
        self.register([ds])
        ds = nav.trial_dataset(ds, trial_index)
        recs_all: list[FrameRecord] = []
        renderers: set[str] = set()

        def evaluate(d: int, s: int) -> Evaluation:
            self._check_cancel()
            view, q, why = self.nav_view(nav.directions[d], nav.distances[s])
            if view.T_world_cam is None:
                ev = Evaluation(None, math.nan, 0, 0, reachable=False)
                if self.on_stop:
                    self.on_stop(ds.name, trial_index, (d, s, why), ev, None)
                return ev
            view = replace(view, layer=100 + s, row=d, col=0)
            spec = self.batch(ds, [view], nav.frames, [nav.configuration], keep=1)
            res = self._run_stop(spec, unit_seed(self.seed, f"nav/{trial_index}/{ds.name}/{d}/{s}"))
            renderers.add(res.renderer)
            recs = self.predict(list(res.records), model, np.empty(0, int))
            recs_all.extend(recs)
            labels = [r.predicted if r.ok else -1 for r in recs]
            c = consensus_ratio(labels, [r.reachable for r in recs], [r.decision for r in recs])
            ev = Evaluation(c.R if c.defined else None, c.mean_decision, c.n_f, c.n_poses)
            if self.on_stop:
                self.on_stop(ds.name, trial_index, (d, s, res), ev, np.array(view.T_world_cam))
            return ev

        trial = navigate(nav.directions, nav.distances, nav.threshold, evaluate)
        k = nav.glare_direction[trial_index] if trial_index < len(nav.glare_direction) else -1
        trial.conditions = {"dataset": ds.name, "lamp_position_m": list(ds.lamp_position_m),
                            "glare_mirror_direction": k, "conditions": nav.trial_conditions(trial_index),
                            "configuration": nav.configuration, "description": ds.description,
                            "renderers": sorted(renderers)}
        return trial, recs_all

    @contextlib.contextmanager
    def navigation_worker(self):
        """Run navigation stops in one persistent worker process while the block lasts.

        The session's own SimWorld holds the process's single EGL client, so a stop rendered here would
        fall back to TinyRenderer while the workspace sampling (in sweep workers) used EGL; a worker
        process renders the stops like the sampling and keeps its world across stops.  Serial sweeps
        (tests, debugging) stay in this process."""
        if self.sweep.executor == "serial":
            with keep_worlds():
                yield
            return
        with process_pool(1) as pool:
            self._nav_pool = pool
            try:
                yield
            finally:
                self._nav_pool = None

    def _run_stop(self, spec: BatchSpec, seed: np.random.SeedSequence) -> BatchResult:
        if self._nav_pool is None:
            return sample_batch(spec, seed)
        return self._nav_pool.submit(sample_batch, spec, seed).result()

    def resample_paths(self, ds: Dataset, trial_index: int) -> tuple[list[FrameRecord], list[FrameDetail]]:
        """Re-sample every direction's whole path after a trial (paper IV-D), through the sweep: the frames'
        records and their details (the simulator's view of each pose's correspondences included)."""
        nav = self.nav
        self.register([ds])
        ds = nav.trial_dataset(ds, trial_index)
        items = []
        for d, (th, ph) in enumerate(nav.directions):
            for s, dist in enumerate(nav.distances):
                items.append(Position(PATH_LAYER + s, d, 0, dist, th, ph, as_tuple(T_A_cam(th, ph, dist))))
        views = self.reach(items)
        specs = [(f"resample/{trial_index}/{ds.name}/{d}",
                  self.batch(ds, [v for v in views if v.row == d], nav.resample_frames, [nav.configuration], 0,
                             score_correspondences=True))
                 for d in range(len(nav.directions))]
        if self.progress is not None:
            self.progress.total(len(specs))
            self.progress.message(f"re-sampling the {len(specs)} paths of trial {trial_index} ({ds.name})")
        records, details = [], []
        for res in self.run_units(specs):
            records.extend(res.records)
            details.extend(res.details)
        return records, details

    def _check_cancel(self) -> None:
        if self.cancel():
            from surgapp.errors import Cancelled
            raise Cancelled("run cancelled by the user")


#: How Table III picks a trial's rejected paths.  "rejected_at_start" (the paper's reading, Sec. V-D): the
#: starting directions the system rejected on initial sampling, i.e. whose R at the first distance was below
#: the threshold (or undefined / unreachable) -- the only reading under which a five-start trial can have "no
#: initial path directly rejected" (the paper's Trial 3).  "lower_ranked": every starting direction ranked
#: below the selected one, reported beside it as a variant.
TABLE3_RULES = ("rejected_at_start", "lower_ranked")


def registration_positions(grid: SamplingGrid) -> list[Position]:
    """The registration views: corners, edge middles and centre of the nearest layer, each with the camera at
    every roll of :data:`REGISTRATION_ROLLS_DEG` (the same viewpoint; ``col`` numbers the views apart)."""
    keep = {0, (grid.grid - 1) // 2, grid.grid - 1}
    out = []
    for p in positions(grid):
        if p.layer != 0 or p.row not in keep or p.col not in keep:
            continue
        for k, roll in enumerate(REGISTRATION_ROLLS_DEG):
            T = compose(p.T(), make_T(Rotation.from_euler("z", roll, degrees=True).as_matrix(), np.zeros(3)))
            out.append(replace(p, col=p.col + k * grid.grid, T_A_cam=as_tuple(T)))
    return out


def training_cell(arr: dict[str, np.ndarray], dataset: str, configuration: str) -> np.ndarray:
    """Indices of the returned poses the SVM's training split is drawn from: one configuration's, of one
    dataset or of every dataset (:data:`TRAIN_ALL`)."""
    cell = (arr["configuration"] == configuration) & arr["ok"]
    if dataset != TRAIN_ALL:
        cell &= arr["dataset"] == dataset
    return np.flatnonzero(cell)


def table3_from_trials(trials: list[dict], resampled: dict[int, list[FrameRecord]]) -> dict:
    """Table III under the paper's rule, with two variants beside it: ``variant_paired_trials`` (only trials
    that have a selected path) and ``variant_lower_ranked`` (every start ranked below the selected one)."""
    out = table3_for_rule(trials, resampled, "rejected_at_start")
    out["variant_paired_trials"] = table3_for_rule(trials, resampled, "rejected_at_start", with_flagged=False)
    out["variant_lower_ranked"] = table3_for_rule(trials, resampled, "lower_ranked", with_flagged=False)
    out["directions"] = directions_by_trial(trials, resampled)
    return out


def directions_by_trial(trials: list[dict], resampled: dict[int, list[FrameRecord]]) -> list[dict]:
    """Each trial's re-sampled paths, direction by direction over every distance: R at the start, median
    errors, share within tolerance and share of frames with a pose (how direction-dependent the trial was)."""
    out = []
    for i, t in enumerate(trials):
        recs = resampled.get(i, [])
        start_R = {e["direction"]: e["R"] for e in t.get("start_ranking", [])}
        rows = []
        for d in sorted({r.row for r in recs}):
            arr = to_arrays([r for r in recs if r.row == d])
            summ = metrics.path_summary(arr, np.ones(len(arr["ok"]), bool))
            start = [r for r in recs if r.row == d and r.layer == PATH_LAYER and r.reachable]
            n = len(start)
            # R_gt (accurate / attempted) and the re-sampled predicted R at the start: whether a rejection
            # came from the pipeline (low R_gt) or from the predictor (R_gt high, predicted R low)
            rows.append({"direction": d, "R_start": start_R.get(d),
                         "R_gt_start": sum(bool(r.ok and r.accurate) for r in start) / n if n else None,
                         "R_pred_start_resampled": sum(bool(r.ok and r.predicted == 1) for r in start) / n if n else None,
                         **summ,
                         "pose_rate": summ["n_poses"] / summ["n_frames"] if summ["n_frames"] else math.nan,
                         "selected": d == t.get("selected_direction")})
        out.append({"trial": i, "dataset": t.get("dataset"), "outcome": t.get("outcome"), "paths": rows})
    return out


def table3_for_rule(trials: list[dict], resampled: dict[int, list[FrameRecord]], rule: str, *,
                    with_flagged: bool = True) -> dict:
    """Selected vs rejected paths (paper 001, Table III) from the trials and their re-sampled paths.

    Selected: the positions the robot traversed (direction, stop), a flagged trial's partial path included.
    Rejected: the rejected directions (see :data:`TABLE3_RULES`) re-sampled at the same distances as the
    selected path, minus any position the selected path itself went through (a later switch onto a direction
    rejected at the start).  A trial flagged at the starting distance has no selected path; its rejected
    paths count at every distance (``with_flagged``, the paper's exclusions: it names only trials with no
    rejected path, its Trial 3, and with no pose along them, its Trial 2, and keeps Trial 5, which flagged)
    or the trial is excluded (``with_flagged=False``, the paired-trials variant)."""
    if rule not in TABLE3_RULES:
        raise ConfigError(f"Table III rule {rule!r} must be one of {TABLE3_RULES}")
    sel_recs: list[FrameRecord] = []
    rej_recs: list[FrameRecord] = []
    with_selected, covered, excluded, per_trial = [], [], [], []
    for i, t in enumerate(trials):
        sel, rej, why = split_paths(t, resampled.get(i, []), rule, with_flagged=with_flagged)
        if why:
            excluded.append({"trial": i, "why": why})
            continue
        sel_recs += sel
        rej_recs += rej
        covered.append(i)
        path = _path(t)
        if path:
            with_selected.append(i)
        per_trial.append({"trial": i, "rejected_directions": sorted(_rejected(t, rule)),
                          "stops": sorted({p[1] for p in path}), **_paths_summary(sel, rej)})
    if not with_selected:
        return {"rule": rule, "with_flagged": with_flagged, "selected": None, "rejected": None, "trials": [],
                "excluded": excluded, "per_trial": [], "note": "no trial qualifies for Table III"}
    t3 = _paths_summary(sel_recs, rej_recs)
    t3["selected"]["trials"] = with_selected
    t3["rejected"]["trials"] = covered
    return {"rule": rule, "with_flagged": with_flagged, **t3, "trials": covered, "excluded": excluded,
            "per_trial": per_trial}


def table3_poses(trials: list[dict], resampled: dict[int, list[FrameRecord]], distances: Sequence[float],
                 details: dict[int, list[FrameDetail]] | None = None) -> list[dict]:
    """Every re-sampled frame of every trial, one row each, with the Table III population it falls in under the
    paper's rule ("selected", "rejected", or "none": another direction, or a trial Table III excludes) and,
    given the frames' ``details``, the simulator's verdict on its correspondences (correspondences.py)."""
    rows = []
    for i, t in enumerate(trials):
        recs = resampled.get(i, [])
        sel, rej, _ = split_paths(t, recs, "rejected_at_start", with_flagged=True)
        role = {id(r): "selected" for r in sel} | {id(r): "rejected" for r in rej}
        truth = {(d.layer, d.row, d.col, d.frame, d.configuration): d.truth for d in (details or {}).get(i, [])}
        for r in recs:
            stop = r.layer - PATH_LAYER
            row = {"trial": i, "dataset": t.get("dataset"), "direction": r.row, "stop": stop,
                   "distance_m": distances[stop], "frame": r.frame, "reachable": r.reachable, "ok": r.ok,
                   "err_rot_deg": r.err_rot_deg, "err_trans_mm": r.err_trans_mm, "accurate": r.accurate,
                   "f1": r.f1, "f2": r.f2, "f3": r.f3,  # what the predictor saw
                   "predicted": r.predicted, "decision": r.decision, "table3": role.get(id(r), "none")}
            if details is not None:
                tr = truth.get((r.layer, r.row, r.col, r.frame, r.configuration))
                row |= asdict(tr) if tr is not None else dict.fromkeys(_TRUTH_COLUMNS, math.nan)
            rows.append(row)
    return rows


_TRUTH_COLUMNS = tuple(f.name for f in fields(CorrespondenceTruth))


def split_paths(trial: dict, recs: list[FrameRecord], rule: str, *,
                with_flagged: bool) -> tuple[list[FrameRecord], list[FrameRecord], str]:
    """A trial's re-sampled frames on its selected path and on its rejected paths (:func:`table3_for_rule`),
    or why the trial is excluded from Table III (empty lists and the reason)."""
    path = _path(trial)
    if not path and not with_flagged:
        return [], [], "no selected path: failure flagged at the starting distance"
    rejected = _rejected(trial, rule)
    if not rejected:
        return [], [], "no initial path was rejected (paper: Trial 3)"
    sel = [r for r in recs if (r.row, r.layer - PATH_LAYER) in path]
    stops = {s for _, s in path} if path else {r.layer - PATH_LAYER for r in recs}
    rej = [r for r in recs
           if r.row in rejected and r.layer - PATH_LAYER in stops and (r.row, r.layer - PATH_LAYER) not in path]
    if not any(r.ok for r in rej):
        return [], [], "no pose along the rejected paths (paper: Trial 2)"
    return sel, rej, ""


def _rejected(trial: dict, rule: str) -> set[int]:
    return set(trial.get(rule, [])) if rule == "rejected_at_start" else set(trial["rejected_directions"])


def _path(trial: dict) -> set[tuple[int, int]]:
    return {(p["direction"], s) for s, p in enumerate(trial["path"])}


def _paths_summary(sel: list[FrameRecord], rej: list[FrameRecord]) -> dict:
    arr = to_arrays(sel + rej)
    mask_sel = np.zeros(len(arr["ok"]), bool)
    mask_sel[:len(sel)] = True
    return metrics.table3(arr, mask_sel, ~mask_sel)
