"""Benchmark the live AR view: displayed rate and capture-to-display latency in the real GUI.

    python bench/gui.py [--json PATH] [--frames N] [--recordings DIR] [--plugins markers,dodecapen]

markers, for 1280x720 and 640x480: records markers-sim at that size once (``record = "DIR"`` on its camera;
reused from ``--recordings`` when there), then plays the recording back in real time at 30 fps
(``backend = "playback"``, ``realtime = true``: a live camera, read on its own thread while the run has a
view, see ``surgapp.devices.live``) with the markers plugin running on it, in the main window (under Xvfb
when there is no display: the script re-runs itself under ``xvfb-run``).  dodecapen, at 1280x720: records
dodecapen-sim's pen camera once (its turning and pivot videos, then 3 distances x 2 captures x 40 frames of
hand motion, no dropouts: 375 frames), with the pen model that run calibrated (object + pivot calibration,
``<recording>.pen_model.json``) and the camera's simulated calibration embedded in the recording; then plays
it back the same way with dodecapen tracking on it (``model`` = that file, no pivot step, no scope: the AR
view shows the pen camera with the pen model's outlines and tip).  It prints, beside the camera's
rate (the anchor, measured in the same run from the frames the camera delivered), the frames per second
the AR view painted a new camera image and the median / p95 latency from the camera's stamp to the paint
that showed it; the overlays' own rate and age (each picture is painted with the overlays of the newest
frame the plugin finished: their age is that frame's stamp to the paint); where the time goes (the AR
view's preparation thread, its paint, the world view's redraws on the GUI thread, and the CPU each thread
used, in % of a core and in ms per frame it handled: what must fit in this machine's 2 cores).
Responsiveness: a 20 Hz timer's lateness and a posted event's time to be handled, on the GUI thread
during the run.  ``--json PATH`` writes the same figures.

Targets (issue 18): >= 30 displayed fps at 1280x720, latency median <= 50 ms, p95 <= 100 ms, input events
handled within 50 ms (for both plugins).

``--json PATH``: the issue's form for markers, ``{"1280x720": {"camera_fps": .., "displayed_fps": ..,
"latency_ms_median": .., "latency_ms_p95": .., ...}, "640x480": {...}}``, and dodecapen beside it under
``"dodecapen/1280x720"`` (the same keys).
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SIZES = {"1280x720": dict(width=1280, height=720, fx=1100.0, fy=1092.0, cx=645.0, cy=355.0),
         "640x480": dict(width=640, height=480, fx=620.0, fy=615.0, cx=324.5, cy=236.5)}
WARMUP_S = 1.0  # the first second (VTK and EGL start-up) is not counted
PLUGIN_SIZES = {"markers": None, "dodecapen": ("1280x720",)}  # None: --sizes; dodecapen-sim's camera is 1280x720
# dodecapen-sim shortened for a recording: the turning (90) and pivot (45) videos, 3 x 2 captures of 40 frames
# (scope_every: never grab the simulated scope, whose every grab advances the shared sim clock by a frame and
# leaves a 67 ms hole in the pen camera's 30 fps stream)
DODECAPEN_RECORD = {"params.distances_m": "[0.2, 0.3, 0.4]", "params.captures": "2", "params.frames_per_capture": "40",
                    "params.dropout_frames": "0", "params.scope_every": "1000000"}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, help="write the figures to this JSON file")
    ap.add_argument("--frames", type=int, default=240, help="frames per recording (30 fps: 8 s)")
    ap.add_argument("--recordings", type=Path, help="keep the recordings here and reuse them next time")
    ap.add_argument("--sizes", default="1280x720,640x480", help="markers' sizes")
    ap.add_argument("--plugins", default="markers,dodecapen")
    ap.add_argument("--one", help=argparse.SUPPRESS)  # internal: measure one PLUGIN/SIZE in this process
    ap.add_argument("--stages-of", help=argparse.SUPPRESS)  # internal: the per-stage costs of one size
    args = ap.parse_args()
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        if not shutil.which("xvfb-run"):
            print("bench/gui.py needs a display or xvfb-run (apt-get install xvfb xauth)", file=sys.stderr)
            return 2
        return subprocess.call(["xvfb-run", "-a", "-s", "-screen 0 1600x1000x24", sys.executable, *sys.argv])
    if args.one:
        return measure_one(args.one, Path(args.recordings), args.json)
    if args.stages_of:
        return stage_costs(args.stages_of, Path(args.recordings), args.json)
    work = Path(tempfile.mkdtemp(prefix="surgapp-bench-gui-"))
    recordings = args.recordings or work / "recordings"
    results: dict[str, dict] = {}
    runs = [(plugin, size) for plugin in args.plugins.split(",")
            for size in (PLUGIN_SIZES[plugin] or args.sizes.split(","))]
    try:
        for plugin, size in runs:
            rec = recordings / f"{plugin}-sim-{size}"
            if not (rec / "stamps.csv").exists():
                RECORDERS[plugin](size, rec, args.frames, work)
            key = size if plugin == "markers" else f"{plugin}/{size}"  # the keys for markers
            out = work / f"{plugin}-{size}.json"
            # one process per run: each starts its window, VTK and EGL afresh as a user's would
            subprocess.run([sys.executable, __file__, "--one", f"{plugin}/{size}", "--recordings", str(recordings),
                            "--json", str(out)], check=True)
            results[key] = json.loads(out.read_text())
            if plugin == "markers":  # the view's stages do not depend on the plugin
                subprocess.run([sys.executable, __file__, "--stages-of", size, "--recordings", str(recordings),
                                "--json", str(out)], check=True)
                results[key]["stages_cpu_ms"] = json.loads(out.read_text())
    finally:
        shutil.rmtree(work, ignore_errors=True)
    report(results)
    if args.json:
        sys.path.insert(0, str(REPO))
        from surgapp.results.fileio import atomic_write_json
        atomic_write_json(args.json, results, overwrite=True)
    return 0


def record(size: str, rec: Path, frames: int, work: Path) -> None:
    """markers-sim at ``size``, its camera recorded to ``rec`` uncompressed, as a 30 fps camera is recorded
    (a 1280x720 PNG takes ~25 ms of a core to decode: the playback, not the view, would set the rate)."""
    sets = [f"devices.camera.{k}={v}" for k, v in SIZES[size].items()]
    cmd = [sys.executable, "-m", "surgapp.cli", "run", "markers-sim", "--quiet", "--out", str(work / f"rec-run-{size}"),
           "--set", f"params.max_frames={frames}", "--set", f'devices.camera.record="{rec}"',
           "--set", 'devices.camera.record_format="bmp"']
    for s in sets:
        cmd += ["--set", s]
    print(f"recording markers-sim at {size} ({frames} frames) ...", flush=True)
    rec.parent.mkdir(parents=True, exist_ok=True)
    subprocess.run(cmd, check=True, cwd=REPO, stdout=subprocess.DEVNULL)


def record_dodecapen(size: str, rec: Path, frames: int, work: Path) -> None:
    """dodecapen-sim (shortened: ``DODECAPEN_RECORD``) with its pen camera recorded to ``rec`` uncompressed and
    the pen model it calibrated saved beside it (``frames`` is markers' only: the protocol sets the count)."""
    model = pen_model_path(rec)
    if model.exists():
        model.unlink()  # the model of an unfinished earlier recording (save_model refuses to overwrite)
    cmd = [sys.executable, "-m", "surgapp.cli", "run", "dodecapen-sim", "--quiet", "--out", str(work / "rec-run-dodecapen"),
           "--set", f'devices.camera.record="{rec}"', "--set", 'devices.camera.record_format="bmp"',
           "--set", f'params.save_model="{model}"']
    for k, v in DODECAPEN_RECORD.items():
        cmd += ["--set", f"{k}={v}"]
    print(f"recording dodecapen-sim's pen camera at {size} ...", flush=True)
    rec.parent.mkdir(parents=True, exist_ok=True)
    subprocess.run(cmd, check=True, cwd=REPO, stdout=subprocess.DEVNULL)


def pen_model_path(rec: Path) -> Path:
    return rec.with_name(rec.name + ".pen_model.json")


RECORDERS = {"markers": record, "dodecapen": record_dodecapen}


def playback_session(plugin: str, size: str, rec: Path, path: Path) -> Path:
    """The plugin's sim session with its camera replaced by the recording played in real time."""
    camera = f'[devices.camera]\nbackend = "playback"\npath = "{rec}"\nrealtime = true\n\n'
    if plugin == "dodecapen":
        params = (f'[params]\nmodel = "{pen_model_path(rec)}"\npivot = false\nmax_frames = 0\nrecord_every = 2\n')
        seed = 15
    else:
        text = (REPO / "sessions" / "markers-sim.toml").read_text(encoding="utf-8")
        params = text[text.index("[params]"):].replace("max_frames = 60", "max_frames = 0")
        seed = 7
    path.write_text(f'name = "bench-gui-{plugin}-{size}"\nplugin = "{plugin}"\nseed = {seed}\n\n{camera}{params}',
                    encoding="utf-8")
    return path


def measure_one(run: str, recordings: Path, out: Path) -> int:
    """Run the playback session of ``run`` (PLUGIN/SIZE) in the main window and write its figures to ``out``."""
    from PySide6.QtCore import QCoreApplication, QEvent, QTimer
    from PySide6.QtWidgets import QApplication

    from surgapp.gui.main_window import MainWindow
    from surgapp.gui.theme import apply_dark_theme

    plugin, size = run.split("/") if "/" in run else ("markers", run)
    work = Path(tempfile.mkdtemp(prefix="surgapp-bench-gui-one-"))
    session = playback_session(plugin, size, recordings / f"{plugin}-sim-{size}", work / "session.toml")
    app = QApplication.instance() or QApplication(["surgapp-bench"])
    apply_dark_theme(app)
    win = MainWindow(interactive=False, run_out=work / "run", session_dirs_=[work])
    win.resize(1600, 1000)
    win.show()
    if not win.load_session(session):
        print(f"bench/gui.py: cannot load {session}: {win.session_info.text()}", file=sys.stderr)
        return 1
    painted, shown, timer_late, event_s = [], [], [], []
    plugin_s: dict[int, tuple[float, float]] = {}
    win.ar_view.paint_listeners.append(painted.append)
    world_s: list[tuple[float, float]] = []  # the 3D world view's redraws on the GUI thread: (wall, CPU) s
    world_refresh = win.world_view.refresh

    def timed_world_refresh(*a, **k):
        t, c = time.perf_counter(), time.thread_time()
        try:
            return world_refresh(*a, **k)
        finally:
            world_s.append((time.perf_counter() - t, time.thread_time() - c))
    win.world_view.refresh = timed_world_refresh

    def on_scene(scene) -> None:
        """The frames the camera delivered to the view (a live camera's reader shows every one; otherwise
        the plugin shows each frame it grabs) and when the plugin showed the frame its overlays belong to."""
        bg, of = scene.background, scene.overlay_frame
        worker = win.worker
        frames = worker.frames if worker is not None else None
        if bg is not None and (not shown or shown[-1][1] != bg.index):
            shown.append((time.monotonic(), bg.index))
            live = worker is not None and worker.ctx is not None and \
                getattr(worker.ctx.devices.get("camera"), "live", False)
            if frames is not None and not live:  # camera stamp to the plugin's show_frame
                plugin_s[bg.index] = (frames.now() - bg.stamp, time.monotonic())
        if of is not None and of.index not in plugin_s and frames is not None:
            plugin_s[of.index] = (frames.now() - of.stamp, time.monotonic())

    probe = {"next": None}

    def tick() -> None:
        if "start" not in cpu and shown and time.monotonic() >= shown[0][0] + WARMUP_S:
            now = time.monotonic()  # the span the rates are measured over: from a second after the first frame
            cpu.update(start=thread_cpu(), last=thread_cpu(), t=now, t_last=now)
        elif "start" in cpu and time.monotonic() - cpu["t_last"] >= CPU_SAMPLE_S:
            cpu["last"].update(thread_cpu())  # threads that end before the run does keep their last figure
            cpu["t_last"] = time.monotonic()
        now = time.monotonic()
        if probe["next"] is not None:
            timer_late.append(now - probe["next"])
        probe["next"] = now + 0.05
        posted = time.monotonic()
        QTimer.singleShot(0, lambda: event_s.append(time.monotonic() - posted))
        QCoreApplication.postEvent(win, QEvent(QEvent.Type.User))

    timer = QTimer()
    timer.setInterval(50)
    timer.timeout.connect(tick)
    outcome = {}

    cpu: dict = {}

    def finished(o) -> None:
        if "start" in cpu:
            cpu["last"].update(thread_cpu())
            cpu["t_last"] = time.monotonic()
        outcome["o"] = o
        timer.stop()
        QTimer.singleShot(200, app.quit)

    def start() -> None:
        if not win.start_run():
            print(f"bench/gui.py: run did not start: {win.last_error}", file=sys.stderr)
            app.quit()
            return
        win.sink.subscribe(on_scene)
        outcome["worker"] = win.worker
        timer.start()

    win.run_finished.connect(finished)
    QTimer.singleShot(300, start)
    app.exec()
    o = outcome.get("o")
    if o is None or o.status != "completed":
        print(f"bench/gui.py: the {run} run did not complete: {getattr(o, 'error', None)}", file=sys.stderr)
        return 1
    figures = summarise(painted, shown, timer_late, event_s, win, plugin_s)
    figures["cpu_percent_of_a_core"] = cpu_share(cpu)
    figures["world_view_redraws"] = len(world_s)
    figures["world_view_ms_median"] = 1000 * statistics.median(w for w, _ in world_s) if world_s else float("nan")
    figures["world_view_cpu_ms_median"] = 1000 * statistics.median(c for _, c in world_s) if world_s else float("nan")
    figures["cpu_ms_per_frame"] = cpu_per_frame(cpu, painted, shown, plugin_s)
    camera = outcome["worker"].ctx.devices["camera"]
    stamps = camera._stamps or []
    figures["recorded_fps"] = (len(stamps) - 1) / (stamps[-1] - stamps[0]) if len(stamps) > 1 else float("nan")
    figures["skipped_by_camera"] = camera.skipped  # frames whose time passed before anyone grabbed them
    figures["live_reader"] = bool(getattr(camera, "live", False))
    win.close()
    from surgapp.results.fileio import atomic_write_json
    atomic_write_json(out, figures, overwrite=True)
    shutil.rmtree(work, ignore_errors=True)
    return 0


def summarise(painted: list, shown: list, timer_late: list, event_s: list, win, plugin_s: dict) -> dict:
    """The figures of one run, over the time after the warm-up second."""
    t0 = (shown[0][0] if shown else 0.0) + WARMUP_S
    t1 = shown[-1][0] if shown else 0.0
    cam = [t for t, _ in shown if t >= t0]
    disp = [p for p in painted if t0 <= p.at <= t1 + 0.2]
    span = max(1e-9, t1 - t0)
    lat = sorted(p.latency_s * 1000 for p in disp if p.latency_s is not None)
    # the plugin's share: camera stamp to its show_frame, for the frames whose overlays were painted
    overlay_frames = sorted({p.overlay_index for p in win.ar_view.overlays_painted
                             if t0 <= p.at <= t1 + 0.2 and p.overlay_index is not None})
    plugin = sorted(plugin_s[i][0] * 1000 for i in overlay_frames if i in plugin_s)
    offered = {i: t for t, i in shown}
    view_ms = sorted((p.at - offered[p.index]) * 1000 for p in disp if p.index in offered)
    overlay_age = sorted(p.overlay_age_s * 1000 for p in disp if p.overlay_age_s is not None)

    def q(v: list, f: float) -> float:
        return float(v[min(len(v) - 1, int(round(f * (len(v) - 1))))]) if v else float("nan")

    view = win.ar_view
    return {
        "camera_fps": len(cam) / span,
        "displayed_fps": len(disp) / span,
        "latency_ms_median": q(lat, 0.5),
        "latency_ms_p95": q(lat, 0.95),
        "plugin_ms_median": q(plugin, 0.5),  # camera stamp to the plugin's show_frame (grab, detection)
        "view_ms_median": q(view_ms, 0.5),  # the view got the frame -> the paint: its own share of the latency
        "view_ms_p95": q(view_ms, 0.95),
        # overlays: new plugin results painted per second, and their age at the paint (camera stamp of the
        # frame they were computed on to the paint); equal to the picture's when the plugin showed each frame
        "overlay_fps": len(overlay_frames) / span,
        "overlay_age_ms_median": q(overlay_age, 0.5),
        "overlay_age_ms_p95": q(overlay_age, 0.95),
        "frames_delivered": len(shown),
        "frames_displayed": len(painted),
        "dropped_by_view": view.slot.dropped,
        "prepare_ms_median": 1000 * statistics.median(view.prepare_s) if view.prepare_s else float("nan"),
        "paint_ms_median": 1000 * statistics.median(view.paint_s) if view.paint_s else float("nan"),
        "overlay_renders": view._overlay.renders,
        "timer_late_ms_p95": q(sorted(x * 1000 for x in timer_late), 0.95),
        "event_ms_max": max(event_s) * 1000 if event_s else float("nan"),
        "event_ms_p95": q(sorted(x * 1000 for x in event_s), 0.95),
    }


def thread_cpu() -> dict:
    """CPU seconds so far of each of this process's threads and of the X server: {id: (role, s)}."""
    import threading
    roles = {t.native_id: t.name for t in threading.enumerate() if t.native_id is not None}
    main = threading.main_thread().native_id
    tick = os.sysconf("SC_CLK_TCK")
    out: dict = {}
    for task in Path("/proc/self/task").iterdir():
        try:
            fields = (task / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        tid, secs = int(task.name), (int(fields[11]) + int(fields[12])) / tick
        name = roles.get(tid, "")
        role = ("GUI thread" if tid == main else "camera reader" if name.startswith("surgapp-camera") else
                "view preparer" if name == "surgapp-ar-view" else "plugin" if name.startswith("surgapp-run") else
                "other threads (OpenCV pool, llvmpipe, rerun, Qt)")
        out[tid] = (role, secs)
    out["X"] = ("X server", _xserver_cpu(tick))
    return out


CPU_SAMPLE_S = 0.5  # thread CPU sampled this often on the GUI thread (reading /proc costs it ~1 ms)


def _xserver_cpu(tick: int) -> float:
    """CPU seconds of the Xvfb serving this DISPLAY (0 when it is not ours to read)."""
    try:
        fields = (Path("/proc") / str(_xserver_pid()) / "stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / tick
    except (OSError, ValueError):
        return 0.0


@functools.lru_cache(maxsize=1)
def _xserver_pid() -> int:
    display = os.environ.get("DISPLAY", "").encode()
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            cmd = (proc / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if cmd and cmd[0].endswith(b"Xvfb") and display in cmd:
            return int(proc.name)
    return 0


def cpu_share(cpu: dict) -> dict:
    """CPU used by each role from the end of the warm-up to the end of the run, in % of one core (this
    machine has 2: 200 % is all of it)."""
    if "start" not in cpu:
        return {}
    span = max(1e-9, cpu["t_last"] - cpu["t"])
    out: dict[str, float] = {}
    for key, (role, secs) in cpu["last"].items():
        out[role] = out.get(role, 0.0) + 100 * (secs - cpu["start"].get(key, (role, 0.0))[1]) / span
    return out


def cpu_per_frame(cpu: dict, painted: list, shown: list, plugin_s: dict) -> dict:
    """CPU ms per frame each role handled in the measured span: the camera reader per camera frame, the
    view's preparer per painted frame, the plugin per frame it showed.  (The GUI thread's work is mostly
    per second, not per frame: its paint is ``paint_ms_median``, the world view's redraws are counted.)"""
    if "start" not in cpu:
        return {}
    t0, t1 = cpu["t"], cpu["t_last"]
    span = max(1e-9, t1 - t0)
    share = cpu_share(cpu)
    n_cam = sum(1 for t, _ in shown if t0 <= t <= t1)
    n_view = sum(1 for p in painted if t0 <= p.at <= t1)
    n_plugin = sum(1 for _, t in plugin_s.values() if t0 <= t <= t1)
    per = {"camera reader": n_cam, "view preparer": n_view, "plugin": n_plugin}
    return {role: 10 * share.get(role, 0.0) * span / max(1, n) for role, n in per.items()}


STAGE_FRAMES = 40
VIEW_SIZE = (900, 560)  # about the AR view's size in a 1600x1000 window


def stage_costs(size: str, recordings: Path, out: Path) -> int:
    """CPU time (all threads of the process, so machine load inflates it less than wall time) per displayed
    frame of each stage, for the VTK-only view this replaced (everything on the GUI thread: overlays drawn
    and undistorted at full size, the image converted to vtkImageData, uploaded as a texture and the
    window rendered) and for this one (picture at the view's size, the 2D marks on a layer of their own,
    the overlay rendered offscreen, all painted with QPainter).  Every frame moves the scene, so the overlay is rendered each time (its worst
    case; in a still scene it is reused)."""
    import numpy as np
    from PySide6.QtGui import QGuiApplication, QImage, QPainter
    from surgapp.devices.factory import DeviceEnv
    from surgapp.devices.playback import open_playback_camera
    from surgapp.frames import FrameRegistry
    from surgapp.plugin.visuals import Mesh, Overlay2D, Scene
    from surgapp.render.ar_view import ARRenderer, bgr_to_vtk_image, compose_background
    from surgapp.render.offscreen import offscreen_window
    from surgapp.render.overlay import OverlayRenderer, Viewport, display_intrinsics, display_picture

    app = QGuiApplication.instance() or QGuiApplication(["bench"])  # noqa: F841 (QPainter needs it)
    reg = FrameRegistry(clock=lambda: 0.0)
    cam = open_playback_camera("camera", {"path": str(recordings / f"markers-sim-{size}")},
                               DeviceEnv(frames=reg, clock=lambda: 0.0)).open()
    frames = [cam.grab() for _ in range(STAGE_FRAMES)]

    def scene(i: int):
        items = {}
        for k in range(3):
            T = np.eye(4)
            T[:3, 3] = [0.04 * (k - 1) + 0.002 * np.sin(i / 5), 0.01 * np.cos(i / 7), 0.3]
            reg.set(frames[i].frame, f"marker_{k}", T, static=True)
            items[f"m{k}"] = Mesh(f"m{k}", f"marker_{k}", primitive="axes", size=(0.04,))
            items[f"m{k}/face"] = Mesh(f"m{k}/face", f"marker_{k}", primitive="box", size=(0.04, 0.04, 5e-4),
                                       color=(0.1, 0.8, 0.3), opacity=0.35)
        items["ov"] = Overlay2D("ov", frames[i].frame, lines=(((100.0 + i, 100.0), (300.0, 200.0), (200.0, 300.0)),))
        return Scene(items, frames[i].frame, frames[i])

    def cpu(fn) -> float:
        t = time.process_time()
        fn()
        return (time.process_time() - t) * 1000

    old: dict[str, list[float]] = {"overlays + undistort (full size)": [], "to vtkImageData": [],
                                   "VTK texture upload + render": []}
    window = offscreen_window(VIEW_SIZE)
    ar = ARRenderer(window)
    image = ar._image
    for i in range(STAGE_FRAMES):
        sc = scene(i)
        composed = {}
        old["overlays + undistort (full size)"].append(cpu(lambda: composed.setdefault("img",
                                                                                     compose_background(sc.background, sc))))
        old["to vtkImageData"].append(cpu(lambda: bgr_to_vtk_image(composed["img"], image)))
        ar._last_background = sc.background  # the image is set: update() only places the camera and actors

        def render_old() -> None:
            ar.update(sc, reg, VIEW_SIZE)
            window.Render()
        old["VTK texture upload + render"].append(cpu(render_old))
    window.Finalize()
    new: dict[str, list[float]] = {"picture at view size (preparer)": [], "2D marks layer (preparer)": [],
                                   "overlay render + read (preparer)": [], "QPainter paint (GUI thread)": []}
    from surgapp.gui.ar_view import _marks_layer
    overlay = OverlayRenderer()
    target = QImage(VIEW_SIZE[0], VIEW_SIZE[1], QImage.Format.Format_RGB32)
    for i in range(STAGE_FRAMES):
        sc = scene(i)
        h, w = sc.background.image.shape[:2]
        vp = Viewport.fit(VIEW_SIZE, (w, h))
        got = {}
        bare = Scene({}, sc.camera_frame, sc.background)  # the view draws the 2D marks on a layer of their own
        marks = tuple(it for it in sc.items.values() if isinstance(it, Overlay2D))
        new["picture at view size (preparer)"].append(cpu(lambda: got.setdefault("pic", display_picture(sc.background, bare, vp))))
        new["2D marks layer (preparer)"].append(cpu(lambda: got.setdefault(
            "marks", _marks_layer(marks, sc.background, display_intrinsics(sc.background, vp), vp))))
        new["overlay render + read (preparer)"].append(cpu(lambda: got.setdefault(
            "rgba", overlay.render(sc, reg, display_intrinsics(sc.background, vp), sc.background.stamp))))

        def paint() -> None:
            pic, rgba = got["pic"], got["rgba"]
            qp = QImage(pic.data, vp.width, vp.height, pic.strides[0], QImage.Format.Format_BGR888)
            qo = QImage(rgba.data, rgba.shape[1], rgba.shape[0], rgba.strides[0], QImage.Format.Format_RGBA8888_Premultiplied)
            painter = QPainter(target)
            painter.drawImage(vp.x0, vp.y0, qp)
            painter.drawImage(vp.x0, vp.y0, qo)
            mk = got["marks"]
            painter.drawImage(vp.x0, vp.y0, QImage(mk.data, mk.shape[1], mk.shape[0], mk.strides[0],
                                                   QImage.Format.Format_RGBA8888_Premultiplied))
            painter.end()
        new["QPainter paint (GUI thread)"].append(cpu(paint))
    overlay.close()
    med = {"old": {k: statistics.median(v[2:]) for k, v in old.items()},
           "new": {k: statistics.median(v[2:]) for k, v in new.items()}}
    from surgapp.results.fileio import atomic_write_json
    atomic_write_json(out, med, overwrite=True)
    return 0


def report(results: dict[str, dict]) -> None:
    print(f"uptime: {os.popen('uptime').read().strip()}")
    print("camera fps: frames the playback camera delivered per second (recorded at 30 fps; read on its own "
          "thread, it skips only frames whose time passed while it was still decoding the one before)")
    print(f"{'plugin size':>18} {'camera fps':>10} {'displayed fps':>13} {'latency median':>15} {'p95':>7} "
          f"{'view':>12} {'prepare':>8} {'paint':>6} {'overlay fps':>11} {'overlay age':>12} {'plugin':>7} "
          f"{'overlay renders':>15} {'event p95/max':>14}")
    for key, r in results.items():
        print(f"{_label(key):>18} {r['camera_fps']:10.1f} {r['displayed_fps']:13.1f} {r['latency_ms_median']:12.1f} ms "
              f"{r['latency_ms_p95']:4.0f} ms {r['view_ms_median']:3.0f}/{r['view_ms_p95']:3.0f} ms "
              f"{r['prepare_ms_median']:5.1f} ms {r['paint_ms_median']:3.1f} ms {r['overlay_fps']:11.1f} "
              f"{r['overlay_age_ms_median']:4.0f}/{r['overlay_age_ms_p95']:3.0f} ms {r['plugin_ms_median']:4.0f} ms "
              f"{r['overlay_renders']:15d} {r['event_ms_p95']:5.1f}/{r['event_ms_max']:.0f} ms")
    print("latency = camera stamp to the paint of that frame; view = the view got the frame -> paint (median/p95)")
    print("overlay fps / age: new plugin results painted per second and their age at the paint (camera stamp of "
          "the frame they were computed on -> paint); plugin = that stamp -> the plugin's show_frame.  A live "
          "camera is read on its own thread: each picture is painted with the overlays of the newest frame the "
          "plugin finished")
    for key, r in results.items():
        size = _label(key)
        per = r.get("cpu_percent_of_a_core", {})
        if per:
            print(f"{size} CPU in the live run, % of one core: " + ", ".join(f"{k} {v:.0f}" for k, v in per.items())
                  + f"; total {sum(per.values()):.0f} of 200")
            fr = r.get("cpu_ms_per_frame", {})
            print(f"{size} CPU ms per frame: " + ", ".join(f"{k} {v:.1f}" for k, v in fr.items())
                  + f"; GUI thread: paint {r['paint_ms_median']:.1f} ms wall per frame, "
                  f"{r['world_view_redraws']} world view redraws at {r['world_view_cpu_ms_median']:.1f} ms CPU")
    for key, r in results.items():
        size = _label(key)
        st = r.get("stages_cpu_ms", {})
        if not st:
            continue
        for design, label in (("old", "before (one VTK widget, all on the GUI thread)"),
                              ("new", "now (Qt picture + cached VTK overlay, preparer thread)")):
            parts = st.get(design, {})
            total = sum(parts.values())
            print(f"{size} CPU ms per frame, {label}: " + ", ".join(f"{k} {v:.1f}" for k, v in parts.items())
                  + f"; total {total:.1f}")
    print("targets: >= 30 displayed fps at 1280x720, latency median <= 50 ms, p95 <= 100 ms, events <= 50 ms")


def _label(key: str) -> str:
    """A results key as the table names it: 'markers 1280x720', 'dodecapen 1280x720'."""
    return key.replace("/", " ") if "/" in key else f"markers {key}"


if __name__ == "__main__":
    sys.exit(main())
