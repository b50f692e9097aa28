"""Dock panels: the live frame tree, results (metrics + embedded matplotlib plots), log, recent runs."""

from __future__ import annotations

import collections
import logging
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
from PySide6.QtCore import Qt, Signal
from PySide6.QtGui import QBrush, QColor, QFont
from PySide6.QtWidgets import (QAbstractItemView, QHeaderView, QLabel, QListWidget, QListWidgetItem,
                               QPlainTextEdit, QTableWidget, QTableWidgetItem, QTabWidget, QTreeWidget,
                               QTreeWidgetItem, QVBoxLayout, QWidget)

STALE_AFTER_S = 1.0


def format_age(age: float | None) -> str:
    if age is None:
        return ""
    if age < 1.0:
        return f"{age * 1000:.0f} ms"
    if age < 120:
        return f"{age:.1f} s"
    return f"{age / 60:.0f} min"


class FramesPanel(QTreeWidget):
    """The registry as a tree (parent -> child) with each edge's source and age; stale dynamic edges in amber."""

    def __init__(self, parent: QWidget | None = None, stale_after: float = STALE_AFTER_S) -> None:
        super().__init__(parent)
        self.stale_after = stale_after
        self.setColumnCount(3)
        self.setHeaderLabels(["frame", "source", "age"])
        self.setAlternatingRowColors(True)
        self.setUniformRowHeights(True)
        self.header().setSectionResizeMode(0, QHeaderView.ResizeMode.Stretch)
        self.header().setStretchLastSection(False)
        self.setColumnWidth(1, 110)
        self.setColumnWidth(2, 70)
        self._items: dict[str, QTreeWidgetItem] = {}
        self.stale: set[str] = set()

    def refresh(self, frames: Any) -> None:
        """Rebuild or update rows from ``frames.edges()``; ages against the registry's clock."""
        if frames is None:
            return
        edges = list(frames.edges())
        clock = getattr(frames, "clock", None) or time.monotonic
        now = clock()
        by_child = {e.child: e for e in edges}
        names = {e.parent for e in edges} | set(by_child)
        structure = {n: (by_child[n].parent if n in by_child else None) for n in names}
        if structure != {k: v for k, v in self._structure().items()}:
            self._rebuild(structure)
        self.stale = set()
        for name, item in self._items.items():
            e = by_child.get(name)
            if e is None:
                item.setText(1, "root")
                item.setText(2, "")
                continue
            age = None if e.stamp is None else max(0.0, now - e.stamp)
            stale = not e.static and age is not None and age > self.stale_after
            item.setText(1, (e.source or "?") + (" (static)" if e.static else ""))
            item.setText(2, "static" if e.static else format_age(age))
            color = QColor("#ffb347") if stale else QColor("#d8dee9")
            for c in range(3):
                item.setForeground(c, QBrush(color))
            item.setToolTip(0, f"T_{e.parent}_{name}" + ("  — STALE: not updated for "
                                                         f"{format_age(age)}" if stale else ""))
            if stale:
                self.stale.add(name)

    def _structure(self) -> dict[str, str | None]:
        return {n: (it.parent().text(0) if it.parent() else None) for n, it in self._items.items()}

    def _rebuild(self, structure: dict[str, str | None]) -> None:
        self.clear()
        self._items = {}
        children: dict[str | None, list[str]] = collections.defaultdict(list)
        for n, p in structure.items():
            children[p].append(n)

        def add(name: str, parent_item: QTreeWidgetItem | None) -> None:
            item = QTreeWidgetItem([name, "", ""])
            if parent_item is None:
                self.addTopLevelItem(item)
            else:
                parent_item.addChild(item)
            self._items[name] = item
            for c in sorted(children.get(name, [])):
                add(c, item)

        for root in sorted(children.get(None, [])):
            add(root, None)
        self.expandAll()


