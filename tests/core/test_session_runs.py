"""Listing runs: every run.json below a folder, unreadable ones shown rather than hidden."""

import json

from surgapp.session.runs import find_runs, read_run, resolve_run


def write_run(folder, **info):
    folder.mkdir(parents=True)
    (folder / "run.json").write_text(json.dumps(info))
    (folder / "recording.rrd").write_bytes(b"")
    return folder


def test_find_runs_orders_by_start_and_reads_status_and_metrics(tmp_path):
    write_run(tmp_path / "a" / "2", name="a", plugin="p", start="2026-01-02T00:00:00Z", status="failed", error="boom")
    write_run(tmp_path / "a" / "1", name="a", plugin="p", start="2026-01-01T00:00:00Z", status="completed",
              metrics={"rms_mm": 0.5})
    bad = tmp_path / "b" / "1"
    bad.mkdir(parents=True)
    (bad / "run.json").write_text("{not json")
    runs = find_runs(tmp_path)
    assert [(r.name, r.status) for r in runs] == [("b", "unreadable"), ("a", "completed"), ("a", "failed")]
    assert runs[1].metrics == {"rms_mm": 0.5} and runs[2].error == "boom"
    assert "run.json" in runs[0].error
    assert find_runs(tmp_path / "a" / "1")[0].status == "completed"  # a run folder itself


def test_running_status_of_a_dead_process_reads_as_interrupted(tmp_path):
    import platform
    import subprocess
    import sys
    pid = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                         text=True).stdout.strip()
    run = write_run(tmp_path / "r", name="x", status="running", host={"pid": int(pid), "node": platform.node()})
    assert read_run(run).status == "interrupted"
    import os
    alive = write_run(tmp_path / "s", name="x", status="running", host={"pid": os.getpid(), "node": platform.node()})
    assert read_run(alive).status == "running"


def test_wrongly_shaped_run_json_is_listed_not_a_crash(tmp_path):
    write_run(tmp_path / "m" / "1", name="m", status="completed", metrics=[1, 2], host="laptop")
    write_run(tmp_path / "n" / "1", name="n", status="running", host=["x"], error={"kind": "io"})
    (tmp_path / "o" / "1").mkdir(parents=True)
    (tmp_path / "o" / "1" / "run.json").write_bytes(bytes(range(128, 256)))
    runs = {r.name: r for r in find_runs(tmp_path)}
    assert runs["m"].metrics == {} and "metrics is list" in runs["m"].error
    assert runs["n"].status == "running" and runs["n"].error == "{'kind': 'io'}"
    assert runs["o"].status == "unreadable" and "utf-8" in runs["o"].error


def test_resolve_run_by_folder_file_or_name(tmp_path):
    a = write_run(tmp_path / "sessions" / "demo" / "20260101T000000Z", name="demo", start="1", status="completed")
    b = write_run(tmp_path / "sessions" / "demo" / "20260102T000000Z", name="demo", start="2", status="completed")
    roots = [tmp_path / "sessions"]
    assert resolve_run(str(a), roots) == a / "recording.rrd"
    assert resolve_run(str(a / "recording.rrd"), roots) == a / "recording.rrd"
    assert resolve_run("demo", roots) == b / "recording.rrd"  # a session name: its newest run
    assert resolve_run("20260101T000000Z", roots) == a / "recording.rrd"
    assert resolve_run(str(tmp_path / "sessions" / "demo"), roots) == b / "recording.rrd"


def test_a_file_that_is_not_a_recording_is_bad_input(tmp_path, capsys):
    import pytest

    from surgapp import cli
    from surgapp.errors import ConfigError
    from surgapp.session.runs import recording_finished
    bad = tmp_path / "recording.rrd"
    bad.write_bytes(b"not a rerun file at all" * 10)
    with pytest.raises(ConfigError, match=r"recording.rrd: not a readable rerun recording \(Not an RRD file"):
        recording_finished(bad)
    assert cli.main(["review", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not a readable rerun recording" in err
