"""A session run end to end with the test plugin: run folder, run.json, results, and the recording read back."""

import json
import sys
import types
from pathlib import Path

import cv2
import numpy as np
import pytest

FIXTURES = Path(__file__).parent / "fixtures"
sys.path.insert(0, str(FIXTURES))

from surgapp_testplugin import fakecam  # noqa: E402
from surgapp_testplugin.plugin import ProbePlugin  # noqa: E402
from surgapp_testplugin.testing import _fake_camera_backend  # noqa: E402,F401 (autouse fixture)
from surgapp_testplugin.rrd import component, read_rrd  # noqa: E402
from surgapp_testplugin.sessions import VALID, write_session  # noqa: E402

from surgapp.plugin.discovery import Catalog  # noqa: E402
from surgapp.errors import ConfigError  # noqa: E402
from surgapp.session import load_session, run_session  # noqa: E402

CATALOG = Catalog.of(ProbePlugin)



def session(tmp_path, overrides=(), text=None):
    path = write_session(tmp_path / "sessions", text) if text else write_session(tmp_path / "sessions")
    return load_session(path, overrides, catalog=CATALOG)


class Counting:
    def __init__(self):
        self.totals, self.advanced, self.messages = [], 0, []

    def total(self, n):
        self.totals.append(n)

    def advance(self, k=1):
        self.advanced += k

    def message(self, text):
        self.messages.append(text)


def test_completed_run_writes_everything_the_plugin_promised(tmp_path):
    fakecam.EVENTS.clear()
    cfg = session(tmp_path, ["params.camera_xyz=[0.1, -0.2, 1.5]", "params.step=0.02"])
    progress = Counting()
    out = run_session(cfg, progress=progress, catalog=CATALOG)
    n, gain, step = 4, 3.0, 0.02

    assert out.status == "completed" and out.error is None
    assert out.run_dir.parent == tmp_path / "sessions" / "probe-test"
    assert out.metrics == {"sum": gain * n * (n - 1) / 2, "frames": n}
    assert progress.totals == [n] and progress.advanced == n
    assert progress.messages == ["opening devices", "running"]
    assert fakecam.EVENTS == [("camera", "open"), ("camera", "close")]

    info = json.loads((out.run_dir / "run.json").read_text())
    assert info["status"] == "completed" and info["error"] is None
    assert info["seed"] == 3 and info["config"]["params"]["step"] == step
    assert info["start"] <= info["end"] and info["metrics"] == out.metrics
    assert info["versions"]["rerun-sdk"].startswith("0.41") and info["versions"]["numpy"] == np.__version__
    assert info["overrides"] == ["params.camera_xyz=[0.1, -0.2, 1.5]", "params.step=0.02"]

    results = json.loads((out.run_dir / "results.json").read_text())
    assert results["data"]["xs"] == pytest.approx([i * step for i in range(n)])
    assert results["data"]["rng"] == np.random.default_rng(3).random()  # the context RNG is seeded by the session
    assert results["data"]["clock"] == "SessionClock" and results["data"]["world"] == "None"
    assert (out.run_dir / "artifacts" / "report.md").read_text().startswith("# probe")

    rec = read_rrd(out.run_dir / "recording.rrd")
    # the registry mirror: static camera pose, dynamic marker poses at their stamps
    cam_rows = rec["/world/camera"]
    assert [r["static"] for r in cam_rows if r.get("Transform3D:translation")] == [True]
    assert component(cam_rows, "Transform3D:translation")[0][0] == pytest.approx([0.1, -0.2, 1.5])
    marker = [r for r in rec["/world/camera/marker"] if r.get("Transform3D:translation")]
    assert [r["frame"] for r in marker] == list(range(n))
    assert [r["time"] for r in marker] == pytest.approx([i * 0.1 for i in range(n)])
    for i, r in enumerate(marker):
        assert r["Transform3D:translation"][0] == pytest.approx([i * step, 0.0, 0.5], abs=1e-6)
    # the camera: Pinhole with K, one JPEG per frame that decodes to the image the camera produced
    image = rec["/world/camera/image"]
    K = np.array(component(image, "Pinhole:image_from_camera")[0][0]).reshape(3, 3).T  # rerun stores column-major
    assert K == pytest.approx(np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]]))
    blobs = component(image, "EncodedImage:blob")
    assert len(blobs) == n
    for i, blob in enumerate(blobs):
        img = cv2.imdecode(np.frombuffer(bytes(blob[0]), np.uint8), cv2.IMREAD_COLOR)
        expected = np.zeros((48, 64, 3), np.uint8)
        expected[:, : i * 7] = (40, 80, 160)
        assert img.shape == (48, 64, 3) and np.abs(img.astype(int) - expected).mean() < 3
    dets = component(rec["/world/camera/image/detections"], "Points2D:positions")
    assert [d[0] for d in dets] == [[float(i), 2.0 * i] for i in range(n)]
    values = rec["/probe/value"]
    assert [v[0] for v in component(values, "Scalars:scalars")] == [gain * i for i in range(n)]
    assert [r["frame"] for r in values] == list(range(n))
    texts = component(rec["/probe/events"], "TextLog:text")
    assert [t[0] for t in texts] == [f"frame {i} detector orb" for i in range(n)]


