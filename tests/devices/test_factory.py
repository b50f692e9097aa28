"""Device backends register through the entry-point group surgapp.devices, like plugins."""

import sys
from pathlib import Path

import pytest

FIXTURES = Path(__file__).resolve().parents[1] / "core" / "fixtures"
sys.path.insert(0, str(FIXTURES))

from surgapp.devices import factory  # noqa: E402
from surgapp.errors import ConfigError  # noqa: E402


def _dist(root: Path, lines: list[str], name: str = "lab_devices") -> Path:
    dist = root / f"{name}-0.0.0.dist-info"
    dist.mkdir(parents=True)
    (dist / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: 0.0.0\n")
    (dist / "entry_points.txt").write_text("[surgapp.devices]\n" + "\n".join(lines) + "\n")
    return root


def _env():
    return factory.DeviceEnv(frames=None, clock=lambda: 0.0)


def test_surgapps_own_backends_come_from_its_entry_points():
    import importlib.metadata as md
    eps = {ep.name: ep.value for ep in md.entry_points(group=factory.DEVICE_GROUP)}
    assert eps["camera.sim"] == "surgapp.sim.camera:open_sim_camera"
    assert factory.backend_names("camera") == sorted(n.split(".", 1)[1] for n in eps if n.startswith("camera."))
    assert {"sim-panda", "sim-psm", "dvrk", "franka"} <= set(factory.backend_names("robot"))
    assert factory.backend_names("microscope") == []


def test_an_outside_package_adds_a_backend_without_editing_surgapp(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(_dist(tmp_path, ["camera.lab-fake = surgapp_testplugin.fakecam:open_fake_camera"])))
    assert "lab-fake" in factory.backend_names("camera")
    camera = factory.open_device("cam", "camera", {"backend": "lab-fake", "width": 32}, _env())
    assert type(camera).__name__ == "FakeCamera" and camera.size[0] == 32
    monkeypatch.undo()
    assert "lab-fake" not in factory.backend_names("camera")


def test_malformed_and_twice_registered_backends_are_named(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(_dist(tmp_path / "a", ["camera.sim = other.module:open_camera",
                                                            "laser = x:y", "robot. = x:y"])))
    problems = factory.backend_problems()
    assert "registered twice (other.module:open_camera and surgapp.sim.camera:open_sim_camera)" in problems["camera.sim"]
    assert "name it '<kind>.<backend>'" in problems["laser"] and "robot." in problems
    with pytest.raises(ConfigError, match=r"devices.cam.backend: camera backend 'sim' is registered twice"):
        factory.open_device("cam", "camera", {"backend": "sim"}, _env())


def test_in_process_registration_and_unknown_names():
    table = factory.BACKENDS["camera"]
    table["inproc"] = "surgapp_testplugin.fakecam:open_fake_camera"
    try:
        assert "inproc" in factory.backend_names("camera")
        with pytest.raises(ValueError, match="expected 'module:callable'"):
            table["bad"] = "no_colon"
    finally:
        del table["inproc"]
    with pytest.raises(KeyError):
        del table["sim"]  # installed backends go away by uninstalling their package
    with pytest.raises(ConfigError, match=r"unknown camera backend 'simm'.*did you mean 'sim'"):
        factory.open_device("cam", "camera", {"backend": "simm"}, _env())
