"""Faults a user meets: a full disk, a folder that cannot be written, a session name that cannot name a folder.

The file-system cases mount a small tmpfs (root on Linux); where mounting is not allowed they are skipped
with the reason."""

from __future__ import annotations

import json
import subprocess
import sys
import uuid
from pathlib import Path

import pytest

FIXTURES = Path(__file__).parent / "fixtures"
sys.path.insert(0, str(FIXTURES))

from surgapp_testplugin.rrd import component, read_rrd  # noqa: E402
from surgapp_testplugin.sessions import VALID, cli_env, run_cli, write_session  # noqa: E402

from surgapp.session.diskspace import DiskFullError, SpaceGuard  # noqa: E402


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    return cli_env(tmp_path_factory.mktemp("dist"))


@pytest.fixture
def sess(tmp_path):
    return write_session(tmp_path / "sessions")


def _mount_tmpfs(where: Path, size: str, *options: str) -> None:
    where.mkdir(parents=True, exist_ok=True)
    opts = ",".join((f"size={size}",) + options)
    p = subprocess.run(["mount", "-t", "tmpfs", "-o", opts, f"surgapp-test-{uuid.uuid4().hex[:6]}", str(where)],
                       capture_output=True, text=True)
    if p.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({p.stderr.strip() or 'mount failed'}); needs root on Linux")


@pytest.fixture
def mounts():
    made: list[Path] = []
    yield lambda where, size, *opts: (_mount_tmpfs(where, size, *opts), made.append(where))
    for m in made:
        subprocess.run(["umount", "-l", str(m)], capture_output=True)


def test_full_disk_stops_the_run_with_one_line_and_a_readable_recording(tmp_path, env, sess, mounts):
    disk = tmp_path / "disk"
    mounts(disk, "3m")
    out = disk / "run"
    p = run_cli(["run", str(sess), "-q", "--out", str(out), "--set", "params.frames=5000",
                 "--set", "devices.camera.width=1600", "--set", "devices.camera.height=1200"], env, tmp_path,
                timeout=120)
    assert p.returncode == 1, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in p.stderr, p.stderr
    assert "recording.rrd: the disk is full" in lines[0] and "needed" in lines[0], lines[0]
    info = json.loads((out / "run.json").read_text())
    assert info["status"] == "failed" and "the disk is full" in info["error"]
    values = component(read_rrd(out / "recording.rrd")["/probe/value"], "Scalars:scalars")
    assert 0 < len(values) < 5000  # stopped early, and what was logged before the stop is there
    assert [v[0] for v in values] == [3.0 * i for i in range(len(values))]


def test_unwritable_out_folder_is_bad_input(tmp_path, env, sess, mounts):
    ro = tmp_path / "ro"
    mounts(ro, "1m", "ro")
    p = run_cli(["run", str(sess), "-q", "--out", str(ro)], env, tmp_path)
    assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
    assert p.stderr.count("\n") == 1 and f"--out {ro}: cannot write into this folder" in p.stderr


def test_session_name_with_a_trailing_newline_is_refused(tmp_path, env):
    sess = write_session(tmp_path / "sessions", VALID.replace('name = "probe-test"', 'name = "probe-test\\n"'))
    p = run_cli(["run", str(sess), "-q", "--out", str(tmp_path / "r")], env, tmp_path)
    assert p.returncode == 2 and "cannot name a run folder" in p.stderr, p.stderr
    assert not (tmp_path / "r").exists()


def test_space_guard_trips_below_its_reserve(tmp_path, monkeypatch):
    import surgapp.session.diskspace as ds
    free = {"bytes": 10 << 20}
    monkeypatch.setattr(ds, "free_bytes", lambda folder: free["bytes"])
    guard = SpaceGuard(tmp_path / "recording.rrd", reserve_bytes=1 << 20, check_every_bytes=1000)
    guard.account(2000)  # 10 MiB free: fine
    free["bytes"] = 3 << 20
    with pytest.raises(DiskFullError, match="4.0 MiB needed"):
        guard.account(1 << 20)  # the reserve grows to 4 x the largest payload: 4 MiB > 3 MiB free


def test_space_guard_names_file_and_need(tmp_path, monkeypatch):
    import surgapp.session.diskspace as ds
    monkeypatch.setattr(ds, "free_bytes", lambda folder: 300 * 1024)
    guard = SpaceGuard(tmp_path / "recording.rrd", reserve_bytes=1 << 20, check_every_bytes=1)
    with pytest.raises(DiskFullError, match=r"recording\.rrd: the disk is full \(0\.3 MiB free, about 1\.0 MiB needed\)"):
        guard.account(10)
    with pytest.raises(DiskFullError):  # stays tripped: nothing more is logged
        guard.account(1)


def test_crashed_run_is_marked_failed_by_the_next_reader(tmp_path, env, sess):
    import signal
    import time
    from surgapp_testplugin.sessions import surgapp_cmd
    out = tmp_path / "sessions" / "probe-test" / "crashed"
    proc = subprocess.Popen(surgapp_cmd("run", str(sess), "-q", "--out", str(out), "--set", "params.hang_at=1"),
                            env=env, cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        t0 = time.monotonic()
        while not (out / "artifacts" / "hanging").exists():
            assert time.monotonic() - t0 < 60, "the run did not reach its hang"
            time.sleep(0.05)
        proc.send_signal(signal.SIGSEGV)  # what a native library's fault does; the fault handler sees it
        proc.wait(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode != 0
    assert json.loads((out / "run.json").read_text())["status"] == "running"
    assert "Segmentation fault" in (out / "crash.log").read_text()
    listed = run_cli(["runs", str(tmp_path / "sessions")], env, tmp_path)
    assert "crashed" in listed.stdout, listed.stdout
    info = json.loads((out / "run.json").read_text())
    assert info["status"] == "failed" and info["error_kind"] == "crashed"
    assert info["error"].startswith("the run's process crashed: Fatal Python error: Segmentation fault")


@pytest.mark.parametrize("override, message", [
    ("devices.camera.width=12000", "devices.camera.width (from --set): expected a finite integer in [16, 4096]"),
    ("devices.camera.calibration_views=100000000", "calibration_views (from --set): expected a finite integer in [3, 500]"),
    ("params.axis_length_m=inf", "params.axis_length_m (from --set): expected a finite number, got inf"),
    ("params.marker_length_m=nan", "params.marker_length_m (from --set): expected a finite number, got nan"),
])
def test_sizes_counts_and_lengths_have_ranges(tmp_path, override, message):
    from surgapp_testplugin.sessions import surgapp_cmd
    out = tmp_path / "r"
    p = subprocess.run(surgapp_cmd("run", "markers-sim", "-q", "--out", str(out), "--set", override),
                       capture_output=True, text=True, timeout=120, cwd=Path(__file__).parents[2])
    assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
    assert p.stderr.count("\n") == 1 and message in p.stderr, p.stderr
    assert not out.exists()  # refused before anything was written
