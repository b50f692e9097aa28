"""Suite-wide settings: headless matplotlib, GUI tests last, and a clear skip for them when there is no display."""

import os

import pytest

os.environ.setdefault("MPLBACKEND", "Agg")


def pytest_collection_modifyitems(config, items):
    # GUI tests run last: after Qt and VTK have made their OpenGL contexts current in this process, pybullet's
    # EGL renderer in the same process draws without textures (seen 2026-12-17: markers found none).
    items.sort(key=lambda item: item.get_closest_marker("gui") is not None)
    if os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
        return
    skip = pytest.mark.skip(reason="needs a display: run the suite with `bash scripts/test.sh` (uses xvfb-run)")
    for item in items:
        if item.get_closest_marker("gui") is not None:
            item.add_marker(skip)
