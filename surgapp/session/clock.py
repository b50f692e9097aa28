"""Session clocks: the host's monotonic clock for real devices, a manually advanced one for simulation."""

from __future__ import annotations

import threading
import time


class SimClock:
    """Simulated time in seconds; the SimWorld advances it as it steps and renders.  Callable like ``time.monotonic``."""

    def __init__(self, start: float = 0.0) -> None:
        self._t = float(start)
        self._lock = threading.Lock()

    def __call__(self) -> float:
        with self._lock:
            return self._t

    def advance(self, dt: float) -> float:
        if dt < 0:
            raise ValueError(f"time cannot go backwards (dt={dt})")
        with self._lock:
            self._t += dt
            return self._t


class SessionClock:
    """The host's monotonic clock, in seconds since the run started (the registry and device stamps)."""

    def __init__(self) -> None:
        self._t0 = time.monotonic()

    def __call__(self) -> float:
        return time.monotonic() - self._t0


def host_clock() -> float:
    """The host's monotonic clock (s), the default for real devices."""
    return time.monotonic()
