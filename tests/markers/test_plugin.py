"""The markers plugin end to end: markers-sim through the session runner, the recording read back,
the print-scale check, playback re-processing, end of stream, cancellation and parameter errors."""

from __future__ import annotations

import tomllib
from pathlib import Path

import cv2
import numpy as np
import pytest
import rerun as rr
import tomli_w

from surgapp.errors import ConfigError
from surgapp.geometry import rotation_error_deg, translation_error
from surgapp.session.config import load_session
from surgapp.session.runner import run_session
from surgapp_markers.plugin import MarkersPlugin

SESSIONS = Path(__file__).resolve().parents[2] / "sessions"
MARKERS = ("marker_23", "marker_27", "marker_31")


def _image_rows(path: Path, entity: str) -> list[bytes]:
    """The encoded images logged at ``entity``, in frame order (rerun-sdk 0.41 RrdReader)."""
    rows = []
    for chunk in rr.chunk.RrdReader(str(path)).stream().to_chunks():
        if chunk.entity_path != entity:
            continue
        batch = chunk.to_record_batch()
        if "EncodedImage:blob" not in batch.schema.names:
            continue
        frames = batch.column("frame").to_pylist()
        blobs = batch.column("EncodedImage:blob").to_pylist()
        rows += [(f, b) for f, b in zip(frames, blobs) if b is not None]
    return [bytes(np.asarray(b[0] if isinstance(b[0], list) else b, dtype=np.uint8)) for _, b in sorted(rows)]


def _session_variant(tmp_path: Path, edit) -> Path:
    doc = tomllib.loads((SESSIONS / "markers-sim.toml").read_text())
    edit(doc)
    path = tmp_path / "variant.toml"
    path.write_text(tomli_w.dumps(doc))
    return path


@pytest.fixture(scope="module")
def sim_run(tmp_path_factory):
    """markers-sim, 20 frames, through the runner; keeps the RunContext to inspect the registry after."""
    out = tmp_path_factory.mktemp("markers") / "run"
    seen = {}
    cfg = load_session(SESSIONS / "markers-sim.toml", ["params.max_frames=20"])
    outcome = run_session(cfg, out=out, on_context=lambda ctx: seen.setdefault("ctx", ctx))
    return outcome, seen["ctx"]


def test_markers_sim_detects_everything_and_matches_truth(sim_run):
    outcome, _ = sim_run
    assert outcome.status == "completed", outcome.error
    r = outcome.results
    assert r["frames"] == 20 and r["frames_with_detections"] == 20
    assert set(r["markers"]) == set(MARKERS) and set(r["boards"]) == {"board_calib"}
    assert r["truth_frames"] == {"marker_23": "tag23", "marker_27": "tag27", "marker_31": "tag31",
                                 "board_calib": "calib_board"}
    for key, stats in {**r["markers"], **r["boards"]}.items():
        assert stats["detections"] == 20, key
        assert stats["mean_reprojection_px"] < 0.3, key
        # Simulated calibration error and sensor noise: a few mm / about a degree at most.
        assert stats["pose_error"]["frames"] == 20
        assert stats["pose_error"]["translation_mm"]["max"] < 3.0, key
        assert stats["pose_error"]["rotation_deg"]["max"] < 1.5, key
    assert r["boards"]["board_calib"]["pose_error"]["rotation_deg"]["max"] < 0.5  # 12 corners beat 4
    assert outcome.metrics["detections"] == 80
    assert outcome.metrics["median_translation_error_mm"] < 2.0


def test_markers_sim_print_scale_of_coplanar_marker(sim_run):
    r = sim_run[0].results
    assert r["markers"]["marker_31"]["apparent_marker_size_mm"] == pytest.approx(40.0, rel=0.005)
    # The board's own markers, measured on its plane, match the board definition (OpenCV's unrefined
    # ChArUco marker corners read them ~1 % small: the check would blame a correct print).
    assert r["boards"]["board_calib"]["apparent_marker_size_mm"] == pytest.approx(17.5, rel=0.005)
    assert "apparent_marker_size_mm" not in r["markers"]["marker_23"]  # not declared coplanar: not measured


def test_markers_sim_publishes_poses_in_the_registry(sim_run):
    _, ctx = sim_run
    frames = ctx.frames
    for ours, truth in (("marker_23", "tag23"), ("marker_27", "tag27")):
        edge = [e for e in frames.edges() if e.child == ours]
        assert edge and edge[0].parent == "camera" and edge[0].source == "markers"
        stamp = edge[0].stamp
        T = frames.lookup("camera", ours, stamp=stamp)
        T_true = frames.lookup("camera", truth, stamp=stamp)
        assert 1000 * translation_error(T, T_true) < 3.0
        assert rotation_error_deg(T, T_true) < 1.5
    T_board = frames.lookup("camera", "board_calib")
    assert T_board[2, 3] > 0.2  # in front of the camera


