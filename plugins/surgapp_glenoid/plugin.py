"""The glenoid plugin (paper 001): pose-quality prediction and active approach navigation, in simulation.

``run`` stages the paper's protocol in the session's simulated world: the Panda with its wrist camera
samples the workspace grid for every dataset (conditions A-E), every frame goes through every pose
pipeline configuration, an RBF SVM trained on 20% of one configuration's poses predicts pose quality
everywhere, the consensus R drives navigation trials, and Tables I-III, Fig. 4 and the summary are
written to results.json, CSV/markdown and PNG.  The rerun recording holds the camera images with
keypoints, inliers and the re-projected target outline, estimated vs true poses, factors,
predictions and R, the navigation paths and the failure events.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict
from pathlib import Path
from typing import Any

from surgapp.errors import ConfigError
from surgapp.plugin import DeviceRole, Param, Plugin, Results

from .datasets import DATASETS, resolve_datasets  # light: the conditions as plain values

#: surgapp_glenoid.pipeline.CONFIGURATIONS and surgapp.session.sweep.EXECUTORS, named here so that listing
#: plugins imports neither OpenCV nor numpy (tests/glenoid/test_plugin_light.py checks they match)
CONFIGURATIONS = ("KAZE-EPnP", "KAZE-SQPnP", "SIFT-EPnP", "SIFT-SQPnP")
EXECUTORS = ("serial", "process", "dask")
#: surgapp_glenoid.protocol.SVM_FACTORS (the predictor's factor scaling), named here for the same reason
SVM_FACTORS = ("raw", "standardized", "relative")


def _load_algorithm() -> None:
    """Import the method (numpy, OpenCV, scikit-learn behind it) into this module's namespace when a run
    needs it: the entry-point module itself stays light (see surgapp.plugin.contract)."""
    global np, SweepConfig, metrics, report, ACCURATE_ROT_DEG, ACCURATE_TRANS_MM, diagnose, ErrorSources
    global camera_model, FAILURE_FLAGGED, NavSpec, Protocol, Rig, table3_from_trials, table3_poses
    global load_recorded_sampling, to_arrays, write_csv, RunRecording, SamplingGrid, approach_frame
    import numpy as np

    from surgapp.session.sweep import SweepConfig

    from . import metrics, report
    from .accuracy import ACCURATE_ROT_DEG, ACCURATE_TRANS_MM
    from .correspondences import diagnose
    from .experiment import ErrorSources, camera_model
    from .navigation import FAILURE_FLAGGED
    from .protocol import NavSpec, Protocol, Rig, table3_from_trials, table3_poses
    from .recorded_sampling import load_recorded_sampling
    from .records import to_arrays, write_csv
    from .run_recording import RunRecording
    from .workspace import SamplingGrid, approach_frame

DEFAULT_DIRECTIONS = [[0.0, 0.0], [10.0, 10.0], [10.0, -10.0], [-10.0, 10.0], [-10.0, -10.0]]


class GlenoidPlugin(Plugin):
    name = "glenoid"
    title = "Glenoid pose quality"
    description = ("Feature-based glenoid pose estimation that predicts its own accuracy (RBF SVM on RANSAC "
                   "factors, consensus R) and steers the robot's approach; paper 001 reproduced in simulation")
    panel = "surgapp_glenoid.panel:GlenoidPanel"
    requires = ("numpy", "cv2", "scipy", "sklearn", "surgapp_glenoid.protocol")
    devices = (DeviceRole("camera", "camera", help="the wrist camera (sim: mounted on the Panda's wrist-camera frame)"),
               DeviceRole("robot", "robot", help="the arm carrying the camera (sim-panda)"))
    params = (
        Param("datasets", list, ["A"], "conditions to sample (A-E, U = params.user_target)",
              choices=tuple(DATASETS) + ("U",)),
        Param("configurations", list, ["SIFT-EPnP"], "pose pipeline configurations (detector-PnP)",
              choices=CONFIGURATIONS + ("AKAZE-EPnP", "AKAZE-SQPnP", "ORB-EPnP", "ORB-SQPnP")),
        Param("user_target", str, "", "an image file used as target of dataset U (A's conditions)"),
        Param("dataset_overrides", dict, {}, "per-dataset field changes, e.g. {E = {haze_alpha = 0.6}}"),
        Param("target_body", str, "glenoid_target", "the [[sim.bodies]] target whose pose places the dataset targets"),
        Param("layer_first_m", float, 0.35, "nearest sampling layer", min=0.1, max=1.5, unit="m"),
        Param("layer_last_m", float, 0.60, "farthest sampling layer", min=0.1, max=1.5, unit="m"),
        Param("layer_spacing_m", float, 0.05, "distance between layers", min=0.005, max=1.0, unit="m"),
        Param("grid", int, 7, "positions per side of each layer", min=1, max=15),
        Param("step_deg", float, 5.0, "view-angle change between neighbouring positions", min=0.5, max=20, unit="deg"),
        Param("frames_per_position", int, 20, "frames captured at each position", min=1, max=200),
        Param("train_dataset", str, "A", "dataset whose poses train the SVM, or 'all' (every dataset of "
              "train_configuration)"),
        Param("train_configuration", str, "SIFT-EPnP", "configuration whose poses train the SVM"),
        Param("train_fraction", float, 0.2, "stratified share of that cell used for training", min=0.01, max=0.9),
        Param("svm_model", str, "", "load this SVM model file (JSON) instead of training"),
        Param("svm_factors", str, "raw", "factor scaling of the SVM that filters and navigates: 'raw' = the paper's "
              "(f3 clipped only), 'standardized' = every factor z-scored on the training rows and clipped into their "
              "range, 'relative' = standardized with f1 as the share of the target model's features that are inliers "
              "(carries to other targets); the raw one (or, for raw, the relative one) is reported as the ablation",
              choices=SVM_FACTORS),
        Param("workspace_from", str, "", "reuse the workspace sampling of this earlier run directory (same "
              "conditions and seed) instead of sampling again; training, tables and navigation run afresh"),
        Param("workspace_resample", list, [], "datasets to sample afresh although workspace_from has them "
              "(e.g. after a renderer fix)"),
        Param("ransac_reproj_px", float, 6.0, "PnP-RANSAC inlier threshold (also f3's clip)", min=0.5, max=50, unit="px"),
        Param("calibration", str, "simulated", "K/dist the pipeline uses", choices=("simulated", "exact")),
        Param("lens_distortion", bool, True, "the camera really distorts (the calibration's residual remains)"),
        Param("ground_truth", str, "grid", "ground truth through the ArUco grid or the simulator",
              choices=("grid", "truth")),
        Param("target_sag_mm", float, 1.0, "bend of the printed target (0 = flat)", min=0.0, max=20.0, unit="mm"),
        Param("motion_blur", bool, True, "apply the datasets' motion blur"),
        Param("nav_datasets", list, ["A"], "one navigation trial per listed dataset (sampled or not)"),
        Param("nav_configuration", str, "SIFT-EPnP", "configuration used while navigating"),
        Param("nav_directions", list, DEFAULT_DIRECTIONS, "approach directions [theta, phi] (deg); first = start set"),
        Param("nav_start_m", float, 0.60, "starting distance", min=0.1, max=1.5, unit="m"),
        Param("nav_goal_m", float, 0.35, "final distance", min=0.1, max=1.5, unit="m"),
        Param("nav_step_m", float, 0.05, "re-evaluate every", min=0.005, max=1.0, unit="m"),
        Param("nav_threshold", float, 0.9, "acceptable predicted R", min=0.01, max=1.0),
        Param("nav_glare_direction", list, [], "per trial: index of the approach direction the lamp's mirror "
              "image falls on (its highlight centred on the target along that approach), -1 = the dataset's lamp"),
        Param("nav_conditions", list, [], "per trial: 'dataset' = all of its dataset's conditions, 'lighting' = "
              "its target photo and lamp only (no sheet, fluid, instrument, settling blur); empty = all 'dataset'"),
        Param("nav_frames", int, 20, "frames per navigation stop", min=1, max=200),
        Param("nav_resample_frames", int, 20, "frames per position when re-sampling the paths (Table III)",
              min=1, max=200),
        Param("executor", str, "process", "sweep executor", choices=EXECUTORS),
        Param("workers", int, 2, "sweep workers", min=1, max=256),
        Param("scheduler", str, "", "Dask scheduler address (tcp://host:port); empty = a local loopback cluster"),
        Param("batch_positions", int, 7, "positions per unit of work", min=1, max=1000),
        Param("record_images", int, 1, "frames per position logged to the recording (first configuration)",
              min=0, max=200),
    )

    # ------------------------------------------------------------------------------------------ run
    def run(self, ctx: Any, config: dict) -> Results:
        _load_algorithm()
        if ctx.world is None:
            raise ConfigError("the glenoid reproduction renders its datasets in the simulated world: the session "
                              "needs a [sim] table, a sim camera and a sim-panda robot")
        camera, robot = ctx.device("camera"), ctx.device("robot")
        protocol = self._protocol(ctx, config, camera, robot)
        rec = RunRecording(ctx, protocol)
        protocol.on_batch, protocol.on_stop = rec.batch, rec.stop
        ctx.log.info("target models: %s", protocol.check_targets())

        records, sampled = self._workspace(ctx, config, protocol, rec)
        ctx.check_cancelled()
        model, other, train_idx, train_info = protocol.train(records)  # the predictor and the other scaling
        recs_raw = protocol.predict(records, model, train_idx)
        recs_std = protocol.predict(records, other, train_idx)
        rec.predictions(recs_raw)

        arr = to_arrays(recs_raw)
        arr_std = to_arrays(recs_std)
        t1, t2 = metrics.table1(arr), metrics.table2(arr, seed=ctx.seed)
        t1s, t2s = metrics.table1(arr_std), metrics.table2(arr_std, seed=ctx.seed)
        pos = metrics.positions(arr)

        trials, resampled, resampled_details, stop_records = [], {}, {}, {}
        for i, name in enumerate(protocol.nav.datasets):
            ds = protocol.dataset(name)
            ctx.progress.total(0)  # stops are not counted: the robot decides how many it makes
            ctx.progress.message(f"navigation trial {i} on dataset {name}")
            with protocol.navigation_worker():  # stops rendered like the sampling, one world per trial
                trial, recs_stops = protocol.run_trial(ds, model, i)
                stop_records[i] = recs_stops
                tj = {"trial": i, "dataset": name, **trial.to_json()}
                trials.append(tj)
                rec.trial(tj)
                recs_i, resampled_details[i] = protocol.resample_paths(ds, i)
                resampled[i] = protocol.predict(recs_i, model, np.empty(0, int))
        t3 = table3_from_trials(trials, resampled) if trials else {"note": "no navigation trials configured"}
        t3_rows = table3_poses(trials, resampled, protocol.nav.distances, resampled_details) if trials else []
        if t3.get("selected") or t3.get("rejected"):
            t3["diagnosis"] = diagnose(t3_rows)
        summary = metrics.summary(t1, t2, t3 if t3.get("selected") else None)
        summary["failure_flag_trials"] = [t["trial"] for t in trials if t["outcome"] == FAILURE_FLAGGED]

        results = {
            "table1": t1, "table2": t2, "table3": t3, "navigation": trials, "summary": summary,
            f"ablation_{other.variant}": {"table1": t1s, "table2": t2s, "summary": metrics.summary(t1s, t2s)},
            "training": train_info,
            "conditions": sampled["conditions"],
            "ground_truth": sampled["ground_truth"],
            "features": sampled.get("features", {}),
            "analysis": _analysis(arr),
            "positions": pos,
            "timings": protocol.timings | sampled["timings"],
        }
        results = _clean(results)
        for w in results["ground_truth"].get("warnings", []):
            ctx.log.warning(w)
            rec.r.log_text("glenoid/events", w, level="WARN")
        self._artifacts(ctx, results, recs_raw, protocol, trials, t3_rows)
        for i, recs_stops in stop_records.items():  # each frame the navigator judged: factors, label, truth
            write_csv(ctx.artifacts / f"navigation_frames_trial{i}.csv", recs_stops)  # layer 100 + stop, row = direction
        model.save(ctx.artifacts / "svm_model.json", provenance={"session": ctx.session.get("name"), "seed": ctx.seed,
                                                                "training": results["training"]})
        m = {k: v for k, v in summary.items() if isinstance(v, float)}
        m["failure_flagged_trials"] = len(summary["failure_flag_trials"])
        return Results(results, _clean(m))

    def _workspace(self, ctx: Any, config: dict, protocol: Protocol, rec: RunRecording) -> tuple[list, dict]:
        """The workspace sampling's frame records and what results.json says about it: sampled now, or
        reused from an earlier run (``params.workspace_from``) and sampled now for the datasets it lacks."""
        if config["workspace_from"]:
            records, sampled = self._reuse(ctx, config, protocol, rec)
        else:
            records, sampled = self._sample(protocol, protocol.datasets)
        renderers = sampled["conditions"].get("renderers") or {}
        if len({r for rs in renderers.values() for r in rs} - {UNRECORDED}) > 1:
            msg = (f"the datasets were rendered differently ({renderers}): their tables are not comparable; "
                   f"resample the odd ones (params.workspace_resample) or sample afresh")
            ctx.log.warning(msg)
            rec.r.log_text("glenoid/events", msg, level="WARN")
        return records, sampled

    def _reuse(self, ctx: Any, config: dict, protocol: Protocol, rec: RunRecording) -> tuple[list, dict]:
        """The earlier run's frame records of the datasets defined as here (less ``workspace_resample``),
        with the other datasets sampled now, in the order a full sampling gives."""
        names = [d.name for d in protocol.datasets]
        resample = list(config["workspace_resample"])
        if not set(resample) <= set(names):
            raise ConfigError(f"params.workspace_resample: {sorted(set(resample) - set(names))} are not among "
                              f"params.datasets {names}")
        sampling = load_recorded_sampling(config["workspace_from"], _clean(_sampling_conditions(protocol)),
                                          ctx.session.get("sim") or {}, protocol.configurations)
        keep = [n for n in sampling.datasets if n not in resample]
        if not keep:
            raise ConfigError(f"params.workspace_resample lists every dataset workspace_from could reuse "
                              f"({list(sampling.datasets)}); leave workspace_from empty to sample afresh")
        sampling = sampling.only(keep)
        to_sample = [d for d in protocol.datasets if d.name not in keep]
        ctx.log.info("workspace sampling of %s reused from %s (%d frame records)%s", ", ".join(keep),
                     sampling.source, len(sampling.records),
                     f"; sampling {', '.join(d.name for d in to_sample)} afresh" if to_sample else "")
        rec.r.log_text("glenoid/events", f"workspace sampling of {', '.join(keep)} reused from run "
                       f"{sampling.run_id} ({sampling.source}); its images are in that run's recording")
        reused = {"workspace_from": sampling.source, "reused_datasets": keep,
                  "renderers": {k: (sampling.conditions.get("renderers") or {}).get(k, [UNRECORDED]) for k in keep}}
        timings = {"workspace_from": sampling.source, "source_timings": sampling.timings}
        if not to_sample:
            return list(sampling.records), {
                "conditions": {**sampling.conditions, "datasets": _sampling_conditions(protocol)["datasets"], **reused},
                "ground_truth": sampling.ground_truth, "timings": timings}
        fresh, sampled = self._sample(protocol, to_sample)
        by_dataset = {n: [r for r in sampling.records if r.dataset == n] for n in keep}
        by_dataset |= {d.name: [r for r in fresh if r.dataset == d.name] for d in to_sample}
        records = [r for n in names for r in by_dataset[n]]
        sampled["conditions"] |= {**reused, "sampled_datasets": [d.name for d in to_sample],
                                  "renderers": reused["renderers"] | sampled["conditions"]["renderers"]}
        sampled["ground_truth"] |= {"datasets": [d.name for d in to_sample],
                                    "reused": {"datasets": keep, **sampling.ground_truth}}
        sampled["timings"] |= timings
        return records, sampled

    def _sample(self, protocol: Protocol, datasets: list) -> tuple[list, dict]:
        """Sample the workspace of ``datasets`` now: their frame records and what results.json says of it."""
        views, batches = protocol.sample_workspace(datasets)
        records = [r for b in batches for r in b.records]
        return records, {
            "conditions": {**_sampling_conditions(protocol), "grid": asdict(protocol.grid) | {"positions": len(views)},
                           "reachable_positions": sum(v.T_world_cam is not None for v in views),
                           "unreachable": [{"position": v.key, "reason": v.reason} for v in views
                                           if v.T_world_cam is None],
                           "renderers": _renderers(batches)},
            "ground_truth": _gt_summary(*_by_dataset(batches), protocol.registrations),
            "features": _features(batches),
            "timings": {"render_s": sum(b.render_s for b in batches), "pipeline_s": sum(b.pipeline_s for b in batches),
                        "frames": len(records) // max(1, len(protocol.configurations))}}

    def _protocol(self, ctx: Any, config: dict, camera: Any, robot: Any) -> Protocol:
        for key in ("datasets", "configurations", "nav_datasets", "nav_conditions", "workspace_resample"):
            if not all(isinstance(v, str) for v in config[key]):
                raise ConfigError(f"params.{key}: expected a list of names, got {config[key]!r}")
        datasets = resolve_datasets(list(config["datasets"]), config["dataset_overrides"], config["user_target"])
        nav_only = [n for n in dict.fromkeys(config["nav_datasets"]) if n not in config["datasets"]]
        nav_only = resolve_datasets(nav_only, config["dataset_overrides"], config["user_target"]) if nav_only else []
        errors = ErrorSources(config["calibration"], config["lens_distortion"], config["ground_truth"],
                              config["target_sag_mm"], config["motion_blur"])
        K_true = np.asarray(getattr(camera, "K_true", camera.K), float)
        dist_true = np.asarray(getattr(camera, "dist_true", camera.dist), float)
        cal = camera.calibration  # the one CameraCalibration every camera backend carries
        calibrated = (np.asarray(cal.K, float), np.asarray(cal.dist, float), float(cal.rms_px)) \
            if cal.rms_px is not None else None  # a "truth" calibration has no RMS
        cam = camera_model(tuple(camera.size), K_true, dist_true, errors, ctx.seed, calibrated)
        grid = SamplingGrid(SamplingGrid.layers(config["layer_first_m"], config["layer_last_m"], config["layer_spacing_m"]),
                        config["grid"], config["step_deg"], config["frames_per_position"])
        target = config["target_body"]
        try:
            T_world_target = ctx.frames.lookup("world", target)
            T_world_base = ctx.frames.lookup("world", robot.base_frame)
            cam_frame = getattr(camera, "frame", None) or getattr(robot, "camera_frame")
            T_tool_cam = ctx.frames.lookup(robot.tool_link, cam_frame)
        except Exception as exc:
            raise ConfigError(f"glenoid: cannot place the target or camera from the registry ({exc}); the session "
                              f"needs a [[sim.bodies]] target named {target!r} (params.target_body) and a camera "
                              f"mounted on the robot's wrist-camera frame") from None
        T_base_target = np.linalg.inv(T_world_base) @ T_world_target
        rig = Rig(robot, T_world_base, T_tool_cam, T_world_target, approach_frame(T_base_target))
        dirs = config["nav_directions"]
        if not dirs or not all(isinstance(d, list) and len(d) == 2 for d in dirs):
            raise ConfigError(f"params.nav_directions: expected a list of [theta, phi] pairs (deg), got {dirs!r}")
        nav = NavSpec(tuple(config["nav_datasets"]), config["nav_configuration"],
                      tuple((float(a), float(b)) for a, b in dirs),
                      tuple(reversed(SamplingGrid.layers(config["nav_goal_m"], config["nav_start_m"], config["nav_step_m"]))),
                      config["nav_threshold"], config["nav_frames"], config["nav_resample_frames"],
                      _int_list(config["nav_glare_direction"], "nav_glare_direction"),
                      tuple(config["nav_conditions"]))
        sweep = SweepConfig(config["executor"], config["workers"], config["scheduler"] or None)
        return Protocol(datasets=datasets, configurations=list(config["configurations"]), grid=grid, camera=cam,
                        errors=errors, sim_json=json.dumps(ctx.session.get("sim") or {}), target_body=target,
                        rig=rig, seed=ctx.seed, train_dataset=config["train_dataset"],
                        train_configuration=config["train_configuration"], train_fraction=config["train_fraction"],
                        nav=nav, sweep=sweep, batch_positions=config["batch_positions"],
                        keep_images=config["record_images"], ransac_px=config["ransac_reproj_px"],
                        svm_model=config["svm_model"], svm_factors=config["svm_factors"], nav_only=nav_only,
                        log=ctx.log, progress=ctx.progress, cancel=ctx.cancelled)

    def _artifacts(self, ctx: Any, results: dict, records: list, protocol: Protocol, trials: list[dict],
                   rows: list[dict]) -> None:
        out = Path(ctx.artifacts)
        if trials:
            report.rows_csv(out / "table3_poses.csv", rows)
            errs = {role: {k: np.array([r[col] for r in rows if r["table3"] == role and r["ok"]], float)
                           for k, col in (("rot", "err_rot_deg"), ("trans", "err_trans_mm"))}
                    for role in ("selected", "rejected")}
            if any(len(e["rot"]) for e in errs.values()):
                report.table3_error_plot(out / "table3_errors.png", errs["selected"], errs["rejected"],
                                         (ACCURATE_ROT_DEG, ACCURATE_TRANS_MM))
        write_csv(out / "frames.csv", records)
        report.rows_csv(out / "table1.csv", results["table1"])
        report.rows_csv(out / "table2.csv", results["table2"])
        report.rows_csv(out / "positions.csv", results["positions"])
        report.rows_csv(out / "navigation.csv", [{"trial": t["trial"], "dataset": t["dataset"], **s}
                                                 for t in results["navigation"] for s in t["R_at_stops"]])
        report.rows_csv(out / "table3.csv", [{"path": k, **{kk: vv for kk, vv in v.items() if kk != "trials"}}
                                             for k, v in results["table3"].items()
                                             if k in ("selected", "rejected") and v])
        from surgapp.results.fileio import atomic_write_text
        atomic_write_text(out / "report.md", report.markdown_report(results))
        angles = list(protocol.grid.angles())
        for ds in protocol.datasets:
            for conf in protocol.configurations:
                report.heatmaps(out / f"fig4_{ds.name}_{conf}.png", results["positions"], conf, ds.name,
                                protocol.grid.distances, protocol.grid.grid, angles)
        for t in trials:
            report.navigation_plot(out / f"navigation_trial{t['trial']}_{t['dataset']}.png", t,
                                   protocol.nav.directions, protocol.nav.distances, protocol.nav.threshold)

    def blueprint(self) -> Any:
        import rerun.blueprint as rrb
        return rrb.Blueprint(
            rrb.Horizontal(
                rrb.Vertical(rrb.Spatial2DView(origin="glenoid/camera", name="wrist camera"),
                             rrb.TextLogView(origin="glenoid/events", name="events")),
                rrb.Vertical(rrb.Spatial3DView(origin="/", name="robot, target, poses"),
                             rrb.TimeSeriesView(origin="glenoid/scalars", name="factors, decision, R")),
            ), collapse_panels=True)


def _sampling_conditions(protocol: Protocol) -> dict:
    """What the workspace sampling ran under (results.json "conditions"; a reused sampling must match it)."""
    # "ground_truth_registered": the grid board is registered once per dataset (ground_truth.register_board) from
    # views at two camera rolls (protocol.REGISTRATION_ROLLS_DEG); samplings made before (each view graded by its
    # own grid, or a registration from unrolled views, ~1 mm off) are not reused
    from .protocol import REGISTRATION_ROLLS_DEG
    registered = {"rolls_deg": list(REGISTRATION_ROLLS_DEG)} if protocol.errors.ground_truth == "grid" else False
    return {"datasets": [d.to_json() for d in protocol.datasets],
            "error_sources": asdict(protocol.errors) | {"ground_truth_registered": registered},
            "camera": protocol.camera.to_json(), "grid": asdict(protocol.grid)}


#: A reused dataset's renderer when the earlier run predates the record.
UNRECORDED = "not recorded"


def _by_dataset(batches: list) -> tuple[dict, dict]:
    """The batches' view infos and frame details, by dataset."""
    infos: dict[str, list] = {}
    details: dict[str, list] = {}
    for b in batches:
        if b.records:
            infos.setdefault(b.records[0].dataset, []).extend(b.views)
            details.setdefault(b.records[0].dataset, []).extend(b.details)
    return infos, details


