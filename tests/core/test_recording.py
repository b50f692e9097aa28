"""The Recorder: registry mirror following the frame tree, timelines across threads, input checks."""

import sys
import threading
from pathlib import Path

import numpy as np
import pytest

FIXTURES = Path(__file__).parent / "fixtures"
sys.path.insert(0, str(FIXTURES))

from surgapp_testplugin.rrd import component, read_rrd  # noqa: E402

from surgapp.session.clock import SimClock  # noqa: E402
from surgapp.frames import FrameRegistry  # noqa: E402
from surgapp.recording import Recorder  # noqa: E402


def T(x=0.0, y=0.0, z=0.0):
    M = np.eye(4)
    M[:3, 3] = (x, y, z)
    return M


def translations(rows):
    return [r["Transform3D:translation"][0] for r in rows if r.get("Transform3D:translation")]


def test_mirror_follows_the_tree_and_relogs_a_subtree_given_a_parent(tmp_path):
    clock = SimClock()
    frames = FrameRegistry(clock=clock)
    frames.set("camera", "marker", T(0, 0, 0.5), stamp=0.0)  # logged before the mirror starts
    path = tmp_path / "r.rrd"
    rec = Recorder(path)
    rec.mirror(frames)
    assert rec.frame_entity("marker") == "world/camera/marker"
    frames.set("world", "base", T(1, 0, 0), static=True)
    frames.set("base", "camera", T(0, 2, 0), stamp=0.0)  # camera's subtree moves under world/base
    assert rec.frame_entity("marker") == "world/base/camera/marker"
    rec.set_frame(7)
    frames.set("camera", "marker", T(0, 0, 0.6), stamp=0.25)
    rec.close()
    rows = read_rrd(path)
    assert translations(rows["/world/base"]) == [[1.0, 0.0, 0.0]]
    assert all(r["static"] for r in rows["/world/base"])
    assert translations(rows["/world/base/camera"]) == [[0.0, 2.0, 0.0]]
    moved = [r for r in rows["/world/base/camera/marker"] if r.get("Transform3D:translation")]
    # rerun stores float32: about 1e-7 m at a metre
    assert np.allclose([r["Transform3D:translation"][0] for r in moved], [[0, 0, 0.5], [0, 0, 0.6]], atol=1e-6)
    assert moved[-1]["frame"] == 7 and moved[-1]["time"] == pytest.approx(0.25)
    assert translations(rows["/world/camera/marker"]) == [[0.0, 0.0, 0.5]]  # the old path, cleared afterwards
    assert any("Clear:is_recursive" in k for r in rows["/world/camera/marker"] for k in r)


def test_mirror_of_a_registry_whose_root_is_world_does_not_repeat_it(tmp_path):
    frames = FrameRegistry()
    rec = Recorder(tmp_path / "r.rrd")
    rec.mirror(frames, root="world")
    frames.set("world", "tracker", T(0, 0, 1), static=True)
    frames.set("tracker", "tool pen/1", T(0.1, 0, 0))
    assert rec.frame_entity("tool pen/1") == "world/tracker/tool\\ pen\\/1"
    rec.close()
    rows = read_rrd(tmp_path / "r.rrd")
    assert np.allclose(translations(rows["/world/tracker/tool\\ pen\\/1"]), [[0.1, 0.0, 0.0]], atol=1e-7)


def test_mirror_does_not_disturb_the_plugin_time(tmp_path):
    frames = FrameRegistry(clock=SimClock())
    rec = Recorder(tmp_path / "r.rrd")
    rec.mirror(frames)
    rec.set_frame(3)
    rec.set_time(10.0)
    frames.set("world", "a", T(1), stamp=99.0)
    rec.rec.log("raw", __import__("rerun").Scalars(1.0))  # the raw stream keeps the plugin's time
    rec.log_scalar("helper", 2.0)
    rec.close()
    rows = read_rrd(tmp_path / "r.rrd")
    assert rows["/raw"][0]["time"] == pytest.approx(10.0) and rows["/helper"][0]["time"] == pytest.approx(10.0)
    assert [r["time"] for r in rows["/world/a"] if r.get("Transform3D:translation")] == [pytest.approx(99.0)]


