"""Listing recorded runs: every folder below a directory that holds a ``run.json``."""

from __future__ import annotations

import json
import os
import platform
import shutil
from dataclasses import dataclass, field
from pathlib import Path


@dataclass(frozen=True)
class RunInfo:
    """One run folder as ``surgapp runs`` shows it."""

    path: Path
    name: str
    plugin: str
    start: str
    status: str
    metrics: dict = field(default_factory=dict)
    error: str | None = None

    @property
    def recording(self) -> Path:
        return self.path / "recording.rrd"


def read_run(run_dir: Path) -> RunInfo:
    """The run in ``run_dir``; an unreadable run.json is listed as status "unreadable" rather than hidden."""
    run_dir = Path(run_dir)
    try:
        info = json.loads((run_dir / "run.json").read_text(encoding="utf-8"))
        if not isinstance(info, dict):
            raise ValueError("not a JSON object")
    except (OSError, ValueError) as exc:
        return RunInfo(run_dir, run_dir.parent.name, "?", "", "unreadable", {}, f"run.json: {exc}")
    status = str(info.get("status", "?"))
    host = info.get("host")
    if status == "running" and isinstance(host, dict) and _process_gone(host):
        info = _mark_dead_run(run_dir, info)  # the process is gone without finishing: say how, once, on disk
    if status != "running" and info.get("error_kind") in DEAD_KINDS:
        status = str(info["error_kind"])
    elif status == "running" and info.get("status") == "failed":
        status = str(info.get("error_kind", "interrupted"))
    metrics, error = info.get("metrics"), info.get("error")
    if metrics is not None and not isinstance(metrics, dict):  # a hand-edited or foreign run.json
        metrics, error = {}, f"run.json: metrics is {type(metrics).__name__}, expected an object"
    return RunInfo(run_dir, str(info.get("name", run_dir.parent.name)), str(info.get("plugin", "?")),
                   str(info.get("start", "")), status, dict(metrics or {}), None if error is None else str(error))


DEAD_KINDS = ("interrupted", "crashed")


def _mark_dead_run(run_dir: Path, info: dict) -> dict:
    """run.json of a run whose process died: status failed, ``error_kind`` crashed (the fault handler left a
    traceback in crash.log) or interrupted (killed, power loss, a full disk), written back when possible so
    every later reader sees it."""
    crash = run_dir / "crash.log"
    try:
        fault = crash.read_text(encoding="utf-8", errors="replace").strip()
    except OSError:
        fault = ""
    if fault:
        kind, error = "crashed", f"the run's process crashed: {fault.splitlines()[0]} (traceback in {crash.name})"
    else:
        kind, error = "interrupted", "the run's process ended without finishing (killed or the machine stopped)"
        try:
            free = shutil.disk_usage(run_dir).free
        except OSError:
            free = None
        if free is not None and free < (1 << 20):
            error += f"; the disk holding it has only {free // 1024} KiB free, which may be why"
    marked = dict(info, status="failed", error=error, error_kind=kind)
    try:
        from surgapp.results.fileio import atomic_write_json
        atomic_write_json(run_dir / "run.json", marked, overwrite=True, backup=False)
    except Exception:  # noqa: BLE001 - a read-only or full disk: still listed correctly, just not persisted
        pass
    return marked


def _process_gone(host: dict) -> bool:
    pid = host.get("pid")
    if not isinstance(pid, int) or host.get("node") != platform.node():
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:
        return False
    return False


def find_runs(root: Path, max_depth: int = 4) -> list[RunInfo]:
    """Runs at or below ``root`` (a sessions folder, one session's folder or a run folder), oldest first."""
    root = Path(root)
    found: list[RunInfo] = []
    if (root / "run.json").is_file():
        return [read_run(root)]
    base_depth = len(root.parts)
    for dirpath, dirnames, filenames in os.walk(root):
        depth = len(Path(dirpath).parts) - base_depth
        dirnames[:] = sorted(d for d in dirnames if not d.startswith(".") and d != "artifacts")
        if "run.json" in filenames:
            found.append(read_run(Path(dirpath)))
            dirnames[:] = []
        elif depth >= max_depth:
            dirnames[:] = []
    return sorted(found, key=lambda r: (r.start, str(r.path)))


def resolve_run(arg: str | Path, roots: list[Path]) -> Path:
    """A run folder or .rrd from a path, or a run folder name looked up below ``roots``."""
    from surgapp.errors import ConfigError
    p = Path(arg).expanduser()
    if p.is_file() and p.suffix == ".rrd":
        return p
    if p.is_dir():
        if (p / "recording.rrd").is_file():
            return p / "recording.rrd"
        runs = find_runs(p)
        if runs:
            rec = runs[-1].recording  # a session's folder: its newest run
            if rec.is_file():
                return rec
        raise ConfigError(f"{p}: no recording.rrd in this folder or its runs")
    for root in roots:
        for run in reversed(find_runs(root)) if root.is_dir() else []:
            if run.path.name == str(arg) or run.name == str(arg):
                if run.recording.is_file():
                    return run.recording
    raise ConfigError(f"{arg}: not a run folder, a .rrd file, a run name or a session name with runs "
                      f"(see `surgapp runs`)")


def recording_finished(path: Path) -> bool:
    """False when the run that wrote ``path`` did not close it: its run.json says the run is still going, was
    killed or crashed.  The file alone cannot say: recordings are streamed without rerun's footer
    (surgapp.recording), so a .rrd outside a run folder counts as finished.

    ConfigError when the file is not a recording at all (empty, truncated in its header, another format).
    """
    import warnings

    import rerun as rr

    from surgapp.errors import ConfigError
    path = Path(path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "no footer": every surgapp recording, see above
        try:
            rr.chunk.RrdReader(str(path))
        except (RuntimeError, OSError, ValueError) as exc:
            reason = str(exc).split(": ", 1)[-1] if str(exc).startswith("Failed to read RRD file") else str(exc)
            raise ConfigError(f"{path}: not a readable rerun recording ({reason})") from None
    if not (path.parent / "run.json").is_file():
        return True
    return read_run(path.parent).status not in ("running", *DEAD_KINDS)
