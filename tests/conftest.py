"""Suite-wide settings: headless matplotlib, and a clear skip for GUI tests when there is no display."""

import os

import pytest

os.environ.setdefault("MPLBACKEND", "Agg")


def pytest_collection_modifyitems(config, items):
    if os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
        return
    skip = pytest.mark.skip(reason="needs a display: run the suite with `bash scripts/test.sh` (uses xvfb-run)")
    for item in items:
        if item.get_closest_marker("gui") is not None:
            item.add_marker(skip)