class MetricsTable(QTableWidget):
    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(0, 2, parent)
        self.setHorizontalHeaderLabels(["metric", "value"])
        self.horizontalHeader().setSectionResizeMode(0, QHeaderView.ResizeMode.Stretch)
        self.horizontalHeader().setSectionResizeMode(1, QHeaderView.ResizeMode.ResizeToContents)
        self.verticalHeader().setVisible(False)
        self.setEditTriggers(QAbstractItemView.EditTrigger.NoEditTriggers)
        self.setAlternatingRowColors(True)

    def show_metrics(self, metrics: dict) -> None:
        self.setRowCount(0)
        for k, v in metrics.items():
            r = self.rowCount()
            self.insertRow(r)
            self.setItem(r, 0, QTableWidgetItem(str(k)))
            text = f"{v:.6g}" if isinstance(v, float) else str(v)
            item = QTableWidgetItem(text)
            item.setTextAlignment(Qt.AlignmentFlag.AlignRight | Qt.AlignmentFlag.AlignVCenter)
            f = QFont(item.font())
            f.setBold(True)
            item.setFont(f)
            self.setItem(r, 1, item)


def _figure_canvas(parent: QWidget | None = None):
    from matplotlib.backends.backend_qtagg import FigureCanvasQTAgg, NavigationToolbar2QT
    from matplotlib.figure import Figure
    fig = Figure(figsize=(5, 3), facecolor="#1b1f24")
    canvas = FigureCanvasQTAgg(fig)
    box = QWidget(parent)
    lay = QVBoxLayout(box)
    lay.setContentsMargins(0, 0, 0, 0)
    lay.addWidget(NavigationToolbar2QT(canvas, box))
    lay.addWidget(canvas)
    return box, fig, canvas


