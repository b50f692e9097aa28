"""Soak benchmark: run a live session for N minutes (or frames), sample the process's RSS, and print the memory
growth per 1,000 frames and per hour at 30 Hz beside the frame rate reached.

    python bench/soak.py [--session markers-sim] [--minutes 10] [--frames N] [--warmup 1000] [--no-images]
                         [--only ours|anchor] [--set KEY=VALUE ...] [--json PATH]

The session runs in this process exactly as ``surgapp run`` runs it (recording, registry, visuals).  The
first ``--warmup`` frames (default 1000) are not counted: the registry keeps 10 s of samples per dynamic edge
and compacts its lists at twice that, so at 30 Hz of session time its memory only reaches its steady saw-tooth
after ~600 frames (caches, shaders and rerun's first batches settle sooner).  The growth is the Theil-Sen
slope of RSS over the frames after that (robust to samples taken while a frame's buffers were in flight),
printed with the slope of the second half alone (a slope only the first half carries is the warm-up's tail)
and split by who holds it: glibc malloc's blocks in use, glibc's free-but-held heap, and the rest (Python's
object arenas, rerun's and pyarrow's mimalloc).  Target: <= 50 MiB per hour at 30 Hz (0.46 MiB per 1,000
frames).

The anchor is the same session recorded with rerun's default file sink, which writes a footer: a manifest of
every chunk that the sink keeps in memory until the file closes.  That manifest was most of the growth issue
20 §4 found (markers-sim +58 MiB per 1,000 frames with no image logged, +81 with images), so surgapp's
recorder streams without it (surgapp/recording.py).  What was left came with logging the annotated images:
glibc's malloc raised its mmap threshold and served frame-sized buffers from a fragmenting heap (probes over
1,300 frames: +4.7 MiB per 1,000 frames with images, +0.1 with everything but the image log, +0.6 with the
threshold held), so a run holds the threshold (surgapp/session/heap.py).  The markers evaluation's per-frame
Python floats (~0.6 MiB per 1,000 frames) became running means.  Then (2026-12-17, load ~6, ``--frames 1800``,
warm-up 600): ours +1.1 MiB per 1,000 frames at 10.6 fps, the anchor +18.0 at 12.2 fps (the footer grows per
chunk, i.e. per flush tick: per frame it is smaller at a higher frame rate).  Probes after that found no live
holder left: Python's objects stay flat (tests/core/test_recording_bounded.py), glibc's blocks in use grow
+0.05 to +0.19, the session with its recording knocked out +0.2 to +0.3; what grows is allocators keeping freed
pages, mostly outside glibc: rerun alone logging markers-sim's rows at 10 Hz grew +0.29 (second half +0.40)
with mimalloc's default purge delay and -0.05 (0.00) with ``MIMALLOC_PURGE_DELAY=0``, its committed memory
peaking at 14.5 MiB over 5,000 frames (a bound, not a rate).  So surgapp imports rerun with
``MIMALLOC_PURGE_DELAY=0`` (surgapp/recording.py; ~0.4 ms more CPU per frame in rerun's threads).  Measured
2026-12-17 17:09-17:26, load 6-10 (other runs), ``--frames 2500 --only ours``: before +0.72 MiB per 1,000 frames
(second half +0.38) at 7.0 fps, of which glibc in use +0.05, glibc free but held +0.13, outside glibc +0.53;
with the purge delay 0 +0.33 (second half +0.11) at 8.3 fps, outside glibc +0.17; rerun at load 2-5 +0.53
(second half +0.53) at 12.3 fps, outside glibc +0.06 but glibc free but held +0.43 (JPEG-sized buffers under
the 128 KiB threshold fragmenting the heap); with the threshold at 32 KiB (surgapp/session/heap.py) +0.16
(second half +0.29) at 11.6 fps, glibc free -0.11: the target met in that run, one run each; fits over 1,500
frames scatter by about +-0.3, so an hour's figure needs ``--minutes 60``.  ``--no-images`` runs both with no image
logged (``params.record_every`` past the run's length: poses, scalars, visuals and events are still recorded).
"""

from __future__ import annotations

import argparse
import ctypes
import os
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

TARGET_MIB_PER_HOUR = 50.0


class _Counter:
    """A Progress that counts frames (ctx.frames_of advances it once per frame) and samples RSS per frame."""

    def __init__(self) -> None:
        self.frames = 0
        # frame, seconds, RSS MiB, glibc malloc in use MiB, glibc free (held, not returned) MiB
        self.samples: list[tuple[int, float, float, float, float]] = []
        self._t0 = time.monotonic()
        self._lock = threading.Lock()

    def total(self, n: int) -> None:
        pass

    def advance(self, k: int = 1) -> None:
        with self._lock:
            self.frames += k
            if self.frames % 25 == 0:
                self.samples.append((self.frames, time.monotonic() - self._t0, _rss_mib(), *_glibc_mib()))

    def message(self, text: str) -> None:
        pass


def _rss_mib() -> float:
    with open(f"/proc/{os.getpid()}/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


class _MallInfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks",
                                                     "fsmblks", "uordblks", "fordblks", "keepcost")]


def _glibc_mib() -> tuple[float, float]:
    """glibc malloc's bytes in use (heap + mmap-ed blocks) and bytes free inside its heaps (MiB); NaN without
    glibc.  RSS minus both is what other allocators hold: Python's object arenas, rerun's and pyarrow's mimalloc."""
    try:
        mallinfo2 = ctypes.CDLL(None).mallinfo2
    except (OSError, AttributeError):
        return float("nan"), float("nan")
    mallinfo2.restype = _MallInfo2
    m = mallinfo2()
    return (m.uordblks + m.hblkhd) / 2**20, m.fordblks / 2**20


def soak(session: str, frames: int, minutes: float, images: bool, footer: bool, sets: list[str],
         warmup: int = 1000) -> dict:
    """Run ``session`` for ``frames`` (0: as many as fit in ``minutes``); return the figures.  ``footer``: record
    as rerun's default file sink does (the anchor), not as surgapp's recorder does."""
    from scipy.stats import theilslopes

    from surgapp.recording import rr  # rerun as surgapp imports it (its no-footer warning kept quiet)
    from surgapp.session import load_session, run_session
    n = frames if frames > 0 else 10**7
    overrides = [f"params.max_frames={n}", *sets] + ([] if images else [f"params.record_every={10**9}"])
    cfg = load_session(session, overrides)
    counter = _Counter()
    deadline = time.monotonic() + minutes * 60 if frames <= 0 else float("inf")
    out = Path(tempfile.mkdtemp(prefix="surgapp-soak-")) / "run"
    save = rr.RecordingStream.save
    if footer:
        rr.RecordingStream.save = lambda self, path, *a, write_footer=True, **k: save(self, path, *a, **k)
    try:
        outcome = run_session(cfg, out=out, progress=counter, cancel_check=lambda: time.monotonic() > deadline)
    finally:
        rr.RecordingStream.save = save
        shutil.rmtree(out.parent, ignore_errors=True)
    s = np.array(counter.samples)
    if len(s) < 8:
        raise SystemExit(f"only {counter.frames} frames ran ({outcome.status}: {outcome.error}); run longer")
    warm = s[s[:, 0] >= warmup]
    if len(warm) < 8:
        raise SystemExit(f"only {counter.frames} frames ran, {warmup} of them warm-up; run longer")
    # MiB per frame: Theil-Sen (median of pairwise slopes), which a sample taken while a frame's buffers were in
    # flight (a transient +5 MiB) does not tilt as it tilts least squares
    slope_per_frame = float(theilslopes(warm[:, 2], warm[:, 0])[0])
    # the second half alone: a slope that only the first half carries is the warm-up's tail, not growth
    late = warm[len(warm) // 2:]
    late_per_frame = float(theilslopes(late[:, 2], late[:, 0])[0])
    fps = (warm[-1, 0] - warm[0, 0]) / max(warm[-1, 1] - warm[0, 1], 1e-9)
    # where the growth is: glibc's live blocks, glibc's free-but-held heap (fragmentation), everything else
    glibc_used, glibc_free = (float(theilslopes(warm[:, k], warm[:, 0])[0]) * 1000 for k in (3, 4))
    other = slope_per_frame * 1000 - glibc_used - glibc_free
    return {"session": session, "images_logged": images, "rerun_footer": footer, "frames": int(counter.frames),
            "fps": float(fps),
            "rss_start_mib": float(warm[0, 2]), "rss_end_mib": float(s[-1, 2]),
            "growth_mib_per_1000_frames": float(slope_per_frame * 1000),
            "growth_mib_per_hour_at_30hz": float(slope_per_frame * 30 * 3600),
            "growth_second_half_mib_per_1000_frames": float(late_per_frame * 1000),
            "growth_of_mib_per_1000_frames": {"glibc_in_use": glibc_used, "glibc_free_held": glibc_free,
                                              "outside_glibc": other},
            "status": outcome.status}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--session", default="markers-sim")
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--frames", type=int, default=0, help="run this many frames instead of --minutes")
    ap.add_argument("--warmup", type=int, default=1000, help="frames not counted at the start (default 1000)")
    ap.add_argument("--no-images", action="store_true", help="log no camera image (poses, scalars, visuals only)")
    ap.add_argument("--only", choices=("ours", "anchor"), help="run one of the two (e.g. each in its own process)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a session override as for `surgapp run --set` (e.g. a longer needle-sim sequence)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    images = not args.no_images
    rows = {}
    for footer in {"ours": [False], "anchor": [True]}.get(args.only, [False, True]):
        rows["anchor_rerun_footer" if footer else "ours"] = r = soak(args.session, args.frames, args.minutes,
                                                                     images, footer, args.set, args.warmup)
        what = "rerun default (footer)" if footer else "ours (no footer)"
        print(f"{what:>22}, {'images logged' if images else 'no images'}: {r['frames']} frames at {r['fps']:.1f} fps, "
              f"RSS {r['rss_start_mib']:.0f} -> {r['rss_end_mib']:.0f} MiB: "
              f"{r['growth_mib_per_1000_frames']:+.2f} MiB / 1000 frames "
              f"(second half {r['growth_second_half_mib_per_1000_frames']:+.2f}) = "
              f"{r['growth_mib_per_hour_at_30hz']:+.0f} MiB / hour at 30 Hz (target <= {TARGET_MIB_PER_HOUR:.0f}: "
              f"{'met' if r['growth_mib_per_hour_at_30hz'] <= TARGET_MIB_PER_HOUR else 'not met'})",
              flush=True)
        parts = r["growth_of_mib_per_1000_frames"]
        print(f"{'':>22}  of which glibc malloc in use {parts['glibc_in_use']:+.2f}, glibc free but held "
              f"{parts['glibc_free_held']:+.2f}, outside glibc (Python arenas, rerun / pyarrow mimalloc) "
              f"{parts['outside_glibc']:+.2f}", flush=True)
    print(f"load average: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    if args.json:
        from surgapp.results.fileio import atomic_write_json
        atomic_write_json(args.json, rows, overwrite=True)  # atomic; an earlier file is kept as .bak
    return 0


if __name__ == "__main__":
    sys.exit(main())
