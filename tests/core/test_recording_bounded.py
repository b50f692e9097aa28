"""A long live run's per-frame path keeps bounded Python state: registry history, the recorder's mirrors of the
registry and the visuals, the recorder's own bookkeeping (issue 20 \u00a74: flat memory over an hour).

bench/soak.py measures the whole process over thousands of frames; this checks the Python side cheaply: the
number of Python objects (``sys.getallocatedblocks``, which counts those made before the check too) after each
of several windows of a frame loop that publishes dynamic poses, replaces visuals (a marker that comes and goes)
and logs an image, points and scalars.  Each window is a whole number of the registry's compaction periods, so
its history is at the same point of its saw-tooth at every window's end."""

import gc
import sys

import numpy as np

from surgapp.frames import FrameRegistry
from surgapp.plugin.visuals import Mesh, Status, Text, VisualSink
from surgapp.recording import Recorder
from surgapp.session.clock import SimClock

FPS = 30
HISTORY_S = 1.0  # 30 samples per edge; the registry compacts an edge's list every 65 samples (at > 64 dropped)
WINDOW = 130     # frames: two compaction periods


def _frame_loop(rec: Recorder, frames: FrameRegistry, sink: VisualSink, clock: SimClock, n: int,
                rng: np.random.Generator, image: np.ndarray) -> None:
    T = np.eye(4)
    K = np.array([[60.0, 0, 32], [0, 60.0, 24], [0, 0, 1]])
    for _ in range(n):
        clock.advance(1 / FPS)
        i, t = (rec.frame + 1) if rec.frame is not None else 0, clock()
        rec.set_frame(i)
        rec.set_time(t)
        for child in ("tag23", "tag27", "board"):
            T[:3, 3] = rng.normal(size=3) * 0.01
            frames.set("world", child, T, stamp=t, source="sim")
        for child in ("marker_23", "marker_27"):
            T[:3, 3] = rng.normal(size=3) * 0.01 + (0, 0, 0.3)
            frames.set("camera", child, T, stamp=t, source="markers")
        shown = ["marker_23", "marker_27"] + (["marker_31"] if i % 5 < 3 else [])
        items = [Mesh(key=f"markers/{m}", frame=m, primitive="axes", size=(0.04,)) for m in shown]
        items += [Text(key="markers/text", text=f"frame {i}: {len(shown)} markers"),
                  Status(key="markers/status", title="markers", fields={"frame": i, "markers": len(shown)})]
        sink.replace("markers/", items)
        rec.log_image("markers/camera", image, K=K)
        rec.log_points2d("markers/camera/corners", rng.uniform(0, 48, size=(4 * len(shown), 2)))
        rec.log_scalar("markers/stats/detected", float(len(shown)))


def _objects_after(rec: Recorder) -> int:
    rec.flush()  # rows rerun still batches hold their Python arrays
    gc.collect()
    return sys.getallocatedblocks()


def test_a_long_frame_loop_keeps_bounded_python_state(tmp_path):
    clock = SimClock()
    frames = FrameRegistry(history=HISTORY_S, clock=clock)
    frames.set("world", "camera", np.eye(4), static=True)
    sink = VisualSink()
    rng = np.random.default_rng(20)
    image = rng.integers(0, 255, size=(48, 64, 3), dtype=np.uint8)
    with Recorder(tmp_path / "r.rrd") as rec:
        rec.mirror(frames)
        rec.mirror_visuals(sink)
        _frame_loop(rec, frames, sink, clock, 8 * WINDOW, rng, image)  # history compacted, caches settled
        counts = []
        for _ in range(5):
            _frame_loop(rec, frames, sink, clock, WINDOW, rng, image)
            counts.append(_objects_after(rec))
    # the first count's own flush allocates once (~+100 by the second count), so the windows are counted from the
    # second; rerun's log path then adds ~20-60 blocks a window at a slowing rate (measured +111 to +174 over
    # three); a holder of one object per frame (a float appended to a list, as the markers evaluation had) adds
    # 130 a window on top (measured +676 over three with one float a frame held in FrameRegistry.set)
    counts = counts[1:]
    growth = max(counts) - counts[0]
    assert growth < 3 * WINDOW, f"Python objects after each {WINDOW}-frame window: {counts} (+{growth})"