def test_blueprint_is_shipped(tmp_path):
    import rerun as rr
    out = run_session(session(tmp_path), catalog=CATALOG)
    reader = rr.chunk.RrdReader(str(out.run_dir / "recording.rrd"))
    kinds = [e.kind for e in reader.recordings()] + [e.kind for e in reader.blueprints()]
    assert "blueprint" in kinds


def test_plugin_exception_fails_the_run_and_keeps_a_readable_recording(tmp_path):
    fakecam.EVENTS.clear()
    out = run_session(session(tmp_path, ["params.fail_at=2"]), catalog=CATALOG)
    assert out.status == "failed" and out.error == "RuntimeError: probe failed at frame 2 on purpose"
    assert out.error_kind is None and out.results == {}
    info = json.loads((out.run_dir / "run.json").read_text())
    assert info["status"] == "failed" and info["error"] == out.error
    assert "Traceback" in info["traceback"] and "probe failed" in info["traceback"]
    assert not (out.run_dir / "results.json").exists()
    assert fakecam.EVENTS[-1] == ("camera", "close")
    rec = read_rrd(out.run_dir / "recording.rrd")
    assert [v[0] for v in component(rec["/probe/value"], "Scalars:scalars")] == [0.0, 3.0]
    assert "failed" in component(rec["/session"], "TextLog:text")[-1][0]
    assert "probe failed at frame 2" in (out.run_dir / "run.log").read_text()


def test_plugin_calling_sys_exit_is_a_failed_run_not_the_end_of_the_process(tmp_path, monkeypatch):
    def exiting_run(self, ctx, config):
        raise SystemExit(3)
    monkeypatch.setattr(ProbePlugin, "run", exiting_run)
    out = run_session(session(tmp_path), catalog=CATALOG)
    assert out.status == "failed" and out.error == "plugin 'probe' called sys.exit(3); raise an error instead"
    info = json.loads((out.run_dir / "run.json").read_text())
    assert info["status"] == "failed" and info["error"] == out.error and "SystemExit" in info["traceback"]
    assert "failed" in component(read_rrd(out.run_dir / "recording.rrd")["/session"], "TextLog:text")[-1][0]


def test_undefined_metrics_are_strict_json_null_and_bad_results_a_clear_failure(tmp_path, monkeypatch):
    from surgapp.plugin import Results
    monkeypatch.setattr(ProbePlugin, "run", lambda self, ctx, config: Results(metrics={"rms": float("nan"),
                                                                                      "n": np.int64(3)}))
    out = run_session(session(tmp_path), catalog=CATALOG)
    assert out.status == "completed"
    for name in ("run.json", "results.json"):
        doc = json.loads((out.run_dir / name).read_text(), parse_constant=lambda c: pytest.fail(f"{name}: {c}"))
        assert doc["metrics"] == {"rms": None, "n": 3}
    monkeypatch.setattr(ProbePlugin, "run", lambda self, ctx, config: Results(metrics=[("rms", 1.0)]))
    out = run_session(session(tmp_path), catalog=CATALOG)
    assert out.status == "failed" and "metrics of type list" in out.error and "must be dicts" in out.error


