"""A rich progress bar implementing ``surgapp.plugin.context.Progress`` for ``surgapp run`` in a terminal."""

from __future__ import annotations

import threading
from typing import Any

from rich.console import Console
from rich.progress import (BarColumn, MofNCompleteColumn, Progress, SpinnerColumn, TextColumn,
                           TimeElapsedColumn, TimeRemainingColumn)


class RichProgress:
    """total / advance / message drawn as one bar; use as a context manager around the run."""

    def __init__(self, title: str = "", console: Console | None = None) -> None:
        self._bar = Progress(SpinnerColumn(), TextColumn("[bold]{task.fields[title]}"), BarColumn(),
                             MofNCompleteColumn(), TimeElapsedColumn(), TextColumn("eta"), TimeRemainingColumn(),
                             TextColumn("{task.description}"), console=console or Console(stderr=True),
                             transient=False)
        self._task = self._bar.add_task("", total=None, title=title)
        self._lock = threading.Lock()

    def total(self, n: int) -> None:
        """Start a phase of ``n`` units (the count restarts at 0, as in the GUI's bar)."""
        with self._lock:
            self._bar.reset(self._task, total=max(0, int(n)))

    def advance(self, k: int = 1) -> None:
        with self._lock:
            self._bar.advance(self._task, k)

    def message(self, text: str) -> None:
        with self._lock:
            self._bar.update(self._task, description=str(text)[:80])

    def __enter__(self) -> "RichProgress":
        self._bar.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self._bar.stop()
