"""The ``surgapp`` command in subprocesses: exit codes, run folders, Ctrl-C, listing and review."""

import io
import json
import shutil
import signal
import subprocess
import sys
import time
import types
from pathlib import Path

import pytest

FIXTURES = Path(__file__).parent / "fixtures"
sys.path.insert(0, str(FIXTURES))

from surgapp_testplugin.testing import _fake_camera_backend  # noqa: E402,F401 (autouse fixture)
from surgapp_testplugin.rrd import component, read_rrd  # noqa: E402
from surgapp_testplugin.sessions import cli_env, run_cli, surgapp_cmd, write_session  # noqa: E402

from surgapp import cli  # noqa: E402



@pytest.fixture(scope="module")
def env(tmp_path_factory):
    return cli_env(tmp_path_factory.mktemp("dist"))


@pytest.fixture
def sess(tmp_path):
    return write_session(tmp_path / "sessions")


def wait_for(path: Path, timeout: float = 30.0) -> None:
    end = time.monotonic() + timeout
    while not path.exists():
        if time.monotonic() > end:
            raise AssertionError(f"{path} did not appear within {timeout} s")
        time.sleep(0.05)


def test_run_completes_and_records(tmp_path, env, sess):
    out = tmp_path / "run1"
    p = run_cli(["run", str(sess), "--quiet", "--out", str(out), "--set", "params.frames=6"], env, tmp_path)
    assert p.returncode == 0, p.stderr
    assert p.stdout.startswith(f"completed: {out}") and "sum=45" in p.stdout
    assert "native library banner" not in p.stdout  # kept off the terminal, in the run folder
    assert "native stderr banner" not in p.stderr
    assert (out / "console.log").read_text() == "native library banner\nnative stderr banner\n"
    info = json.loads((out / "run.json").read_text())
    assert info["status"] == "completed" and info["metrics"] == {"sum": 45.0, "frames": 6}
    values = component(read_rrd(out / "recording.rrd")["/probe/value"], "Scalars:scalars")
    assert [v[0] for v in values] == [3.0 * i for i in range(6)]


def test_run_by_name_goes_to_the_default_folder(tmp_path, env, sess):
    p = run_cli(["run", "probe-test", "-q"], env, tmp_path)
    assert p.returncode == 0, p.stderr
    runs = list((tmp_path / "sessions" / "probe-test").iterdir())
    assert len(runs) == 1 and (runs[0] / "recording.rrd").is_file()
    listed = run_cli(["runs"], env, tmp_path)
    assert listed.returncode == 0
    line = [ln for ln in listed.stdout.splitlines() if str(runs[0]) in ln][0]
    assert line.startswith("probe-test") and "completed" in line and "sum=18" in line


def test_plugin_exception_exits_1_without_traceback(tmp_path, env, sess):
    out = tmp_path / "r"
    p = run_cli(["run", str(sess), "-q", "--out", str(out), "--set", "params.fail_at=1"], env, tmp_path)
    assert p.returncode == 1
    assert p.stderr.strip() == f"surgapp: failed: RuntimeError: probe failed at frame 1 on purpose (run folder: {out})"
    assert json.loads((out / "run.json").read_text())["status"] == "failed"
    assert len(component(read_rrd(out / "recording.rrd")["/probe/value"], "Scalars:scalars")) == 1


def test_bad_input_exits_2(tmp_path, env, sess):
    p = run_cli(["run", str(sess), "-q", "--set", "params.framez=3"], env, tmp_path)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert p.stderr.count("\n") == 1 and "params.framez (from --set): unknown parameter" in p.stderr
    p = run_cli(["run", str(sess), "-q", "--out", str(tmp_path / "x"), "--set", "params.bad_input_at=0"], env, tmp_path)
    assert p.returncode == 2 and "[devices.tracker]" in p.stderr