def _features(batches: list) -> dict[str, dict]:
    """Per configuration/dataset: median keypoints and matches per frame (reachable frames)."""
    out: dict[str, dict[str, list]] = {}
    for b in batches:
        if not b.records:
            continue
        for d in b.details:
            cell = out.setdefault(f"{d.configuration}/{b.records[0].dataset}", {"k": [], "m": []})
            cell["k"].append(d.n_keypoints)
            cell["m"].append(d.n_matches)
    return {k: {"median_keypoints": float(np.median(v["k"])), "median_matches": float(np.median(v["m"]))}
            for k, v in out.items() if v["k"]}


def _renderers(batches: list) -> dict[str, list[str]]:
    """Dataset -> the renderers its units used (one each when the sampling rendered consistently)."""
    out: dict[str, set[str]] = {}
    for b in batches:
        if b.records:
            out.setdefault(b.records[0].dataset, set()).add(b.renderer)
    return {k: sorted(v) for k, v in out.items()}


#: What the ground truth must reach against the simulator to grade the pipeline (per dataset): medians and p90.
GT_LIMITS = {"median_rot_deg": 0.5, "median_trans_mm": 1.0, "p90_trans_mm": 2.0}


def _gt_summary(infos: list, details: list, registrations: dict | None = None,
                datasets: list[str] | None = None) -> dict:
    """How far the ground truth is from the simulator's, overall and per dataset (``infos``/``details`` are
    given per dataset as dicts, or flat for one), with what each view's own grid would have given, the board
    registrations, and a warning per dataset whose ground truth misses :data:`GT_LIMITS`."""
    _load_algorithm()
    if not isinstance(infos, dict):
        infos, details = {"": infos}, {"": details}
    flat_i = [v for vs in infos.values() for v in vs]
    flat_d = [d for ds in details.values() for d in ds]
    out = _gt_figures(flat_i, flat_d)
    per = {name: _gt_figures(infos[name], details.get(name, [])) | (
        {"registration": registrations[name].to_json()} if registrations and name in registrations else {})
        for name in infos if name}
    if per:
        out["per_dataset"] = per
    out["limits"] = dict(GT_LIMITS)
    out["warnings"] = [w for name, f in (per or {"all": out}).items() if (w := _gt_warning(name, f))]
    return out


