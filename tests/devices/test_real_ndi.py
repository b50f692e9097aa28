"""NDI trackers through scikit-surgerynditracker: its no-hardware "dummy" tracker, ROM checks, the import guard."""

from __future__ import annotations

import sys
import time

import pytest

from surgapp.devices.factory import DeviceEnv, open_device
from surgapp.errors import ConfigError, DeviceError


def _env():
    return DeviceEnv(frames=None, clock=time.monotonic)


@pytest.fixture
def roms(tmp_path):
    paths = {}
    for name in ("pointer", "reference"):
        path = tmp_path / f"{name}.rom"
        path.write_bytes(b"NDI ROM placeholder")  # the dummy tracker only checks that the files exist
        paths[name] = str(path)
    return paths


def test_dummy_tracker_reports_every_tool_not_visible(roms):
    pytest.importorskip("sksurgerynditracker")
    tr = open_device("tracker", "tracker", {"backend": "ndi", "tracker_type": "dummy", "tools": roms,
                                            "frame": "polaris"}, _env())
    with tr:
        assert list(tr.tools) == ["pointer", "reference"]
        t0 = time.monotonic()
        sample = tr.read()
        assert t0 <= sample.stamp <= time.monotonic()
        assert set(sample.tools) == {"pointer", "reference"}
        assert not any(tool.visible for tool in sample.tools.values())  # the dummy returns NaN poses


def test_rom_files_and_tracker_type_are_checked(roms, tmp_path):
    with pytest.raises(ConfigError, match="ROM file .* does not exist"):
        open_device("t", "tracker", {"backend": "ndi", "tracker_type": "polaris",
                                     "tools": {"pointer": str(tmp_path / "missing.rom")}}, _env())
    with pytest.raises(ConfigError, match="needs its tools' ROM files"):
        open_device("t", "tracker", {"backend": "ndi", "tracker_type": "polaris"}, _env())
    with pytest.raises(ConfigError, match="is not one of polaris, vega, aurora, dummy"):
        open_device("t", "tracker", {"backend": "ndi", "tracker_type": "optotrak", "tools": roms}, _env())
    with pytest.raises(ConfigError, match="set its IP address"):
        open_device("t", "tracker", {"backend": "ndi", "tracker_type": "vega", "tools": roms}, _env())


def test_polaris_on_a_missing_serial_port_is_a_device_error(roms):
    pytest.importorskip("sksurgerynditracker")
    tr = open_device("t", "tracker", {"backend": "ndi", "tracker_type": "polaris", "tools": roms,
                                      "serial_port": "/dev/surgapp-no-such-port"}, _env())
    with pytest.raises(DeviceError, match="cannot connect to the NDI polaris"):
        tr.open()


def test_missing_library_says_how_to_install_it(roms, monkeypatch):
    monkeypatch.setitem(sys.modules, "sksurgerynditracker", None)  # import fails as if not installed
    monkeypatch.setitem(sys.modules, "sksurgerynditracker.nditracker", None)
    tr = open_device("t", "tracker", {"backend": "ndi", "tracker_type": "dummy", "tools": roms}, _env())
    with pytest.raises(DeviceError, match=r"pip install surgapp\[ndi\]"):
        tr.open()
