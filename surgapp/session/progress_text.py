"""Progress as text lines: what a long batch run (nohup, CI, a cluster job) shows in run.log or a log file.

A rich bar needs a terminal; an hours-long protocol started without one would otherwise say nothing
until it ends.  ``TextProgress`` forwards every call to an inner Progress (the bar, the GUI, nothing)
and writes a line such as ``sampling 1470 positions: 84/210 (40%), 12m03s elapsed, eta 18m05s`` when a
phase starts, its message changes, and then at most every ``interval_s`` or each ``step`` of the phase.
"""

from __future__ import annotations

import threading
import time
from typing import Callable

from surgapp.plugin.context import NullProgress, Progress


class TextProgress:
    """A Progress that also emits rate-limited text lines through ``emit``."""

    def __init__(self, emit: Callable[[str], None], inner: Progress | None = None, *, interval_s: float = 60.0,
                 step: float = 0.1, clock: Callable[[], float] = time.monotonic) -> None:
        self._emit, self._inner = emit, inner or NullProgress()
        self._interval, self._step, self._clock = float(interval_s), float(step), clock
        self._lock = threading.Lock()
        self._total = 0
        self._done = 0
        self._text = ""
        self._t0 = self._last_t = clock()
        self._last_share = 0.0

    def total(self, n: int) -> None:
        self._inner.total(n)
        with self._lock:
            self._total, self._done = max(0, int(n)), 0
            self._t0 = self._last_t = self._clock()
            self._last_share = 0.0
            self._emit(self._line())

    def advance(self, k: int = 1) -> None:
        self._inner.advance(k)
        with self._lock:
            self._done += k
            now = self._clock()
            share = self._done / self._total if self._total else 0.0
            finished = bool(self._total) and self._done >= self._total
            if finished or now - self._last_t >= self._interval or share - self._last_share >= self._step:
                self._last_t, self._last_share = now, share
                self._emit(self._line())

    def message(self, text: str) -> None:
        self._inner.message(text)
        with self._lock:
            if str(text) != self._text:
                self._text = str(text)
                self._emit(self._line())

    def _line(self) -> str:
        head = self._text or "working"
        if not self._total:
            return head
        elapsed = self._clock() - self._t0
        line = f"{head}: {self._done}/{self._total} ({100.0 * self._done / self._total:.0f}%), {_hms(elapsed)} elapsed"
        if 0 < self._done < self._total:
            line += f", eta {_hms(elapsed * (self._total - self._done) / self._done)}"
        return line


def _hms(seconds: float) -> str:
    s = int(round(seconds))
    h, rem = divmod(s, 3600)
    m, s = divmod(rem, 60)
    return f"{h}h{m:02d}m{s:02d}s" if h else f"{m}m{s:02d}s"