def _gt_figures(infos: list, details: list) -> dict:
    rot = np.array([v.gt_err_rot_deg for v in infos if v.reachable], float)
    tr = np.array([v.gt_err_trans_mm for v in infos if v.reachable], float)
    vrot = np.array([getattr(v, "view_grid_err_rot_deg", math.nan) for v in infos if v.reachable], float)
    vtr = np.array([getattr(v, "view_grid_err_trans_mm", math.nan) for v in infos if v.reachable], float)
    srcs: dict[str, int] = {}
    for v in infos:
        if v.reachable:
            srcs[v.gt_source] = srcs.get(v.gt_source, 0) + 1
    er = np.array([d.err_rot_deg_truth for d in details], float)
    et = np.array([d.err_trans_mm_truth for d in details], float)
    return {"positions": int(len(rot)), "sources": srcs, "median_rot_deg": _med(rot), "median_trans_mm": _med(tr),
            "p90_rot_deg": _p90(rot), "p90_trans_mm": _p90(tr),
            "single_view_grid": {"positions_seen": int(np.isfinite(vrot).sum()), "median_rot_deg": _med(vrot),
                                 "median_trans_mm": _med(vtr), "p90_rot_deg": _p90(vrot), "p90_trans_mm": _p90(vtr)},
            "pipeline_vs_simulator_median_rot_deg": _med(er), "pipeline_vs_simulator_median_trans_mm": _med(et)}


