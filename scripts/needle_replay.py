"""Replay needle-sim frames through the needle_ar trackers offline and print the tracking shares and accuracy.

    python scripts/needle_replay.py --seed 3 --frames FOLDER [--methods ours,paper]

The first call renders the session's frames at that seed into FOLDER (NNNN.png, truth.json: per frame the
stamp, the needle's true pose in the camera frame and its visible share; calib.json: the camera's
calibration); later calls replay the stored frames (a folder that exists is read, never overwritten).  The
replay is the plugin's ``NeedleTracker`` and ``Evaluation`` built from the session's validated params, frame
by frame, without the recording, the hybrid tracking, the mesh aid and the experiments of ``surgapp run``:
it is how the needle_ar README's "offline" figures are re-run in ~10-20 s a seed instead of a 2-3 min run.
Its shares equal a run's to a frame or two (a decision that flips on 1e-16-level differences moves them).
"""

from __future__ import annotations

import argparse
import json
import sys
import tomllib
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SESSION = ROOT / "sessions" / "needle-sim.toml"


def render(seed: int, out: Path, session: dict) -> None:
    """The session's camera frames and the simulator's needle truth at ``seed`` into ``out`` (new)."""
    from surgapp.devices.factory import DeviceEnv, open_device
    from surgapp.frames import FrameRegistry
    from surgapp.results.fileio import atomic_write_text
    from surgapp.session.clock import SimClock
    from surgapp.sim.needle import needle_truth
    from surgapp.sim.world import SimWorld

    end = max(float(s["end_s"]) for s in session["params"]["sequences"])
    clock = SimClock()
    reg = FrameRegistry(clock=clock)
    world = SimWorld.from_config(session["sim"], seed=seed, frames=reg, clock=clock)
    env = DeviceEnv(frames=reg, clock=clock, seed=seed, world_factory=lambda: world)
    cam = open_device("camera", "camera", session["devices"]["camera"], env).open()
    out.mkdir(parents=True)
    rows = []
    try:
        for i in range(1_000_000):
            frame = cam.grab()
            if frame.stamp >= end:
                break
            T_wc = reg.lookup("world", cam.frame, stamp=frame.stamp)
            T_wn = reg.lookup("world", "needle", stamp=frame.stamp)
            gt = needle_truth(world, "needle", T_wc, cam.K_true, cam.dist_true, cam.size, T_world_needle=T_wn)
            if not cv2.imwrite(str(out / f"{i:04d}.png"), frame.image):
                raise OSError(f"could not write {out / f'{i:04d}.png'}")
            rows.append({"i": i, "stamp": frame.stamp, "T": gt.T_cam_needle.tolist(), "visible": gt.visible_fraction})
        atomic_write_text(out / "calib.json", json.dumps(cam.calibration.to_dict(), default=str))
        atomic_write_text(out / "truth.json", json.dumps(rows))
    finally:
        world.close()


