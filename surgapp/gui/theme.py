"""The dark clinical-research theme: Fusion style, a dark palette and one stylesheet."""

from __future__ import annotations

from PySide6.QtGui import QColor, QPalette
from PySide6.QtWidgets import QApplication

ACCENT = "#2bb3c0"  # teal, the colour of the run controls and selections
WARN = "#ffb347"
ERROR = "#ff6b6b"
OK = "#5fd38d"

STYLESHEET = f"""
QWidget {{ font-size: 10pt; }}
QMainWindow::separator {{ background: #0f1215; width: 3px; height: 3px; }}
QDockWidget {{ color: #aab4c0; titlebar-close-icon: none; }}
QDockWidget::title {{ background: #1b1f24; padding: 4px 8px; border-bottom: 1px solid #2a3038;
                      text-transform: uppercase; font-weight: bold; }}
QToolBar {{ background: #161a1e; border-bottom: 1px solid #2a3038; spacing: 6px; padding: 4px; }}
QToolButton {{ color: #d8dee9; padding: 4px 10px; border-radius: 4px; }}
QToolButton:hover {{ background: #252b33; }}
QToolButton#runButton {{ background: {ACCENT}; color: #071316; font-weight: bold; }}
QToolButton#runButton:disabled {{ background: #2a3a3d; color: #6c7a80; }}
QToolButton#stopButton {{ background: #5a2730; color: #ffd9dd; font-weight: bold; }}
QToolButton#stopButton:disabled {{ background: #2b2224; color: #6c6062; }}
QGroupBox {{ border: 1px solid #2a3038; border-radius: 5px; margin-top: 14px; padding-top: 6px; }}
QGroupBox::title {{ subcontrol-origin: margin; left: 8px; padding: 0 4px; color: {ACCENT};
                    font-weight: bold; }}
QLineEdit, QComboBox, QPlainTextEdit, QListWidget, QTreeWidget, QTableWidget {{
    background: #12161a; border: 1px solid #2a3038; border-radius: 3px; selection-background-color: {ACCENT};
    selection-color: #071316; }}
QLineEdit {{ padding: 3px 5px; }}
QLineEdit:focus, QComboBox:focus {{ border: 1px solid {ACCENT}; }}
QLineEdit[invalid="true"] {{ border: 1px solid {ERROR}; background: #2a1619; }}
QLabel#fieldError {{ color: {ERROR}; font-size: 9pt; }}
QLabel#viewTitle {{ color: #aab4c0; background: #161a1e; padding: 3px 8px; border-bottom: 1px solid #2a3038; }}
QLabel#sessionInfo {{ color: #aab4c0; }}
QLabel#resultSummary {{ padding: 4px; }}
QHeaderView::section {{ background: #1b1f24; color: #aab4c0; border: none; border-right: 1px solid #2a3038;
                        padding: 3px 6px; }}
QTabWidget::pane {{ border: 1px solid #2a3038; }}
QTabBar::tab {{ background: #161a1e; color: #aab4c0; padding: 5px 12px; border: 1px solid #2a3038;
                border-bottom: none; }}
QTabBar::tab:selected {{ background: #1f252c; color: #e5ecf4; border-top: 2px solid {ACCENT}; }}
QProgressBar {{ background: #12161a; border: 1px solid #2a3038; border-radius: 3px; text-align: center;
                color: #d8dee9; min-height: 14px; max-height: 14px; }}
QProgressBar::chunk {{ background: {ACCENT}; border-radius: 2px; }}
QStatusBar {{ background: #161a1e; border-top: 1px solid #2a3038; color: #aab4c0; }}
QPlainTextEdit#logPanel {{ font-family: "DejaVu Sans Mono", monospace; font-size: 9pt; }}
QScrollArea {{ border: none; }}
"""


def apply_dark_theme(app: QApplication) -> None:
    """Fusion with a dark palette and the surgapp stylesheet."""
    app.setStyle("Fusion")
    p = QPalette()
    base, window, text = QColor("#12161a"), QColor("#1b1f24"), QColor("#d8dee9")
    for role, color in [
        (QPalette.ColorRole.Window, window), (QPalette.ColorRole.WindowText, text),
        (QPalette.ColorRole.Base, base), (QPalette.ColorRole.AlternateBase, QColor("#171b20")),
        (QPalette.ColorRole.ToolTipBase, QColor("#252b33")), (QPalette.ColorRole.ToolTipText, text),
        (QPalette.ColorRole.Text, text), (QPalette.ColorRole.Button, QColor("#232930")),
        (QPalette.ColorRole.ButtonText, text), (QPalette.ColorRole.BrightText, QColor(ERROR)),
        (QPalette.ColorRole.Highlight, QColor(ACCENT)), (QPalette.ColorRole.HighlightedText, QColor("#071316")),
        (QPalette.ColorRole.Link, QColor(ACCENT)), (QPalette.ColorRole.PlaceholderText, QColor("#5c6773")),
    ]:
        p.setColor(role, color)
    for role in (QPalette.ColorRole.Text, QPalette.ColorRole.ButtonText, QPalette.ColorRole.WindowText):
        p.setColor(QPalette.ColorGroup.Disabled, role, QColor("#5c6773"))
    app.setPalette(p)
    app.setStyleSheet(STYLESHEET)
