"""Soak benchmark: run a live session for N minutes (or frames), sample the process's RSS, and print the memory
growth per 1,000 frames and per hour at 30 Hz beside the frame rate reached.

    python bench/soak.py [--session markers-sim] [--minutes 10] [--frames N] [--no-record] [--json PATH]

The session runs in this process exactly as ``surgapp run`` runs it (recording, registry, visuals); the
first 10 % of the frames are warm-up (caches, JIT-compiled shaders, rerun's first batches) and not counted.
Target: <= 50 MiB per hour at 30 Hz.  The anchor is the same session with its images not logged
(``params.record_every`` set past the run's length; poses, scalars and events are still recorded), so a
growth that only the first has comes from logging images.
"""

from __future__ import annotations

import argparse
import json
import os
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
        self.samples: list[tuple[int, float, float]] = []  # frame, seconds, RSS MiB
        self._t0 = time.monotonic()
        self._lock = threading.Lock()

    def total(self, n: int) -> None:
        pass

    def advance(self, k: int = 1) -> None:
        with self._lock:
            self.frames += k
            if self.frames % 25 == 0:
                self.samples.append((self.frames, time.monotonic() - self._t0, _rss_mib()))

    def message(self, text: str) -> None:
        pass


def _rss_mib() -> float:
    with open(f"/proc/{os.getpid()}/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def soak(session: str, frames: int, minutes: float, record: bool) -> dict:
    """Run ``session`` for ``frames`` (0: as many as fit in ``minutes``); return the figures."""
    from surgapp.session import load_session, run_session
    n = frames if frames > 0 else 10**7
    overrides = [f"params.max_frames={n}"] + ([] if record else [f"params.record_every={10**9}"])
    cfg = load_session(session, overrides)
    counter = _Counter()
    deadline = time.monotonic() + minutes * 60 if frames <= 0 else float("inf")
    out = Path(tempfile.mkdtemp(prefix="surgapp-soak-")) / "run"
    outcome = run_session(cfg, out=out, progress=counter, cancel_check=lambda: time.monotonic() > deadline)
    s = np.array(counter.samples)
    if len(s) < 8:
        raise SystemExit(f"only {counter.frames} frames ran ({outcome.status}: {outcome.error}); run longer")
    warm = s[s[:, 0] >= 0.1 * s[-1, 0]]
    slope_per_frame = np.polyfit(warm[:, 0], warm[:, 2], 1)[0]  # MiB per frame, least squares over the run
    fps = (warm[-1, 0] - warm[0, 0]) / max(warm[-1, 1] - warm[0, 1], 1e-9)
    return {"session": session, "record": record, "frames": int(counter.frames), "fps": float(fps),
            "rss_start_mib": float(warm[0, 2]), "rss_end_mib": float(s[-1, 2]),
            "growth_mib_per_1000_frames": float(slope_per_frame * 1000),
            "growth_mib_per_hour_at_30hz": float(slope_per_frame * 30 * 3600),
            "status": outcome.status, "run_dir": str(outcome.run_dir)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--session", default="markers-sim")
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--frames", type=int, default=0, help="run this many frames instead of --minutes")
    ap.add_argument("--no-record", action="store_true", help="measure the anchor only: images not logged")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    rows = {}
    for record in ([False] if args.no_record else [True, False]):
        rows["ours" if record else "no_images"] = r = soak(args.session, args.frames, args.minutes, record)
        print(f"{'images logged' if record else 'no images':>13}: {r['frames']} frames at {r['fps']:.1f} fps, "
              f"RSS {r['rss_start_mib']:.0f} -> {r['rss_end_mib']:.0f} MiB: "
              f"{r['growth_mib_per_1000_frames']:+.1f} MiB / 1000 frames = "
              f"{r['growth_mib_per_hour_at_30hz']:+.0f} MiB / hour at 30 Hz (target <= {TARGET_MIB_PER_HOUR:.0f})",
              flush=True)
    print(f"load average: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
