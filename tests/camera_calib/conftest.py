"""A probe plugin for the registry-load tests: what a later session's plugin sees of the wrist camera's mount."""

import json
from pathlib import Path

import pytest

from surgapp.geometry import invert
from surgapp.plugin import DeviceRole, Plugin, Results
from surgapp.plugin.discovery import Catalog
from surgapp.session.config import load_session
from surgapp.session.runner import run_session


class MountProbe(Plugin):
    """Reports what a plugin sees of the wrist camera's mount, beside the simulator's true one."""

    name = "mount_probe"
    devices = (DeviceRole("robot", "robot"), DeviceRole("camera", "camera"))

    def run(self, ctx, config):
        camera = ctx.device("camera")
        true = invert(ctx.frames.lookup("world", "panda_hand")) @ camera.pose()
        return Results({"registry": ctx.frames.lookup("panda_hand", "camera").tolist(), "true": true.tolist(),
                        "source": ctx.frames.edges()[[e.child for e in ctx.frames.edges()].index("camera")].source})


CATALOG = Catalog.of(MountProbe)


def write_session(tmp_path: Path, registry: str) -> Path:
    path = tmp_path / "probe.toml"
    path.write_text(f"""name = "probe"
plugin = "mount_probe"
seed = 0
{registry}
[devices.robot]
backend = "sim-panda"
[devices.camera]
backend = "sim"
width = 160
height = 120
mount = "panda_wrist_camera"
calibration = "truth"
[sim]
renderer = "tiny"
""")
    return path


def run_probe(tmp_path: Path, session: Path, *overrides: str) -> tuple[dict, dict]:
    """Run a probe session; (its results, its run.json)."""
    out = tmp_path / "run"
    outcome = run_session(load_session(str(session), overrides, catalog=CATALOG), out=out, catalog=CATALOG)
    assert outcome.status == "completed", outcome.error
    return outcome.results, json.loads((out / "run.json").read_text())


class Probe:
    catalog = CATALOG
    write_session = staticmethod(write_session)
    run = staticmethod(run_probe)


@pytest.fixture
def probe() -> Probe:
    return Probe()
