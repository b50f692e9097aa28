"""Running a session off the GUI thread.

The run executes on a plain worker thread.  It never touches a widget: progress, the registry and the
visual sink are shared data that the window reads, and the end of the run reaches the GUI thread as a
queued Qt signal.  Frames rendered in the run's worker processes reach the sink through a
``surgapp.session.preview.PreviewServer``.
"""

from __future__ import annotations

import sys
import threading
import traceback
from typing import Any

from PySide6.QtCore import QObject, Signal

#: seconds a thread holds the GIL before handing it to a waiting one (Python's default is 5 ms): the
#: view's threads take it a dozen times a frame from a plugin that computes in Python
SWITCH_INTERVAL_S = 0.001


class GuiProgress:
    """A thread-safe Progress (surgapp.plugin.context.Progress) the GUI polls."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._total = 0
        self._done = 0
        self._message = ""

    def total(self, n: int) -> None:
        with self._lock:
            self._total, self._done = max(0, int(n)), 0

    def advance(self, k: int = 1) -> None:
        with self._lock:
            self._done += int(k)

    def message(self, text: str) -> None:
        with self._lock:
            self._message = str(text)

    def state(self) -> tuple[int, int, str]:
        with self._lock:
            return self._total, self._done, self._message


class RunWorker(QObject):
    """Runs one session on a worker thread; ``finished(outcome)`` or ``crashed(message, traceback)``."""

    finished = Signal(object)
    crashed = Signal(str, str)
    context_ready = Signal(object)

    def __init__(self, cfg: Any, *, catalog: Any = None, visuals: Any = None, out: Any = None) -> None:
        super().__init__()
        from surgapp.plugin.visuals import VisualSink
        self.cfg = cfg
        self.catalog = catalog
        self.visuals = visuals if visuals is not None else VisualSink()
        self.out = out
        self.progress = GuiProgress()
        self.cancel_event = threading.Event()
        self.frames: Any = None
        self.ctx: Any = None
        self._thread = threading.Thread(target=self._run, name=f"surgapp-run-{cfg.name}", daemon=True)

    def start(self) -> None:
        sys.setswitchinterval(min(sys.getswitchinterval(), SWITCH_INTERVAL_S))
        self._thread.start()

    def cancel(self) -> None:
        self.cancel_event.set()

    def is_running(self) -> bool:
        return self._thread.is_alive()

    def join(self, timeout: float | None = None) -> None:
        self._thread.join(timeout)

    def _on_context(self, ctx: Any) -> None:
        self.ctx = ctx
        self.frames = ctx.frames
        self.context_ready.emit(ctx)

    def _now(self) -> float:
        """The run's registry clock (the stamps the AR view measures its latency against)."""
        return self.frames.now() if self.frames is not None else 0.0

    def _run(self) -> None:
        from surgapp.session.preview import PreviewServer
        from surgapp.session.runner import run_session
        try:
            # worker processes the plugin spawns send a few frames a second to the AR view
            with PreviewServer(self.visuals, clock=self._now):
                outcome = run_session(self.cfg, out=self.out, progress=self.progress,
                                      cancel_check=self.cancel_event.is_set, visuals=self.visuals,
                                      catalog=self.catalog, on_context=self._on_context)
        except Exception as exc:  # noqa: BLE001 - ConfigError before the run folder exists, or a runner bug
            from surgapp.errors import SurgappError
            tb = "" if isinstance(exc, SurgappError) else traceback.format_exc()
            self.crashed.emit(str(exc) if isinstance(exc, SurgappError) else f"{type(exc).__name__}: {exc}", tb)
            return
        self.finished.emit(outcome)