def numeric_series(data: dict, min_len: int = 2, limit: int = 6, depth: int = 3) -> dict[str, np.ndarray]:
    """1D numeric lists in the results (nested tables searched, keys dotted), plotted as series."""
    out: dict[str, np.ndarray] = {}

    def walk(d: dict, prefix: str, level: int) -> None:
        for k, v in d.items():
            if len(out) >= limit:
                return
            key = f"{prefix}{k}"
            if isinstance(v, dict) and level < depth:
                walk(v, key + ".", level + 1)
            elif isinstance(v, (list, tuple)) and len(v) >= min_len and all(
                    isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
                out[key] = np.asarray(v, float)

    walk(data, "", 1)
    return out


class ResultsPanel(QWidget):
    """Headline metrics, then one tab per artifact PNG and a plot of numeric result series (matplotlib)."""

    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        lay = QVBoxLayout(self)
        lay.setContentsMargins(2, 2, 2, 2)
        self.summary = QLabel("no run yet")
        self.summary.setObjectName("resultSummary")
        self.summary.setWordWrap(True)
        self.tabs = QTabWidget()
        self.metrics = MetricsTable()
        self.tabs.addTab(self.metrics, "metrics")
        lay.addWidget(self.summary)
        lay.addWidget(self.tabs, 1)
        self.figures: list[Any] = []

    def clear(self) -> None:
        while self.tabs.count() > 1:
            w = self.tabs.widget(1)
            self.tabs.removeTab(1)
            w.deleteLater()
        self.figures = []
        self.metrics.show_metrics({})

    def show_outcome(self, outcome: Any) -> None:
        """Fill from a RunOutcome: status line, metrics, artifact images, result series."""
        self.clear()
        status = outcome.status
        text = f"<b>{status}</b> — {outcome.run_dir}"
        if outcome.error:
            text += f"<br><span style='color:#ff6b6b'>{outcome.error}</span>"
        self.summary.setText(text)
        self.metrics.show_metrics(outcome.metrics or {})
        artifacts = Path(outcome.run_dir) / "artifacts"
        for png in sorted(artifacts.glob("*.png"))[:12] if artifacts.is_dir() else []:
            self._add_image(png)
        series = numeric_series(outcome.results or {})
        if series:
            self._add_series(series)

    def _add_image(self, png: Path) -> None:
        import matplotlib.image as mpimg
        box, fig, canvas = _figure_canvas(self)
        ax = fig.add_axes((0.0, 0.0, 1.0, 1.0))
        ax.imshow(mpimg.imread(str(png)))
        ax.set_axis_off()
        canvas.draw()
        self.figures.append(fig)
        self.tabs.addTab(box, png.stem)

    def _add_series(self, series: dict[str, np.ndarray]) -> None:
        box, fig, canvas = _figure_canvas(self)
        ax = fig.add_axes((0.07, 0.12, 0.91, 0.84))
        ax.set_facecolor("#14171b")
        for k, v in series.items():
            ax.plot(v, label=k, lw=1.4)
        ax.legend(facecolor="#1b1f24", edgecolor="#3b4252", labelcolor="#d8dee9", fontsize=8)
        ax.tick_params(colors="#aab4c0", labelsize=8)
        for s in ax.spines.values():
            s.set_color("#3b4252")
        ax.grid(alpha=0.2)
        canvas.draw()
        self.figures.append(fig)
        self.tabs.addTab(box, "series")


class QueueLogHandler(logging.Handler):
    """Collects log records from any thread; the log panel drains them on the GUI thread."""

    def __init__(self, maxlen: int = 5000) -> None:
        super().__init__(logging.DEBUG)
        self.records: collections.deque[tuple[int, str]] = collections.deque(maxlen=maxlen)
        self._lock2 = threading.Lock()
        self.setFormatter(logging.Formatter("%(asctime)s.%(msecs)03d %(levelname)-7s %(name)s: %(message)s",
                                            "%H:%M:%S"))

    def emit(self, record: logging.LogRecord) -> None:
        try:
            msg = self.format(record)
        except Exception:  # noqa: BLE001 - a bad log call must not break the run
            msg = record.getMessage()
        with self._lock2:
            self.records.append((record.levelno, msg))

    def drain(self) -> list[tuple[int, str]]:
        with self._lock2:
            out = list(self.records)
            self.records.clear()
        return out


_LEVEL_COLORS = {logging.DEBUG: "#7b8794", logging.INFO: "#d8dee9", logging.WARNING: "#ffb347",
                 logging.ERROR: "#ff6b6b", logging.CRITICAL: "#ff6b6b"}


class LogPanel(QPlainTextEdit):
    def __init__(self, handler: QueueLogHandler, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.handler = handler
        self.setReadOnly(True)
        self.setMaximumBlockCount(5000)
        self.setObjectName("logPanel")
        self.setLineWrapMode(QPlainTextEdit.LineWrapMode.NoWrap)

    def pull(self) -> None:
        for level, msg in self.handler.drain():
            color = _LEVEL_COLORS.get(level, "#d8dee9")
            safe = msg.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;").replace("\n", "<br>")
            self.appendHtml(f"<span style='color:{color}; white-space:pre'>{safe}</span>")

    def text(self) -> str:
        return self.toPlainText()


class RunsPanel(QListWidget):
    """Recent runs (newest first) with status; activating one shows it, its context menu opens rerun."""

    run_activated = Signal(object)  # RunInfo

    def __init__(self, parent: QWidget | None = None, limit: int = 30) -> None:
        super().__init__(parent)
        self.limit = limit
        self.itemActivated.connect(lambda it: self.run_activated.emit(it.data(Qt.ItemDataRole.UserRole)))

    def refresh(self, roots: list[Path]) -> None:
        from surgapp.session.runs import find_runs
        runs = []
        seen = set()
        for root in roots:
            if Path(root).is_dir():
                for r in find_runs(Path(root)):
                    if r.path.resolve() not in seen:
                        seen.add(r.path.resolve())
                        runs.append(r)
        runs.sort(key=lambda r: r.start, reverse=True)
        self.clear()
        icons = {"completed": "●", "failed": "✖", "cancelled": "■", "running": "▶", "interrupted": "!"}
        colors = {"completed": "#5fd38d", "failed": "#ff6b6b", "cancelled": "#ffb347"}
        for r in runs[: self.limit]:
            head = ", ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}"
                             for k, v in list(r.metrics.items())[:2])
            item = QListWidgetItem(f"{icons.get(r.status, '?')} {r.name}  {r.start[:19].replace('T', ' ')}"
                                   + (f"   {head}" if head else ""))
            item.setForeground(QBrush(QColor(colors.get(r.status, "#d8dee9"))))
            item.setToolTip(f"{r.path}\nstatus: {r.status}" + (f"\n{r.error}" if r.error else ""))
            item.setData(Qt.ItemDataRole.UserRole, r)
            self.addItem(item)

    def selected_run(self) -> Any:
        item = self.currentItem()
        return item.data(Qt.ItemDataRole.UserRole) if item is not None else None