def replay(frames: Path, session: dict, methods: list[str], dropped: list | None = None):
    """The plugin's trackers over the stored frames, graded by its ``Evaluation``; ``dropped`` (a list) gets
    (sequence, frame, why, centre mm, normal deg off) of each band pose the tracker dropped."""
    from surgapp.vision.calibration import calibration_from_dict
    from surgapp_needle_ar.ellipse import Lens
    from surgapp_needle_ar.evaluation import Evaluation
    from surgapp_needle_ar.plugin import NeedleARPlugin
    from surgapp_needle_ar.runner import needle_geometry, parse_sequences, thresholds
    from surgapp_needle_ar.tracking import NeedleTracker

    config = NeedleARPlugin().validate(session["params"])
    calib = calibration_from_dict(json.loads((frames / "calib.json").read_text()), str(frames / "calib.json"))
    lens = Lens(calib)
    size = tuple(int(v) for v in calib.size)
    truth = json.loads((frames / "truth.json").read_text())
    fps = 1.0 / float(np.median(np.diff([t["stamp"] for t in truth])))  # the camera's, as the run reads it
    ev = Evaluation()
    dropped = [] if dropped is None else dropped
    for method in methods:
        for seq in parse_sequences(config["sequences"]):
            tracker = NeedleTracker(method, lens, size, needle_geometry(config), thresholds(config),
                                    search_px=config["search_px"], margin_px=config["margin_px"],
                                    max_change=config["max_change"], lambda_ratio=config["lambda_ratio"],
                                    depth_range=tuple(v / 1000.0 for v in config["working_range_mm"]), fps=fps,
                                    ring_hue=tuple(config["ring_hue"]))
            for t in truth:
                if not seq.start_s <= t["stamp"] < seq.end_s:
                    continue
                image = cv2.imread(str(frames / f"{t['i']:04d}.png"))
                result = tracker.process(image, stamp=t["stamp"])
                gt = SimpleNamespace(T_cam_needle=np.array(t["T"]), visible_fraction=t["visible"])
                ev.add(sequence=seq.name, frame=t["i"], stamp=t["stamp"], method=method, result=result, truth=gt)
                c = result.choice
                if result.pose is None and c is not None and c.reason == "band, dropped":
                    err = ev.add(sequence="", frame=t["i"], stamp=t["stamp"], method="",
                                 result=SimpleNamespace(state="", ms=0.0, choice=c, pose=c.pose), truth=gt)
                    ev.rows.pop()
                    dropped.append((seq.name, t["i"], result.note, err["center_mm"], err["normal_deg"]))
    return ev, [s.name for s in parse_sequences(config["sequences"])]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed", type=int, required=True)
    ap.add_argument("--frames", type=Path, required=True, help="folder of rendered frames (rendered when absent)")
    ap.add_argument("--methods", default="ours,paper")
    args = ap.parse_args(argv)
    sys.path.append(str(ROOT / "plugins"))  # when not installed; PYTHONPATH=DIR replays another copy of the plugin
    session = tomllib.loads(SESSION.read_text())
    if not (args.frames / "truth.json").exists():
        if args.frames.exists():
            print(f"{args.frames}: exists without truth.json; give a new folder or a rendered one", file=sys.stderr)
            return 2
        render(args.seed, args.frames, session)
    dropped: list = []
    ev, sequences = replay(args.frames, session, args.methods.split(","), dropped)
    keys = ("tracked_pct", "discarded_pct", "init_pct", "not_visible_pct", "tracked_visible_pct",
            "tracked_visible_no_band_pct", "measured_visible_pct", "predicted_pct", "edge_on_visible_pct",
            "band_visible_pct")
    print("| seed | sequence | method | " + " | ".join(keys) + " | median centre mm | median normal deg | wrong % |")
    print("|---" * (len(keys) + 6) + "|")
    for seq in sequences:
        for m in args.methods.split(","):
            tk, ac = ev.tracking(m, seq), ev.accuracy(m, seq, split=False)
            print(f"| {args.seed} | {seq} | {m} | " + " | ".join(f"{tk[k]:.1f}" for k in keys)
                  + f" | {ac['median_center_mm']:.3f} | {ac['median_normal_deg']:.2f} | {ac['wrong_normal_pct']:.1f} |")
    for m in args.methods.split(","):
        a = ev.accuracy(m)
        parts = [f"{k} n={a[k]['frames']} {a[k]['median_center_mm']:.3f} mm {a[k]['median_normal_deg']:.2f} deg"
                 for k in ("measured", "predicted", "edge_on", "no_band")]
        print(f"{m}: all {a['median_center_mm']:.3f} mm / {a['median_normal_deg']:.2f} deg / "
              f"{a['wrong_normal_pct']:.1f} % wrong; " + "; ".join(parts))
        b = a["band"]
        print(f"{m}: band poses n={b['frames']}: centre median / p90 / max {b['median_center_mm']:.2f} / "
              f"{b['p90_center_mm']:.2f} / {b['max_center_mm']:.2f} mm, normal {b['median_normal_deg']:.2f} / "
              f"{b['p90_normal_deg']:.2f} / {b['max_normal_deg']:.2f} deg, {b['wrong_normal_pct']:.1f} % wrong")
    if dropped:
        print(f"band poses dropped ({len(dropped)}): sequence frame: why (their centre mm / normal deg off)")
        for seq, i, note, c, n in dropped:
            print(f"  {seq} {i}: {note} ({c:.1f} mm / {n:.1f} deg)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