def _gt_warning(name: str, f: dict) -> str:
    """A one-line warning when a dataset's ground truth is worse than :data:`GT_LIMITS` (empty when it is not)."""
    if not f.get("positions") or set(f.get("sources", {})) <= {"truth"}:
        return ""
    bad = [f"{k} {f.get(k) if f.get(k) is None else round(f[k], 2)} > {lim}" for k, lim in GT_LIMITS.items()
           if f.get(k) is None or not f[k] <= lim]
    if not bad:
        return ""
    return (f"ground truth of dataset {name} is off the simulator by more than the grid may be "
            f"({', '.join(bad)}): its accurate/inaccurate labels and tables are graded against a faulty reference")


def _med(x: np.ndarray) -> float:
    return float(np.nanmedian(x)) if np.isfinite(x).any() else math.nan


def _p90(x: np.ndarray) -> float:
    return float(np.nanpercentile(x, 90)) if np.isfinite(x).any() else math.nan


def _analysis(arr: dict) -> dict:
    out: dict = {"factor_auc": {}, "error_quantiles": {}, "pose_rate": {}}
    for conf, ds in metrics.cells(arr):
        m = (arr["configuration"] == conf) & (arr["dataset"] == ds)
        key = f"{conf}/{ds}"
        out["factor_auc"][key] = metrics.factor_auc(arr, m)
        out["error_quantiles"][key] = metrics.error_quantiles(arr, m)
        att = m & arr["reachable"]
        out["pose_rate"][key] = float((att & arr["ok"]).sum() / max(1, att.sum()))
    return out


def _int_list(values: list, name: str) -> tuple[int, ...]:
    if not all(isinstance(v, int) and not isinstance(v, bool) for v in values):
        raise ConfigError(f"params.{name}: expected a list of integers, got {values!r}")
    return tuple(values)


def _clean(obj: Any) -> Any:
    """JSON-safe: NaN/inf -> None, numpy scalars -> Python, tuples -> lists."""
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _clean(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj
