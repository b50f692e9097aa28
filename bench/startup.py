"""Benchmark start-up: `surgapp plugins` and the GUI window becoming visible, beside `python -c "import surgapp"`.

    python bench/startup.py [--repeat N] [--json PATH]

Each figure is the median wall time of N fresh processes (default 3, after one warm-up), started the way a
user starts them (with bytecode caches, which this machine's PYTHONDONTWRITEBYTECODE would otherwise
disable).
The GUI is `surgapp gui` itself; its window counts as visible once X reports it viewable (``xwininfo``),
so the time includes the CLI, discovery, Qt, VTK and the first map.  Without a display the benchmark
re-runs itself under ``xvfb-run``.  Anchors, measured in the same run: the bare interpreter
(``python -c pass``) and ``python -c "import surgapp"``.  Per-plugin import times of the entry-point
modules are listed too (a light plugin module takes milliseconds).  Targets (issue 18): plugins <= 1 s,
GUI window <= 3 s.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

TARGETS = {"plugins_s": 1.0, "gui_window_s": 3.0}


def user_env() -> dict[str, str]:
    """The environment of a user's installation: bytecode caches used (this machine sets
    PYTHONDONTWRITEBYTECODE, which recompiles every module at every start), kept outside the repository."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    env["PYTHONPYCACHEPREFIX"] = str(Path(tempfile.gettempdir()) / "surgapp-bench-pycache")
    return env


def timed(cmd: list[str]) -> float:
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=user_env())
    return time.perf_counter() - t0


def surgapp_command() -> list[str]:
    exe = shutil.which("surgapp")
    return [exe] if exe else [sys.executable, "-m", "surgapp.cli"]


def gui_window_seconds(timeout: float = 180.0) -> float:
    """Start `surgapp gui`, poll X until its window is viewable, return the elapsed time, stop the GUI."""
    env = dict(user_env(), QT_QPA_PLATFORM="xcb")
    t0 = time.perf_counter()
    proc = subprocess.Popen(surgapp_command() + ["gui"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            env=env)
    try:
        while time.perf_counter() - t0 < timeout:
            if _window_viewable("surgapp"):
                return time.perf_counter() - t0
            if proc.poll() is not None:
                raise RuntimeError(f"surgapp gui exited with {proc.returncode} before showing its window")
            time.sleep(0.01)
        raise RuntimeError(f"no surgapp window within {timeout} s")
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()


def _window_viewable(title: str, min_side: int = 200) -> bool:
    """True once a top-level window whose title starts with ``title`` is mapped (Qt also makes small
    unmapped helper windows with the application's name, so size and map state are checked)."""
    tree = subprocess.run(["xwininfo", "-root", "-children"], capture_output=True, text=True).stdout
    for m in re.finditer(r"^\s+(0x[0-9a-f]+) \"" + re.escape(title) + r"[^\"]*\".*?(\d+)x(\d+)\+", tree, re.M):
        if int(m.group(2)) >= min_side and int(m.group(3)) >= min_side:
            info = subprocess.run(["xwininfo", "-id", m.group(1)], capture_output=True, text=True).stdout
            if "IsViewable" in info:
                return True
    return False


def plugin_import_seconds() -> dict[str, float]:
    code = ("import json; from surgapp.plugin.discovery import discover; "
            "c = discover(); print(json.dumps({k: round(v, 3) for k, v in c.load_s.items()}))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--json", type=Path, default=None, metavar="PATH")
    ap.add_argument("--no-gui", action="store_true", help="skip the GUI window measurement")
    args = ap.parse_args()
    has_display = bool(os.environ.get("DISPLAY"))
    if not args.no_gui and not has_display and shutil.which("xvfb-run") and not os.environ.get("_SURGAPP_BENCH_XVFB"):
        env = dict(os.environ, _SURGAPP_BENCH_XVFB="1")
        os.execvpe("xvfb-run", ["xvfb-run", "-a", "-s", "-screen 0 1600x1000x24", sys.executable, *sys.argv], env)

    def median_of(fn) -> float:
        fn()  # warm-up: bytecode caches written, files in the page cache
        return statistics.median(fn() for _ in range(args.repeat))

    results = {
        "python_pass_s": median_of(lambda: timed([sys.executable, "-c", "pass"])),
        "import_surgapp_s": median_of(lambda: timed([sys.executable, "-c", "import surgapp"])),
        "plugins_s": median_of(lambda: timed(surgapp_command() + ["plugins"])),
    }
    if not args.no_gui and os.environ.get("DISPLAY") and shutil.which("xwininfo"):
        results["gui_window_s"] = median_of(gui_window_seconds)
    results["plugin_module_import_s"] = plugin_import_seconds()
    results["load_average"] = [round(v, 2) for v in os.getloadavg()]

    print(f"start-up, median of {args.repeat} fresh processes (load average {results['load_average']})")
    print(f"{'':34} {'ours s':>8} {'target s':>9}")
    print(f"{'python -c pass (anchor)':34} {results['python_pass_s']:8.2f}")
    print(f"{'python -c import surgapp (anchor)':34} {results['import_surgapp_s']:8.2f}")
    print(f"{'surgapp plugins':34} {results['plugins_s']:8.2f} {TARGETS['plugins_s']:9.1f}")
    if "gui_window_s" in results:
        print(f"{'surgapp gui: window visible':34} {results['gui_window_s']:8.2f} {TARGETS['gui_window_s']:9.1f}")
    else:
        print("surgapp gui: not measured (no display, no xvfb-run or no xwininfo)")
    for name, seconds in sorted(results["plugin_module_import_s"].items()):
        print(f"  plugin module {name + ':':22} {seconds:8.3f} s")
    if args.json is not None:
        from surgapp.results.fileio import atomic_write_json
        atomic_write_json(args.json, results, overwrite=True)


if __name__ == "__main__":
    main()