def test_threads_log_on_the_run_timeline(tmp_path):
    rec = Recorder(tmp_path / "r.rrd")
    rec.set_frame(5)
    rec.set_time(1.5)
    errors = []

    def worker(k):
        try:
            for i in range(50):
                rec.log_scalar(f"t{k}", float(i))
        except Exception as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=worker, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    rec.close()
    assert not errors
    rows = read_rrd(tmp_path / "r.rrd")
    for k in range(4):
        assert sorted(v[0] for v in component(rows[f"/t{k}"], "Scalars:scalars")) == [float(i) for i in range(50)]
        assert {r["frame"] for r in rows[f"/t{k}"]} == {5}
        assert {r["time"] for r in rows[f"/t{k}"]} == {1.5}


def test_helpers_log_what_they_are_given(tmp_path):
    rec = Recorder(tmp_path / "r.rrd")
    rec.set_frame(0)
    rec.log_points3d("p3", np.array([[0, 0, 1], [1, 2, 3]]), colors=[255, 0, 0], radii=0.01)
    rec.log_lines3d("l3", [np.array([[0, 0, 0], [1, 1, 1]])])
    rec.log_lines2d("cam/l2", [np.array([[1, 2], [3, 4], [5, 6]])])
    rec.log_transform("obj", T(0, 0, 3))
    rec.log_text("ev", "pose rejected", level="warning")
    gray = np.full((10, 12), 128, np.uint8)
    rec.log_image("gray", gray, compress=False)
    rec.close()
    rows = read_rrd(tmp_path / "r.rrd")
    assert component(rows["/p3"], "Points3D:positions")[0] == [[0, 0, 1], [1, 2, 3]]
    assert component(rows["/l3"], "LineStrips3D:strips")[0] == [[[0, 0, 0], [1, 1, 1]]]
    assert component(rows["/cam/l2"], "LineStrips2D:strips")[0] == [[[1, 2], [3, 4], [5, 6]]]
    assert translations(rows["/obj"]) == [[0.0, 0.0, 3.0]]
    assert component(rows["/ev"], "TextLog:level")[0] == ["WARN"]
    buf = component(rows["/gray"], "Image:buffer")[0][0]
    assert len(buf) == 120 and set(buf) == {128}


def test_bad_inputs_raise_and_closed_or_discarded_recorders_are_quiet(tmp_path):
    rec = Recorder(tmp_path / "r.rrd")
    with pytest.raises(ValueError, match="BGR uint8"):
        rec.log_image("img", np.zeros((4, 4, 3), np.float32))
    with pytest.raises(ValueError, match=r"\(N, 2\)"):
        rec.log_points2d("p", np.zeros((3, 3)))
    with pytest.raises(ValueError, match="finite 4x4"):
        rec.log_transform("t", np.full((4, 4), np.nan))
    with pytest.raises(ValueError, match="level"):
        rec.log_text("t", "x", level="LOUD")
    with pytest.raises(ValueError, match="finite"):
        rec.set_time(float("inf"))
    rec.close()
    rec.close()  # idempotent
    rec.log_scalar("after", 1.0)  # ignored once closed
    assert "/after" not in read_rrd(tmp_path / "r.rrd")
    mem = Recorder(None)
    assert not mem.enabled
    mem.log_image("img", np.zeros((4, 4, 3), np.uint8), K=np.eye(3))
    mem.close()


def test_removed_edge_is_cleared_and_a_new_parent_takes_the_subtree(tmp_path):
    frames = FrameRegistry(clock=SimClock())
    rec = Recorder(tmp_path / "r.rrd")
    rec.mirror(frames)
    frames.set("world", "a", T(1), static=True)
    frames.set("world", "b", T(0, 1), static=True)
    frames.set("a", "tool", T(0, 0, 1), stamp=0.0)
    frames.set("tool", "tip", T(0, 0, 0.1), static=True)
    rec.set_frame(1)
    frames.remove("a", "tool")
    assert rec.frame_entity("tip") == "world/tool/tip"
    frames.set("b", "tool", T(0, 0, 2), stamp=1.0)
    assert rec.frame_entity("tip") == "world/b/tool/tip"
    rec.close()
    rows = read_rrd(tmp_path / "r.rrd")
    cleared = [r for r in rows["/world/a/tool"] if r.get("Clear:is_recursive")]
    assert len(cleared) == 1 and cleared[0]["frame"] == 1
    assert np.allclose(translations(rows["/world/b/tool"]), [[0, 0, 2]])
    assert np.allclose(translations(rows["/world/b/tool/tip"]), [[0, 0, 0.1]], atol=1e-7)


