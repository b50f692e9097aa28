"""plugins/surgapp_markers/ is a package of its own (the template an outside lab copies), and the root project
installs it too, under the same entry point."""

from __future__ import annotations

import importlib
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGE = ROOT / "plugins" / "surgapp_markers"


def test_its_pyproject_registers_the_same_entry_point_as_the_root_project():
    own = tomllib.loads((PACKAGE / "pyproject.toml").read_text())
    root = tomllib.loads((ROOT / "pyproject.toml").read_text())
    own_ep = own["project"]["entry-points"]["surgapp.plugins"]
    assert own_ep == {"markers": root["project"]["entry-points"]["surgapp.plugins"]["markers"]}
    module, attr = own_ep["markers"].split(":")
    cls = getattr(importlib.import_module(module), attr)
    assert cls.name == "markers" and Path(sys.modules[module].__file__).parent == PACKAGE
    assert own["tool"]["setuptools"]["package-dir"] == {"surgapp_markers": "."}


@pytest.mark.slow
def test_it_builds_as_a_wheel_of_its_own(tmp_path):
    """pip builds it (fetching setuptools in an isolated build environment): the wheel holds the plugin
    and its entry point, nothing of surgapp."""
    proc = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", str(PACKAGE), "-w", str(tmp_path)],
                          capture_output=True, text=True, timeout=300)
    if proc.returncode != 0 and ("Could not find a version" in proc.stderr or "connection" in proc.stderr.lower()):
        pytest.skip(f"pip cannot fetch the build backend here: {proc.stderr.strip().splitlines()[-1]}")
    assert proc.returncode == 0, proc.stderr
    (wheel,) = tmp_path.glob("surgapp_markers-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert "surgapp_markers/plugin.py" in names and not any(n.startswith("surgapp/") for n in names)
    ep = next(n for n in names if n.endswith("entry_points.txt"))
    assert "markers = surgapp_markers.plugin:MarkersPlugin" in zipfile.ZipFile(wheel).read(ep).decode()
