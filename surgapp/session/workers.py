"""Worker processes and temporary folders that never outlive the run that made them.

A run's worker processes (sweep pools, the glenoid navigation worker, Dask's local workers) must end when
their parent ends, however it ends: Ctrl-C and errors are handled by the pools themselves, but a parent
killed with SIGKILL (or the OOM killer) runs no cleanup at all.  Two mechanisms cover that:

- every worker we spawn runs ``watch_parent`` first: a daemon thread polls the parent's pid and exits the
  worker when the parent is gone (the worker was reparented) -- within ``POLL_S``.  (Linux's
  ``PR_SET_PDEATHSIG`` would be immediate, but it fires when the parent *thread* that spawned the worker
  ends, and the GUI runs plugins in a thread of their own.)
- temporary folders are named ``surgapp-<kind>-<pid>-<random>`` (``make_temp_dir``), so the next run (and
  every run's end) removes the folders whose creating process is dead (``remove_orphaned_temp_dirs``),
  including those of workers a cancelled run terminated.
"""

from __future__ import annotations

import multiprocessing
import os
import re
import shutil
import tempfile
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

POLL_S = 0.5
_TEMP_RE = re.compile(r"^surgapp-[a-z0-9]+(?:-[a-z0-9]+)*?-(\d+)-[A-Za-z0-9_]+$")


def watch_parent(parent_pid: int) -> None:
    """Make this (worker) process end when ``parent_pid`` ends; the initializer of every pool we start."""
    if os.getppid() != parent_pid:  # the parent died before we got here
        os._exit(1)

    def poll() -> None:
        while True:
            time.sleep(POLL_S)
            if os.getppid() != parent_pid:
                os._exit(1)

    threading.Thread(target=poll, name="surgapp-parent-watch", daemon=True).start()


def process_pool(max_workers: int) -> ProcessPoolExecutor:
    """A spawn-context process pool whose workers end with this process (see ``watch_parent``).

    Spawn, not fork: forking beside rerun's, Qt's and pybullet's threads is unsafe."""
    return ProcessPoolExecutor(max_workers=max_workers, mp_context=multiprocessing.get_context("spawn"),
                               initializer=watch_parent, initargs=(os.getpid(),))


def make_temp_dir(kind: str) -> Path:
    """A fresh temporary folder ``surgapp-<kind>-<pid>-<random>`` under the system temp dir."""
    if not re.fullmatch(r"[a-z0-9]+(?:-[a-z0-9]+)*", kind):
        raise ValueError(f"temporary folder kind must be lower-case words joined by '-', got {kind!r}")
    return Path(tempfile.mkdtemp(prefix=f"surgapp-{kind}-{os.getpid()}-"))


def pid_alive(pid: int) -> bool:
    """True while a process with this pid exists (it may belong to another user)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_orphaned_temp_dirs(root: str | Path | None = None) -> list[Path]:
    """Remove our temporary folders whose creating process is dead; returns what was removed."""
    base = Path(root) if root is not None else Path(tempfile.gettempdir())
    removed: list[Path] = []
    try:
        entries = list(base.iterdir())
    except OSError:
        return removed
    for entry in entries:
        m = _TEMP_RE.match(entry.name)
        if m is None or not entry.is_dir() or pid_alive(int(m.group(1))):
            continue
        shutil.rmtree(entry, ignore_errors=True)
        if not entry.exists():
            removed.append(entry)
    return removed
