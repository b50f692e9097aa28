"""Benchmarks of the glenoid plugin (paper 001) against the issue's targets, ours beside an anchor.

    python bench/glenoid.py [--quick]

1. Per-frame pipeline time, SIFT at 640x480 on rendered dataset-A frames (target <= 100 ms median),
   and the share spent outside feature detection/description/matching, i.e. in PnP-RANSAC, factors,
   SVM and consensus (target <= 5%).  Anchor, same frames, same run: bare OpenCV SIFT detectAndCompute
   + a 2-NN brute-force match, the least any SIFT pipeline spends.
2. Wall time of one dataset x configuration of the full protocol (294 positions x 20 frames, with
   rendering) on the 2-worker process pool (target <= 10 min).  ``--quick`` runs a subset and
   extrapolates linearly (the run's start-up measured apart, not scaled), and says so.  Also the same
   per configuration when the four configurations run together, as in the protocol (one render per
   frame, detection + matching once per detector), i.e. the protocol's wall time / 4.
3. Speed-up of the same units from 1 to 2 Dask workers on a loopback LocalCluster (target >= 1.8x;
   ideal 2.0x), workers warmed up first (world and target model built) so the ratio is the sweep's.
   The wall-time ratio needs an otherwise idle machine; beside it, the workers' CPU seconds (all
   threads) give the ratio such a machine would show, 2 * cpu(1 worker) / cpu(2 workers).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "plugins"))

K_TRUE = np.array([[615.0, 0.0, 322.5], [0.0, 613.0, 236.8], [0.0, 0.0, 1.0]])
DIST_TRUE = np.array([-0.12, 0.08, 0.0005, -0.0003, 0.0])
SIM = {"renderer": "auto", "background": [0.30, 0.22, 0.20],
       "bodies": [{"name": "drape", "kind": "primitive", "shape": "plane", "size": [1.2, 1.2],
                   "xyz": [0.5, 0.0, -0.002], "colour": [0.55, 0.36, 0.33], "collision": False}]}


def _setup(dataset: str = "A", configurations=("SIFT-EPnP",)):
    from surgapp_glenoid.datasets import DATASETS
    from surgapp_glenoid.experiment import BatchSpec, ErrorSources, SceneSpec, as_tuple, camera_model
    errors = ErrorSources()
    cam = camera_model((640, 480), K_TRUE, DIST_TRUE, errors, seed=1)
    T_wt = np.eye(4)
    T_wt[:3, 3] = [0.5, 0.0, 0.0]
    scene = SceneSpec(json.dumps(SIM), "glenoid_target", as_tuple(T_wt), DATASETS[dataset],
                      target_sag_mm=errors.target_sag_mm)
    return scene, cam, errors, T_wt, BatchSpec, as_tuple


def _views(T_wt, n: int, seed: int = 0):
    from surgapp_glenoid.experiment import View, as_tuple
    from surgapp_glenoid.workspace import SamplingGrid, positions
    pos = positions(SamplingGrid())
    rng = np.random.default_rng(seed)
    return [View(p.layer, p.row, p.col, as_tuple(T_wt @ p.T())) for p in (pos[i] for i in rng.choice(len(pos), n, replace=False))]


def bench_frame(quick: bool) -> dict:
    """Median per-frame pipeline time and the non-feature share; anchor = bare SIFT + 2-NN match."""
    import cv2

    from surgapp_glenoid.consensus import consensus_ratio
    from surgapp_glenoid.experiment import render_frame, scene_world, target_model_for
    from surgapp_glenoid.pipeline import PoseConfig, PosePipeline
    from surgapp_glenoid.quality import QualityPredictor

    scene, cam, errors, T_wt, BatchSpec, _ = _setup()
    spec = BatchSpec(scene, cam, errors, ("SIFT-EPnP",), (), 1)
    sw = scene_world(scene)
    rng = np.random.default_rng(0)
    frames = [render_frame(sw, spec, np.array(v.T_world_cam), rng) for v in _views(T_wt, 6 if quick else 20)]
    model = target_model_for(scene.dataset, "SIFT")
    pipe = PosePipeline(model, PoseConfig.from_name("SIFT-EPnP"))
    _, _, K, dist = cam.arrays()
    r2 = np.random.default_rng(1)
    X = np.column_stack([r2.integers(10, 300, 400), r2.uniform(5, 40, 400), r2.uniform(0.5, 6, 400)])
    svm = QualityPredictor(f3_clip_px=6.0).fit(X, (X[:, 0] > 60).astype(int))
    totals, outside, anchor = [], [], []
    sift = cv2.SIFT_create(nfeatures=2000)
    bf = cv2.BFMatcher(cv2.NORM_L2)
    reps = 2 if quick else 4
    for img in frames * reps:
        t0 = time.perf_counter()
        est = pipe.estimate(img, K, dist)
        t1 = time.perf_counter()
        if est.ok:
            svm.predict_with_decision(est.factors[None, :])
        consensus_ratio([1] * 19 + [int(est.ok)])
        t2 = time.perf_counter()
        tm = est.timings
        feature = tm.get("detect", 0.0) + tm.get("match", 0.0)
        total = (t1 - t0) + (t2 - t1)
        totals.append(total)
        outside.append((total - feature) / total)
        a0 = time.perf_counter()
        kp, desc = sift.detectAndCompute(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY), None)
        if desc is not None:
            bf.knnMatch(desc, np.ascontiguousarray(model.descriptors), k=2)
        anchor.append(time.perf_counter() - a0)
    return {"frames": len(totals), "median_ms": 1000 * statistics.median(totals),
            "outside_share": statistics.median(outside), "anchor_median_ms": 1000 * statistics.median(anchor),
            "model_features": model.n_features}


def bench_cell(quick: bool, configurations: tuple[str, ...] = ("SIFT-EPnP",)) -> dict:
    """One dataset x configuration of the full protocol (294 x 20 frames) on the 2-worker process pool.

    With several ``configurations`` the units run them all on the same rendered images (as the
    protocol does: one render per frame, detection + matching once per detector) and the wall time
    is divided by their number: the cost per dataset x configuration inside the whole protocol."""
    from surgapp.session.sweep import SweepConfig, SweepRunner, Unit
    from surgapp_glenoid.experiment import sample_batch

    scene, cam, errors, T_wt, BatchSpec, _ = _setup()
    full_frames = 294 * 20
    if quick:
        views, frames = _views(T_wt, 8, seed=2), 5
    else:
        from surgapp_glenoid.experiment import View, as_tuple
        from surgapp_glenoid.workspace import SamplingGrid, positions
        views = [View(p.layer, p.row, p.col, as_tuple(T_wt @ p.T())) for p in positions(SamplingGrid())]
        frames = 20
    units = [Unit(f"cell/{i}", BatchSpec(scene, cam, errors, tuple(configurations), tuple(views[i:i + 4]), frames))
             for i in range(0, len(views), 4)]
    runner = SweepRunner(SweepConfig("process", 2))
    runner.run(sample_batch, units, 7)
    n = len(views) * frames
    startup = 0.0
    if quick:
        # a run's fixed cost (pool spawn, imports, world + model per worker) must not be scaled up with
        # the frames: measure it with one 1-frame unit per worker, extrapolate only the rest
        tiny = [Unit(f"start/{i}", BatchSpec(scene, cam, errors, tuple(configurations), (views[i],), 1))
                for i in range(2)]
        start = SweepRunner(SweepConfig("process", 2))
        start.run(sample_batch, tiny, 7)
        startup = min(start.wall_s, runner.wall_s)
    total = startup + (runner.wall_s - startup) * full_frames / n
    return {"frames_run": n, "wall_s": runner.wall_s, "extrapolated": quick, "startup_s": startup,
            "configurations": list(configurations), "full_protocol_cell_s": total / len(configurations)}


def bench_dask(quick: bool) -> dict:
    """The same units on a 1-worker and a 2-worker loopback LocalCluster, each warmed up first."""
    from distributed import Client, LocalCluster

    from surgapp.session.sweep import SweepConfig, SweepRunner, Unit, unit_seed
    from surgapp_glenoid.experiment import sample_batch

    scene, cam, errors, T_wt, BatchSpec, _ = _setup()
    views = _views(T_wt, 8 if quick else 16, seed=3)
    units = [Unit(f"dask/{i}", BatchSpec(scene, cam, errors, ("SIFT-EPnP",), (v,), 3)) for i, v in enumerate(views)]
    warm = BatchSpec(scene, cam, errors, ("SIFT-EPnP",), (views[0],), 1)
    out, cpu = {}, {}
    for n in (1, 2):
        with LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                          dashboard_address=None, silence_logs=40) as cluster, Client(cluster) as client:
            workers = list(client.scheduler_info()["workers"])
            client.gather([client.submit(sample_batch, warm, unit_seed(0, f"warm{w}"), workers=[w], pure=False)
                           for w in workers])
            runner = SweepRunner(SweepConfig("dask", scheduler=cluster.scheduler_address))
            before = client.run(_cpu_s)
            runner.run(sample_batch, units, 5)
            after = client.run(_cpu_s)
            out[n] = runner.wall_s
            cpu[n] = sum(after[w] - before[w] for w in after)
    # the workers' CPU seconds do not depend on what else runs on the machine: with as much work per
    # unit on 2 workers as on 1, an otherwise idle 2-core machine gives 2 * cpu1 / cpu2
    return {"units": len(units), "wall_1_s": out[1], "wall_2_s": out[2], "speedup": out[1] / out[2],
            "cpu_1_s": cpu[1], "cpu_2_s": cpu[2], "cpu_implied_speedup": 2 * cpu[1] / cpu[2]}


def _cpu_s() -> float:
    """CPU seconds of this (worker) process, all its threads (OpenCV, llvmpipe) included."""
    import resource
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="fewer frames; the protocol time is extrapolated")
    args = ap.parse_args()
    f = bench_frame(args.quick)
    print(f"{'measure':58s} {'ours':>12s} {'anchor/target':>22s}")
    print(f"{'SIFT 640x480 pipeline, median per frame (ms)':58s} {f['median_ms']:12.1f} "
          f"{'<= 100 target':>22s}")
    print(f"{'  bare OpenCV SIFT + 2-NN BF match, same frames (ms)':58s} {f['anchor_median_ms']:12.1f} "
          f"{'anchor':>22s}")
    print(f"{'share outside detect/describe/match (RANSAC, factors, SVM, R)':58s} {100 * f['outside_share']:11.2f}% "
          f"{'<= 5% target':>22s}")
    c = bench_cell(args.quick)
    label = "one dataset x configuration, 294 x 20 frames (min)" + (" [extrapolated]" if c["extrapolated"] else "")
    print(f"{label:58s} {c['full_protocol_cell_s'] / 60:12.1f} {'<= 10 target':>22s}")
    print(f"{'  measured: frames, wall (s) on 2 process workers, startup (s)':58s} {c['frames_run']:6d} "
          f"{c['wall_s']:5.1f} {c['startup_s']:5.1f}")
    from surgapp_glenoid.pipeline import CONFIGURATIONS
    c4 = bench_cell(args.quick, CONFIGURATIONS)
    label = "  the same, per configuration of all 4 run together" + (" [extr.]" if c4["extrapolated"] else "")
    print(f"{label:58s} {c4['full_protocol_cell_s'] / 60:12.1f} {'(shared render/detect)':>22s}")
    print(f"{'  measured: frames, wall (s), startup (s)':58s} {c4['frames_run']:6d} "
          f"{c4['wall_s']:5.1f} {c4['startup_s']:5.1f}")
    d = bench_dask(args.quick)
    print(f"{'Dask speed-up 1 -> 2 workers (loopback LocalCluster)':58s} {d['speedup']:11.2f}x "
          f"{'>= 1.8 target, 2.0 ideal':>22s}")
    print(f"{'  wall 1 worker / 2 workers (s), units':58s} {d['wall_1_s']:6.1f} {d['wall_2_s']:5.1f} {d['units']:3d}")
    print(f"{'  workers CPU s 1 / 2 workers; idle-machine speed-up 2*cpu1/cpu2':58s} {d['cpu_1_s']:6.1f} "
          f"{d['cpu_2_s']:5.1f} {d['cpu_implied_speedup']:5.2f}x")
    load = os.getloadavg()
    print(f"{'load average 1/5/15 min at the end (2 cores; > 2 means other work competed)':58s} "
          f"{load[0]:5.2f} {load[1]:5.2f} {load[2]:5.2f}")
    print(json.dumps({"frame": f, "cell": c, "cell_all_configurations": c4, "dask": d, "loadavg": load}))


if __name__ == "__main__":
    main()
