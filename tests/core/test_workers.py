"""Worker processes end with their parent however it dies; orphaned temporary folders are removed."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from surgapp.session.workers import make_temp_dir, pid_alive, remove_orphaned_temp_dirs

SCRIPT = textwrap.dedent("""
    import os, sys, time
    from pathlib import Path
    from surgapp.session.sweep import SweepConfig, SweepRunner, Unit

    def unit(spec, seed):
        Path(spec).joinpath(f"{os.getpid()}.pid").write_text("")
        time.sleep(120)

    if __name__ == "__main__":
        out = sys.argv[1]
        units = [Unit(f"u{i}", out) for i in range(2)]
        SweepRunner(SweepConfig(executor="process", workers=2)).run(unit, units, 0)
""")


def _wait_for(pred, timeout: float) -> bool:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if pred():
            return True
        time.sleep(0.1)
    return pred()


@pytest.mark.skipif(sys.platform == "win32", reason="SIGKILL semantics")
def test_pool_workers_exit_when_the_parent_is_killed(tmp_path: Path) -> None:
    script = tmp_path / "sweep_main.py"
    script.write_text(SCRIPT)
    parent = subprocess.Popen([sys.executable, str(script), str(tmp_path)])
    try:
        assert _wait_for(lambda: len(list(tmp_path.glob("*.pid"))) == 2, 60), "workers did not start"
        workers = [int(p.stem) for p in tmp_path.glob("*.pid")]
        assert all(pid_alive(pid) for pid in workers)
        parent.send_signal(signal.SIGKILL)
        parent.wait(10)
        assert _wait_for(lambda: not any(pid_alive(pid) for pid in workers), 5.0), \
            f"workers {workers} outlived their killed parent"
    finally:
        if parent.poll() is None:
            parent.kill()
        for p in tmp_path.glob("*.pid"):
            try:
                os.kill(int(p.stem), signal.SIGKILL)
            except ProcessLookupError:
                pass


def test_orphaned_temp_dirs_are_removed_and_live_ones_kept(tmp_path: Path) -> None:
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    orphan = tmp_path / f"surgapp-sim-{dead.pid}-abc_12"
    orphan.mkdir()
    (orphan / "texture.png").write_bytes(b"x")
    mine = tmp_path / f"surgapp-glenoid-{os.getpid()}-xyz"
    mine.mkdir()
    other = tmp_path / f"unrelated-{dead.pid}-abc"
    other.mkdir()
    removed = remove_orphaned_temp_dirs(tmp_path)
    assert removed == [orphan] and not orphan.exists()
    assert mine.exists() and other.exists()


def test_make_temp_dir_carries_kind_and_pid() -> None:
    d = make_temp_dir("sim-probe")
    try:
        assert d.name.startswith(f"surgapp-sim-probe-{os.getpid()}-")
        assert d.is_dir()
    finally:
        d.rmdir()
    with pytest.raises(ValueError, match="lower-case"):
        make_temp_dir("../evil")