def test_markers_sim_recording_holds_annotated_images(sim_run):
    outcome, _ = sim_run
    rrd = outcome.run_dir / "recording.rrd"
    images = _image_rows(rrd, "/markers/camera")
    assert len(images) == 20
    image = cv2.imdecode(np.frombuffer(images[0], np.uint8), cv2.IMREAD_COLOR)
    assert image.shape == (480, 640, 3)
    # drawFrameAxes draws pure red, green and blue axes; the rendered scene is grey/black/white.
    b, g, r = (image[..., i].astype(int) for i in range(3))
    assert ((r > 180) & (g < 80) & (b < 80)).sum() > 50
    assert ((b > 180) & (g < 80) & (r < 80)).sum() > 50
    assert (outcome.run_dir / "results.json").is_file()


def test_mis_printed_marker_reads_its_real_scale(tmp_path):
    """tag31 printed at 90 %: its size measured on the board is 36 mm, and its own pose is ~10 % too far."""
    def shrink(doc):
        next(b for b in doc["sim"]["bodies"] if b["name"] == "tag31")["marker_size"] = 0.036
        doc["params"]["max_frames"] = 6
    cfg = load_session(_session_variant(tmp_path, shrink))
    outcome = run_session(cfg, out=tmp_path / "run")
    assert outcome.status == "completed", outcome.error
    m31 = outcome.results["markers"]["marker_31"]
    assert m31["apparent_marker_size_mm"] == pytest.approx(36.0, rel=0.015)
    assert m31["apparent_over_configured"] == pytest.approx(0.9, abs=0.015)
    assert m31["pose_error"]["translation_mm"]["median"] > 20.0  # what the check protects a user from


def _record_sim_frames(tmp_path: Path, n: int) -> Path:
    """n frames of the markers-sim camera saved in the playback format (surgapp.devices.record)."""
    from surgapp.session.clock import SimClock
    from surgapp.devices.factory import DeviceEnv, open_device
    from surgapp.devices.record import with_recording
    from surgapp.frames import FrameRegistry
    from surgapp.sim.world import SimWorld
    cfg = load_session(SESSIONS / "markers-sim.toml")
    clock = SimClock()
    frames = FrameRegistry(clock=clock)
    world = SimWorld.from_config(cfg.sim, seed=cfg.seed, frames=frames, clock=clock)
    env = DeviceEnv(frames=frames, clock=clock, world_factory=lambda: world)
    folder = tmp_path / "recorded"
    try:
        with with_recording(open_device("camera", "camera", cfg.devices["camera"], env), str(folder)) as cam:
            for _ in range(n):
                cam.grab()
    finally:
        world.close()
    return folder


def test_playback_reprocessing_is_deterministic_and_ends_cleanly(tmp_path):
    folder = _record_sim_frames(tmp_path, 5)

    def to_playback(doc):
        doc.pop("sim")
        doc["devices"]["camera"] = {"backend": "playback", "path": str(folder)}
        doc["params"]["max_frames"] = 0  # until the stream ends
    path = _session_variant(tmp_path, to_playback)
    runs = [run_session(load_session(path), out=tmp_path / f"run{i}") for i in range(2)]
    for outcome in runs:
        assert outcome.status == "completed", outcome.error
        assert outcome.results["frames"] == 5  # EndOfStream ended the run, not an error
        assert set(outcome.results["markers"]) == set(MARKERS)
        assert "pose_error" not in outcome.results["markers"]["marker_23"]  # no simulation truth in playback
    assert runs[0].results == runs[1].results


def test_cancel_stops_the_run(tmp_path):
    calls = {"n": 0}

    def cancel():
        calls["n"] += 1
        return calls["n"] > 4

    cfg = load_session(SESSIONS / "markers-sim.toml", ["params.max_frames=50"])
    outcome = run_session(cfg, out=tmp_path / "run", cancel_check=cancel)
    assert outcome.status == "cancelled"


def test_visuals_for_the_ar_view(tmp_path):
    from surgapp.plugin.visuals import VisualSink
    sink = VisualSink()
    cfg = load_session(SESSIONS / "markers-sim.toml", ["params.max_frames=2"])
    assert run_session(cfg, out=tmp_path / "run", visuals=sink).status == "completed"
    scene = sink.snapshot()
    assert scene.camera_frame == "camera" and scene.background is not None
    axes = scene.items["markers/marker_23"]
    assert axes.frame == "marker_23" and axes.primitive == "axes"
    assert scene.items["markers/board_calib"].frame == "board_calib"
    assert len(scene.items["markers/outlines"].lines) >= 13  # 3 markers + 10 board markers