def test_cancel_check_cancels_and_keeps_a_readable_recording(tmp_path):
    calls = {"n": 0}

    def cancel():
        calls["n"] += 1
        return calls["n"] > 3  # check_cancelled is called once before run and once per frame

    out = run_session(session(tmp_path, ["params.frames=10"]), cancel_check=cancel, catalog=CATALOG)
    assert out.status == "cancelled"
    assert json.loads((out.run_dir / "run.json").read_text())["status"] == "cancelled"
    values = component(read_rrd(out.run_dir / "recording.rrd")["/probe/value"], "Scalars:scalars")
    assert len(values) == 2


def test_keyboard_interrupt_is_cancelled(tmp_path):
    def interrupt():
        raise KeyboardInterrupt

    out = run_session(session(tmp_path), cancel_check=interrupt, catalog=CATALOG)
    assert out.status == "cancelled" and "Ctrl-C" in out.error


def test_bad_input_found_during_the_run_is_marked_config(tmp_path):
    out = run_session(session(tmp_path, ["params.bad_input_at=1"]), catalog=CATALOG)
    assert out.status == "failed" and out.error_kind == "config"
    assert "[devices.tracker]" in out.error


def test_backend_parameter_errors_are_bad_input_before_any_run_folder(tmp_path):
    cfg = session(tmp_path, ["devices.camera.fxx=3.0"])
    with pytest.raises(ConfigError) as info:
        run_session(cfg, catalog=CATALOG)
    assert str(info.value) == (f"{cfg.path}: devices.camera.fxx (from --set): unknown parameter (did you mean "
                               f"'fx'?); valid: fx, height, unplugged, width")
    assert not (tmp_path / "sessions" / "probe-test").exists()
    path = write_session(tmp_path / "other", VALID.replace("width = 64", "width = 64\nfxx = 3.0"))
    with pytest.raises(ConfigError, match=r"devices\.camera\.fxx \(line 9\): unknown parameter"):
        run_session(load_session(path, catalog=CATALOG), catalog=CATALOG)


def test_a_backend_that_cannot_be_created_is_a_failed_run(tmp_path):
    out = run_session(session(tmp_path, ["devices.camera.unplugged=true"]), catalog=CATALOG)
    assert out.status == "failed" and out.error == "DeviceError: camera 'camera': no such device (unplugged = true)"
    assert json.loads((out.run_dir / "run.json").read_text())["status"] == "failed"


def test_run_folders_are_never_reused(tmp_path):
    cfg = session(tmp_path)
    a = run_session(cfg, catalog=CATALOG).run_dir
    b = run_session(cfg, catalog=CATALOG).run_dir
    assert a != b and a.parent == b.parent
    assert json.loads((a / "run.json").read_text())["run_id"] != json.loads((b / "run.json").read_text())["run_id"]
    with pytest.raises(ConfigError, match="already exists and is not an empty folder"):
        run_session(cfg, out=a, catalog=CATALOG)
    empty = tmp_path / "empty"
    empty.mkdir()
    assert run_session(cfg, out=empty, catalog=CATALOG).run_dir == empty
    (tmp_path / "a-file").write_text("x")
    with pytest.raises(ConfigError, match=r"--out .*a-file/run: cannot create the run folder \(Not a directory\)"):
        run_session(cfg, out=tmp_path / "a-file" / "run", catalog=CATALOG)


def test_sim_table_uses_a_sim_clock_and_the_world_factory(tmp_path, monkeypatch):
    seen = {}

    class FakeWorld:
        @classmethod
        def from_config(cls, table, *, seed, frames, clock):
            seen.update(table=table, seed=seed, frames=frames, clock=clock)
            return cls()

        def close(self):
            seen["closed"] = seen.get("closed", 0) + 1

        def __repr__(self):
            return "FakeWorld"

    module = types.ModuleType("surgapp.sim.world")
    module.SimWorld = FakeWorld
    monkeypatch.setitem(sys.modules, "surgapp.sim.world", module)
    from surgapp.session.clock import SimClock
    from surgapp_testplugin.sessions import VALID
    cfg = session(tmp_path, text=VALID + '\n[sim]\nbodies = ["plane"]\nwhen = 1979-05-27\n')
    out = run_session(cfg, catalog=CATALOG)
    assert out.status == "completed", out.error
    assert out.results["world"] == "FakeWorld" and out.results["clock"] == "SimClock"
    assert seen["table"]["bodies"] == ["plane"] and seen["seed"] == 3 and isinstance(seen["clock"], SimClock)
    assert seen["frames"] is not None and seen["closed"] == 1
    seen.clear()
    failed = run_session(session(tmp_path, ["devices.camera.unplugged=true"],
                                 text=VALID + '\n[sim]\nbodies = ["plane"]\n'), catalog=CATALOG)
    assert failed.status == "failed" and seen["closed"] == 1  # the world is released on every path
    info = json.loads((out.run_dir / "run.json").read_text())
    assert info["config"]["sim"] == {"bodies": ["plane"], "when": "1979-05-27"}  # TOML dates as text