def test_bad_arguments_exit_2_in_process(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert cli.main(["run", "no-such-session"]) == 2
    assert "no session named 'no-such-session'" in capsys.readouterr().err
    assert cli.main(["run"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "the following arguments are required: NAME|PATH" in err
    assert cli.main(["runs", str(tmp_path / "none")]) == 2
    assert cli.main([]) == 2


@pytest.mark.parametrize("sig, swallow", [(signal.SIGINT, False), (signal.SIGTERM, False), (signal.SIGTERM, True)])
def test_signal_cancels_exit_130_and_the_recording_opens(tmp_path, env, sess, sig, swallow):
    """Also when the plugin wraps its work in ``except Exception``: SIGTERM is raised as a KeyboardInterrupt."""
    out = tmp_path / "r"
    proc = subprocess.Popen(surgapp_cmd("run", str(sess), "-q", "--out", str(out), "--set", "params.frames=10",
                                        "--set", "params.hang_at=3",
                                        "--set", f"params.swallow_errors={str(swallow).lower()}"),
                            env=env, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_for(out / "artifacts" / "hanging")
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "cancelled" in err
    info = json.loads((out / "run.json").read_text())
    assert info["status"] == "cancelled" and info["end"] is not None
    values = component(read_rrd(out / "recording.rrd")["/probe/value"], "Scalars:scalars")
    assert [v[0] for v in values] == [0.0, 3.0, 6.0]


def test_killed_run_leaves_a_readable_recording_and_lists_as_interrupted(tmp_path, env, sess):
    out = tmp_path / "sessions" / "probe-test" / "killed"
    proc = subprocess.Popen(surgapp_cmd("run", str(sess), "-q", "--out", str(out), "--set", "params.hang_at=2"),
                            env=env, cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        wait_for(out / "artifacts" / "hanging")
        time.sleep(1.0)  # let rerun's batcher write what was logged
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        proc.kill()
    assert json.loads((out / "run.json").read_text())["status"] == "running"
    # rerun's viewer and RrdReader.stream() read what was written up to the kill
    values = component(read_rrd(out / "recording.rrd")["/probe/value"], "Scalars:scalars")
    assert [v[0] for v in values] == [0.0, 3.0]
    listed = run_cli(["runs", str(tmp_path / "sessions")], env, tmp_path)
    assert "interrupted" in listed.stdout
    review = run_cli(["review", str(out)], env, tmp_path)
    assert "was not closed by its run" in review.stderr


def test_plugins_lists_plugins_and_load_errors(tmp_path, env):
    p = run_cli(["plugins"], env, tmp_path)
    assert p.returncode == 0
    assert "probe: Probe (test plugin)" in p.stdout
    assert "devices: camera (camera), tracker (tracker, optional)" in p.stdout
    errors = p.stdout.split("failed to load:")[1]
    assert "broken_import: cannot import surgapp_testplugin.broken:Plugin: ImportError" in errors
    assert "not_a_plugin:" in errors and "missing_module:" in errors


def test_review_without_display_explains_how_to_view(tmp_path, env, sess):
    out = tmp_path / "r"
    assert run_cli(["run", str(sess), "-q", "--out", str(out)], env, tmp_path).returncode == 0
    p = run_cli(["review", str(out)], env, tmp_path)
    assert p.returncode == 1
    assert "no display" in p.stderr and str((out / "recording.rrd").resolve()) in p.stderr and "--web" in p.stderr
    assert "not closed" not in p.stderr  # its run.json says the run finished
    p = run_cli(["review", str(tmp_path / "nothing")], env, tmp_path)
    assert p.returncode == 2 and "not a run folder" in p.stderr


def test_version_and_console_script(tmp_path):
    exe = shutil.which("surgapp")
    cmd = [exe] if exe else surgapp_cmd()
    p = subprocess.run(cmd + ["--version"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0 and p.stdout.startswith("surgapp 0.") and "rerun-sdk 0.41" in p.stdout


def test_gui_delegates_to_the_gui_app(monkeypatch):
    seen = []
    module = types.ModuleType("surgapp.gui.app")
    module.main = lambda argv: seen.append(argv) or 0
    monkeypatch.setitem(sys.modules, "surgapp.gui.app", module)
    assert cli.main(["gui", "markers-sim", "--set", "seed=2"]) == 0
    assert cli.main(["gui", "--help"]) == 0
    assert seen == [["markers-sim", "--set", "seed=2"], ["--help"]]


def test_gui_without_pyside_says_what_to_install(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "PySide6", None)
    assert cli.main(["gui"]) == 1
    assert "pip install PySide6-Essentials" in capsys.readouterr().err


def test_rich_progress_draws_counts():
    from rich.console import Console

    from surgapp.session.progress import RichProgress
    buf = io.StringIO()
    with RichProgress("probe", console=Console(file=buf, force_terminal=True, width=120)) as bar:
        bar.total(4)
        for _ in range(4):
            bar.advance()
        bar.message("done detecting")
        bar._bar.refresh()
        bar.total(2)  # a second phase restarts the count
        bar.advance()
        bar._bar.refresh()
    text = buf.getvalue()
    assert "4/4" in text and "done detecting" in text and "probe" in text
    assert "1/2" in text


def test_review_with_a_display_spawns_the_viewer(tmp_path, env, sess, monkeypatch, capsys):
    out = tmp_path / "r"
    assert run_cli(["run", str(sess), "-q", "--out", str(out)], env, tmp_path).returncode == 0
    from surgapp import review
    spawned = []
    monkeypatch.setenv("DISPLAY", ":99")
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "config"))
    monkeypatch.delenv("SURGAPP_RERUN_ANALYTICS", raising=False)
    review.rerun_env()  # rerun writes its analytics file now, before Popen is replaced
    monkeypatch.setattr(review.subprocess, "Popen", lambda cmd, **kw: spawned.append((cmd, kw)))
    assert cli.main(["review", str(out)]) == 0
    cmd, kw = spawned[-1]
    assert cmd[-1] == str((out / "recording.rrd").resolve()) and "rerun" in " ".join(cmd[:-1])
    # the viewer gets a config folder of surgapp's own, in which rerun wrote analytics off
    home = Path(kw["env"]["XDG_CONFIG_HOME"])
    assert home == tmp_path / "config" / "surgapp" / "rerun"
    assert json.loads((home / "rerun" / "analytics.json").read_text())["analytics_enabled"] is False
    monkeypatch.chdir(tmp_path)
    assert cli.main(["review", "probe-test"]) == 2  # a session name with no runs below ./sessions
    assert "not a run folder" in capsys.readouterr().err
