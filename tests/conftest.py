"""Suite-wide settings: headless matplotlib, GUI tests last, and a clear skip for them when there is no display."""

import os

import pytest

os.environ.setdefault("MPLBACKEND", "Agg")


def pytest_collection_modifyitems(config, items):
    # OpenGL contexts in one process do not mix freely (seen 2026-12-17): after the GUI tests' Qt/VTK contexts,
    # pybullet's EGL renderer draws without textures (markers found none); VTK's offscreen render window after
    # pybullet's EGL alone exits the process.  So: simulation tests first, the GUI tests, then VTK offscreen.
    items.sort(key=_gl_order)
    if os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
        return
    skip = pytest.mark.skip(reason="needs a display: run the suite with `bash scripts/test.sh` (uses xvfb-run)")
    for item in items:
        if item.get_closest_marker("gui") is not None:
            item.add_marker(skip)


def _gl_order(item) -> int:
    if item.get_closest_marker("gui") is not None:
        return 1
    return 2 if "tests/render/" in str(item.fspath).replace("\\", "/") else 0