@pytest.mark.parametrize("params, message", [
    ({"boards": [{"name": "b", "kind": "charuco", "cols": 5, "rows": 4, "square_length_m": 0.02,
                  "marker_length_m": 0.03}]}, "must be smaller than square_length_m"),
    ({"boards": [{"name": "b", "kind": "charuco", "cols": 5, "rows": 4, "square_length_m": 0.02,
                  "marker_lenght_m": 0.01}]}, "did you mean 'marker_length_m'"),
    ({"boards": [{"name": "a", "kind": "grid", "cols": 2, "rows": 2, "marker_length_m": 0.02, "separation_m": 0.0},
                 {"name": "b", "kind": "grid", "cols": 2, "rows": 2, "marker_length_m": 0.02, "separation_m": 0.0,
                  "first_id": 3}]}, "share marker ids"),
    ({"boards": [{"name": "a", "kind": "aruco"}]}, "is not one of grid, charuco"),
    ({"boards": [{"name": "a", "kind": "grid", "cols": 10, "rows": 10, "marker_length_m": 0.02,
                  "separation_m": 0.01}]}, "dictionary has only 50"),
    ({"boards": [{"name": "a", "kind": "grid", "cols": 2, "rows": 2, "marker_length_m": 0.02,
                  "separation_m": float("nan")}]}, "separation_m: expected a length"),
    ({"boards": [{"name": "a", "kind": "charuco", "cols": 3, "rows": 3, "square_length_m": 0.02,
                  "marker_length_m": 0.01, "legacy": "no"}]}, "legacy: expected true or false"),
    ({"dictionary": "DICT_4X4_5O"}, "is not one of"),
    ({"marker_length_m": 50}, "above the maximum"),
    ({"ids": ["a"]}, "params.ids"),
    ({"marker_size": 0.05}, "unknown parameter"),
])
def test_bad_params_name_the_problem(params, message):
    with pytest.raises(ConfigError, match=message):
        MarkersPlugin().validate(params)


def test_grid_board_with_explicit_truth_frame(tmp_path):
    """A printed grid board (an image file on a simulated target) and ``truth`` naming its frame."""
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    board = cv2.aruco.GridBoard((3, 2), 0.03, 0.01, d, np.arange(10, 16))
    px_per_m, margin = 4000, 40
    image = board.generateImage((440 + 2 * margin, 280 + 2 * margin), marginSize=margin)
    cv2.imwrite(str(tmp_path / "grid.png"), image)
    doc = {
        "name": "grid", "plugin": "markers", "seed": 3,
        "devices": {"camera": {"backend": "sim", "width": 640, "height": 480, "fx": 600.0, "fy": 600.0,
                               "xyz": [0.0, -0.08, 0.3], "look_at": [0.0, 0.0, 0.0], "calibration": "truth"}},
        "sim": {"bodies": [{"name": "gridboard", "kind": "target", "image": str(tmp_path / "grid.png"),
                            "size": image.shape[1] / px_per_m, "xyz": [0.0, 0.0, 0.02],
                            "motion": {"kind": "rotate", "axis": [1, 0, 0], "amplitude": 20, "frequency": 0.5}}]},
        "params": {"max_frames": 5, "truth": {"board_grid": "gridboard"},
                   "boards": [{"name": "grid", "kind": "grid", "cols": 3, "rows": 2, "marker_length_m": 0.03,
                               "separation_m": 0.01, "first_id": 10}]},
    }
    (tmp_path / "grid.toml").write_text(tomli_w.dumps(doc))
    outcome = run_session(load_session(tmp_path / "grid.toml"), out=tmp_path / "run")
    assert outcome.status == "completed", outcome.error
    r = outcome.results
    assert r["markers"] == {}  # every id seen belongs to the board
    grid = r["boards"]["board_grid"]
    assert grid["detections"] == 5 and grid["pose_error"]["frames"] == 5
    assert grid["pose_error"]["translation_mm"]["max"] < 1.0
    assert grid["pose_error"]["rotation_deg"]["max"] < 0.3
    assert grid["apparent_marker_size_mm"] == pytest.approx(30.0, rel=0.005)


def test_the_plugin_module_is_light_and_its_names_match_opencv():
    """`surgapp plugins` imports plugin.py only: it must not load OpenCV or numpy, and the dictionary and
    refinement names it declares without them must be OpenCV's and the detector's."""
    import subprocess
    import sys

    from surgapp.vision import detection
    from surgapp_markers.plugin import DICTIONARIES, REFINEMENTS
    assert set(DICTIONARIES) == {n for n in dir(cv2.aruco) if n.startswith("DICT_")}
    assert REFINEMENTS == detection.REFINEMENTS
    code = ("import sys, surgapp_markers.plugin; "
            "print(sorted(m for m in ('cv2', 'numpy', 'scipy', 'rerun') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