def test_an_existing_recording_is_never_replaced_silently(tmp_path):
    from surgapp.results.fileio import FileExistsRefused
    path = tmp_path / "r.rrd"
    Recorder(path).close()
    with pytest.raises(FileExistsRefused, match="never replaced silently"):
        Recorder(path)
    Recorder(path, overwrite=True).close()


def test_a_static_edge_moved_by_a_new_parent_is_cleared_statically_at_its_old_path(tmp_path):
    frames = FrameRegistry(clock=SimClock())
    rec = Recorder(tmp_path / "r.rrd")
    rec.mirror(frames)
    frames.set("cam", "marker", T(0, 0, 0.5), static=True)
    frames.set("base", "cam", T(0, 0, 1), static=True)  # cam's tree now hangs under base
    rec.close()
    rows = read_rrd(tmp_path / "r.rrd")
    assert np.allclose(translations(rows["/world/base/cam/marker"]), [[0, 0, 0.5]])
    # a timed Clear cannot hide static data in rerun: the old path gets a static one
    assert any(r["static"] and r.get("Clear:is_recursive") == [False] for r in rows["/world/cam/marker"])


def test_visuals_are_recorded_under_their_frame_changed_items_only(tmp_path):
    from surgapp.plugin.visuals import Mesh, Points, Polyline, Text, VisualSink, as_points
    frames = FrameRegistry(clock=SimClock())
    sink = VisualSink()
    rec = Recorder(tmp_path / "r.rrd")
    rec.mirror(frames)
    rec.mirror_visuals(sink)
    frames.set("world", "pen", T(0, 0, 1), static=True)
    rec.set_frame(0)
    tip = Points("tip", "pen", as_points([[0, 0, 0.1]]), color=(1.0, 0.0, 0.0), radius=0.003)
    path = Polyline("path", "world", as_points([[0, 0, 0], [0, 0, 1]]))
    offset = T(0, 0, 0.05)
    shaft = Mesh("shaft", "pen", primitive="cylinder", size=(0.004, 0.12),
                 T_frame_mesh=tuple(map(tuple, offset)))
    sink.put(tip, path, shaft, Text("hud", "hello"))
    rec.set_frame(1)
    sink.put(tip)  # unchanged: not logged again
    sink.put(Points("tip", "pen", as_points([[0, 0, 0.2]])))
    rec.set_frame(2)
    sink.remove("path")
    rec.close()
    rows = read_rrd(tmp_path / "r.rrd")
    tips = [r for r in rows["/world/pen/visuals/tip"] if r.get("Points3D:positions")]
    assert [r["frame"] for r in tips] == [0, 1]
    assert np.allclose([r["Points3D:positions"][0] for r in tips], [[0, 0, 0.1], [0, 0, 0.2]], atol=1e-7)
    assert component(rows["/world/visuals/path"], "LineStrips3D:strips")[0] == [[[0, 0, 0], [0, 0, 1]]]
    assert [r["frame"] for r in rows["/world/visuals/path"] if r.get("Clear:is_recursive")] == [2]
    shaft_rows = rows["/world/pen/visuals/shaft"]
    assert np.allclose(translations(shaft_rows), [[0, 0, 0.05]])
    assert component(shaft_rows, "Cylinders3D:lengths")[0] == pytest.approx([0.12])
    assert component(shaft_rows, "Cylinders3D:radii")[0] == pytest.approx([0.004])
    assert not any("hud" in entity for entity in rows)


def test_the_file_is_streamed_without_a_footer_and_rerun_says_nothing_about_it(tmp_path):
    """rerun's footer keeps a manifest of every chunk in memory until the file closes (~60 MiB per 1,000
    frames of markers-sim; bench/soak.py measures it): recordings go without it, quietly, and read whole."""
    import subprocess

    import rerun_bindings
    path = tmp_path / "r.rrd"
    code = ("import sys; from surgapp.recording import Recorder\n"
            "rec = Recorder(sys.argv[1])\n"
            "for i in range(50):\n"
            "    rec.set_frame(i); rec.log_scalar('probe/value', float(i))\n"
            "rec.close()\n")
    env = {k: v for k, v in __import__("os").environ.items() if k != "RUST_LOG"}
    p = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True, env=env, timeout=120)
    assert p.returncode == 0 and p.stderr == "", p.stderr
    assert not rerun_bindings.check_for_rrd_footer(str(path))
    assert [v[0] for v in component(read_rrd(path)["/probe/value"], "Scalars:scalars")] == [float(i) for i in range(50)]