def test_ar_frames_writer_is_attached_and_closed(tmp_path, monkeypatch):
    import surgapp.render.offscreen as offscreen
    made = []

    class Writer:
        def __init__(self, out_dir, frames, every=1):
            self.out_dir, self.every, self.events = Path(out_dir), every, []
            made.append(self)

        def attach(self, sink):
            self.events.append("attach")
            return self

        def close(self):
            self.events.append("close")

    monkeypatch.setattr(offscreen, "ARFrameWriter", Writer)
    from surgapp_testplugin.sessions import VALID
    out = run_session(session(tmp_path, text=VALID + "\n[output]\nar_frames = true\nar_every = 3\n"), catalog=CATALOG)
    assert out.status == "completed"
    assert len(made) == 1 and made[0].every == 3 and made[0].events == ["attach", "close"]
    assert made[0].out_dir == out.run_dir / "artifacts" / "ar_frames"


def test_ar_frames_without_renderer_warns_and_runs(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "surgapp.render.offscreen", None)
    from surgapp_testplugin.sessions import VALID
    out = run_session(session(tmp_path, text=VALID + "\n[output]\nar_frames = true\n"), catalog=CATALOG)
    assert out.status == "completed"
    assert "offscreen AR renderer is unavailable" in (out.run_dir / "run.log").read_text()


def test_missing_required_role_is_a_config_error_before_any_folder(tmp_path):
    from dataclasses import replace
    cfg = replace(session(tmp_path), devices={})
    with pytest.raises(ConfigError, match=r"devices.camera: missing; plugin 'probe' needs a camera"):
        run_session(cfg, catalog=CATALOG)
    assert not (tmp_path / "sessions" / "probe-test").exists()


def test_a_session_file_outside_a_sessions_folder_runs_into_cwd_sessions(tmp_path, monkeypatch):
    path = write_session(tmp_path / "elsewhere")
    monkeypatch.chdir(tmp_path)
    out = run_session(load_session(path, catalog=CATALOG), catalog=CATALOG)
    assert out.run_dir.parent == tmp_path / "sessions" / "probe-test"


def test_a_traceback_inside_an_error_message_goes_to_run_json_only(tmp_path):
    class Relay(ProbePlugin):
        def run(self, ctx, config):
            raise RuntimeError("worker 3 failed: ZeroDivisionError\nTraceback (most recent call last):\n  File \"w.py\"")

    catalog = Catalog({"probe": Relay})
    out = run_session(load_session(write_session(tmp_path / "sessions"), catalog=catalog), catalog=catalog)
    assert out.status == "failed" and out.error == "RuntimeError: worker 3 failed: ZeroDivisionError"
    info = json.loads((out.run_dir / "run.json").read_text())
    assert info["error"] == out.error and 'File "w.py"' in info["traceback"]


def test_a_plugin_whose_run_cannot_import_its_algorithm_fails_saying_it_is_broken(tmp_path):
    from surgapp_testplugin.needy import NeedsMissing
    text = VALID.replace('plugin = "probe"', 'plugin = "needs_missing"').replace("frames = 4\ngain = 3.0\n", "n = 2\n")
    cfg = load_session(write_session(tmp_path / "sessions", text), catalog=Catalog.of(NeedsMissing))
    outcome = run_session(cfg, out=tmp_path / "run", catalog=Catalog.of(NeedsMissing))
    assert outcome.status == "failed" and outcome.error.startswith(
        "plugin 'needs_missing' is broken: ModuleNotFoundError: No module named 'surgapp_testplugin_no_such_library'")
    assert json.loads((outcome.run_dir / "run.json").read_text())["traceback"]
