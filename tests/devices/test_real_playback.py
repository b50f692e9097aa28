"""Playback and recording: record -> playback round trips for cameras and trackers, image folders with
stamp files, and clear errors for unfinished, corrupt or inconsistent recordings."""

from __future__ import annotations

import json
import time

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from surgapp.session.clock import SimClock
from surgapp.devices.base import ToolSample, Tracker, TrackerSample
from surgapp.devices.factory import DeviceEnv, open_device
from surgapp.devices.record import with_recording
from surgapp.errors import ConfigError, DeviceError, EndOfStream
from surgapp.frames import FrameRegistry

W, H = 96, 64


def _env(frames=None):
    return DeviceEnv(frames=frames, clock=time.monotonic)


def _images(n, seed=0):
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (H, W, 3), dtype=np.uint8) for _ in range(n)]


def _camera(params, env=None):
    return open_device("cam", "camera", {"backend": "playback", **params}, env or _env())


def _drain_camera(cam):
    out = []
    with pytest.raises(EndOfStream, match="end of stream"):
        while True:
            out.append(cam.grab())
    return out


@pytest.fixture
def image_folder(tmp_path):
    folder = tmp_path / "imgs"
    folder.mkdir()
    images = _images(6)
    for i, img in enumerate(images):
        cv2.imwrite(str(folder / f"f{i:03d}.png"), img)
    return folder, images


def test_image_folder_with_json_stamps(tmp_path, image_folder):
    folder, images = image_folder
    stamps = [0.0, 0.04, 0.07, 0.1, 0.5, 0.51]
    (tmp_path / "stamps.json").write_text(json.dumps({"stamps": stamps}))
    with _camera({"path": str(folder), "stamps": str(tmp_path / "stamps.json"),
                  "approximate_intrinsics": True, "frame": "endo"}) as cam:
        frames = _drain_camera(cam)
    assert [f.stamp for f in frames] == stamps
    assert all(np.array_equal(f.image, img) for f, img in zip(frames, images))
    assert {f.frame for f in frames} == {"endo"}


def test_camera_record_then_playback_round_trip(tmp_path, image_folder):
    """Anything recorded with ``record = DIR`` plays back bit-identically with its stamps and intrinsics."""
    folder, images = image_folder
    from surgapp.vision.calibration import CameraCalibration, save_calibration
    K = np.array([[90.0, 0, 47.3], [0, 91.0, 31.9], [0, 0, 1]])
    calib = save_calibration(tmp_path / "c.json", CameraCalibration(K, [0.01, -0.02, 0, 0, 0.003], (W, H)))
    rec_dir = tmp_path / "rec"
    with _camera({"path": str(folder), "fps": 25.0, "calibration": str(calib), "record": str(rec_dir),
                  "frame": "scope"}) as cam:
        live = [cam.grab() for _ in range(4)]  # stop early: the recording holds what was grabbed
    assert (rec_dir / "stamps.csv").is_file() and not (rec_dir / "stamps.csv.partial").exists()
    with _camera({"path": str(rec_dir)}) as cam:
        back = _drain_camera(cam)
        np.testing.assert_array_equal(cam.K, K)
        np.testing.assert_array_equal(cam.dist, [0.01, -0.02, 0, 0, 0.003])
    assert len(back) == 4
    for a, b in zip(live, back):
        np.testing.assert_array_equal(a.image, b.image)
        assert a.stamp == b.stamp and a.index == b.index and b.frame == "scope"
    assert [f.stamp for f in back] == pytest.approx([0.0, 0.04, 0.08, 0.12])


def test_uncompressed_recording_plays_back_bit_identically(tmp_path, image_folder):
    """``record_format = "bmp"`` (a 30 fps camera's recording: PNG is too slow to encode) round-trips exactly."""
    folder, images = image_folder
    rec_dir = tmp_path / "rec"
    with _camera({"path": str(folder), "approximate_intrinsics": True, "record": str(rec_dir),
                  "record_format": "bmp"}) as cam:
        live = [cam.grab() for _ in range(3)]
    assert sorted(p.suffix for p in (rec_dir / "images").iterdir()) == [".bmp"] * 3
    with _camera({"path": str(rec_dir)}) as cam:
        back = _drain_camera(cam)
    assert len(back) == 3 and all(np.array_equal(a.image, b.image) for a, b in zip(live, back))
    with pytest.raises(ConfigError, match=r"devices\.cam\.record_format: expected \"png\".*got 'jpg'"):
        _camera({"path": str(folder), "approximate_intrinsics": True, "record": str(tmp_path / "r2"),
                 "record_format": "jpg"})


def test_record_refuses_a_non_empty_folder(tmp_path, image_folder):
    folder, _ = image_folder
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "x.txt").write_text("keep me")
    with pytest.raises(ConfigError, match="never overwritten"):
        _camera({"path": str(folder), "approximate_intrinsics": True, "record": str(tmp_path / "busy")}).open()
    assert (tmp_path / "busy" / "x.txt").read_text() == "keep me"


def test_unfinished_recording_is_not_mistaken_for_a_complete_one(tmp_path, image_folder):
    folder, _ = image_folder
    cam = _camera({"path": str(folder), "approximate_intrinsics": True, "record": str(tmp_path / "crash")}).open()
    cam.grab()
    cam.grab()  # ... and the process dies without close()
    with pytest.raises(DeviceError, match="unfinished recording.*Rename stamps.csv.partial"):
        _camera({"path": str(tmp_path / "crash")}).open()
    (tmp_path / "crash" / "stamps.csv.partial").rename(tmp_path / "crash" / "stamps.csv")
    with _camera({"path": str(tmp_path / "crash")}) as cam2:
        assert len(_drain_camera(cam2)) == 2


def test_corrupt_image_and_bad_stamp_files(tmp_path, image_folder):
    folder, _ = image_folder
    (folder / "f003.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    with _camera({"path": str(folder), "approximate_intrinsics": True}) as cam:
        for _ in range(3):
            cam.grab()
        with pytest.raises(DeviceError, match="f003.png is missing or corrupt"):
            cam.grab()
    (tmp_path / "short.json").write_text("[0.0, 0.1]")
    with pytest.raises(DeviceError, match="6 images but 2 stamps"):
        _camera({"path": str(folder), "stamps": str(tmp_path / "short.json"), "approximate_intrinsics": True}).open()
    (tmp_path / "back.csv").write_text("stamp\n0.0\n0.2\n0.1\n0.3\n0.4\n0.5\n")
    with pytest.raises(DeviceError, match="must not decrease"):
        _camera({"path": str(folder), "stamps": str(tmp_path / "back.csv"), "approximate_intrinsics": True}).open()
    (tmp_path / "nan.csv").write_text("stamp\n0.0\nabc\n")
    with pytest.raises(DeviceError, match="'abc' is not a number"):
        _camera({"path": str(folder), "stamps": str(tmp_path / "nan.csv"), "approximate_intrinsics": True}).open()


@pytest.mark.parametrize("fps", [0, -5.0])
def test_a_frame_rate_that_is_not_positive_is_refused(image_folder, fps):
    folder, _ = image_folder
    with pytest.raises(ConfigError, match="fps: .* must be positive"):
        _camera({"path": str(folder), "fps": fps, "approximate_intrinsics": True})


def test_video_shorter_than_its_stamps_is_reported_as_truncated(tmp_path):
    path = tmp_path / "v.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), 30, (W, H))
    for img in _images(5):
        writer.write(img)
    writer.release()
    (tmp_path / "stamps.csv").write_text("stamp\n" + "".join(f"{i / 30}\n" for i in range(8)))
    with _camera({"path": str(path), "stamps": str(tmp_path / "stamps.csv"), "approximate_intrinsics": True}) as cam:
        for _ in range(5):
            cam.grab()
        with pytest.raises(DeviceError, match="ended after 5 frames but the stamps list 8"):
            cam.grab()
    with _camera({"path": str(path), "approximate_intrinsics": True}) as cam:  # no stamps: plain end of stream
        assert len(_drain_camera(cam)) == 5


# ------------------------------------------------------------------------------------------------ tracker


def _pose(rng):
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    T[:3, 3] = rng.uniform(-0.3, 0.3, 3)
    return T


@pytest.fixture
def tracker_json(tmp_path):
    """A tracker export in millimetres, with a tool that drops out."""
    rng = np.random.default_rng(3)
    truth = []
    samples = []
    for i in range(7):
        Tp, Tr = _pose(rng), _pose(rng)
        visible = i not in (2, 5)
        truth.append((0.05 * i, Tp if visible else None, Tr))
        def mm(T):
            M = T.copy()
            M[:3, 3] *= 1000
            return M.tolist()
        samples.append({"stamp": 0.05 * i, "tools": {
            "pointer": {"T": mm(Tp), "quality": 0.0002} if visible else None,
            "reference": {"T": mm(Tr), "quality": 0.0001}}})
    path = tmp_path / "export.json"
    path.write_text(json.dumps({"frame": "polaris", "units": "mm", "samples": samples}))
    return path, truth


def _drain_tracker(tr):
    out = []
    with pytest.raises(EndOfStream):
        while True:
            out.append(tr.read())
    return out


def test_tracker_json_playback_publishes_and_converts_mm(tracker_json):
    path, truth = tracker_json
    frames = FrameRegistry(clock=SimClock(0.0))
    tr = open_device("tr", "tracker", {"backend": "playback", "path": str(path)}, _env(frames))
    with tr:
        assert tr.frame == "polaris" and list(tr.tools) == ["pointer", "reference"]
        samples = _drain_tracker(tr)
    assert len(samples) == 7
    for s, (stamp, Tp, Tr) in zip(samples, truth):
        assert s.stamp == pytest.approx(stamp)
        np.testing.assert_allclose(s.tools["reference"].T_tracker_tool, Tr, atol=1e-12)
        assert s.tools["pointer"].visible == (Tp is not None)
    last_visible = truth[6][1]
    np.testing.assert_allclose(frames.lookup("polaris", "pointer", stamp=0.3), last_visible, atol=1e-12)


def test_tracker_record_then_playback_round_trip(tmp_path, tracker_json):
    path, _ = tracker_json
    rec = tmp_path / "trk"
    with open_device("tr", "tracker", {"backend": "playback", "path": str(path), "record": str(rec)}, _env()) as tr:
        original = _drain_tracker(tr)
    with open_device("tr", "tracker", {"backend": "playback", "path": str(rec)}, _env()) as tr:
        assert tr.frame == "polaris"
        back = _drain_tracker(tr)
    assert len(back) == len(original)
    for a, b in zip(original, back):
        assert a.stamp == b.stamp and set(a.tools) == set(b.tools)
        for name in a.tools:
            assert a.tools[name].visible == b.tools[name].visible
            assert a.tools[name].quality == b.tools[name].quality
            if a.tools[name].visible:
                np.testing.assert_array_equal(a.tools[name].T_tracker_tool, b.tools[name].T_tracker_tool)


class _ListTracker(Tracker):
    backend = "test"

    def __init__(self, samples):
        super().__init__("tr")
        self.frame, self.tools, self._s = "trk", ["a"], list(samples)

    def read(self, timeout=1.0):
        if not self._s:
            raise EndOfStream("done")
        return self._s.pop(0)


def test_any_tracker_can_be_recorded_with_with_recording(tmp_path):
    T = np.eye(4)
    T[:3, 3] = [0.1, 0.2, 0.3]
    samples = [TrackerSample(0.0, {"a": ToolSample(T, 1e-4)}), TrackerSample(0.1, {"a": ToolSample(None)})]
    with with_recording(_ListTracker(samples), str(tmp_path / "r")) as tr:
        _drain_tracker(tr)
    with open_device("tr", "tracker", {"backend": "playback", "path": str(tmp_path / "r")}, _env()) as tr:
        back = _drain_tracker(tr)
    np.testing.assert_array_equal(back[0].tools["a"].T_tracker_tool, T)
    assert not back[1].tools["a"].visible


@pytest.mark.parametrize("content, message", [
    ("stamp,tool,visible\n0,a,1\n", "missing column"),
    ("stamp,tool,visible,quality,r00,r01,r02,tx,r10,r11,r12,ty,r20,r21,r22,tz\n0,a,1,0,1,0,0,0,0,1,0,0\n",
     "wrong number of fields"),
    ("stamp,tool,visible,quality,r00,r01,r02,tx,r10,r11,r12,ty,r20,r21,r22,tz\n0,a,1,0,2,0,0,0,0,1,0,0,0,0,1,0\n",
     "not a rotation matrix"),
    ("stamp,tool,visible,quality,r00,r01,r02,tx,r10,r11,r12,ty,r20,r21,r22,tz\n"
     "1,a,1,0,1,0,0,0,0,1,0,0,0,0,1,0\n0,a,1,0,1,0,0,0,0,1,0,0,0,0,1,0\n", "ordered by stamp"),
])
def test_corrupt_tracker_files(tmp_path, content, message):
    path = tmp_path / "poses.csv"
    path.write_text(content)
    with pytest.raises(DeviceError, match=message):
        open_device("tr", "tracker", {"backend": "playback", "path": str(path)}, _env()).open()


def test_bad_tracker_json_and_units(tmp_path):
    (tmp_path / "t.json").write_text('{"samples": [{"stamp": 0, "tools": {"a": {"T": [[1, 0], [0, 1]]}}}]}')
    with pytest.raises(DeviceError, match="finite 4x4"):
        open_device("tr", "tracker", {"backend": "playback", "path": str(tmp_path / "t.json")}, _env()).open()
    with pytest.raises(ConfigError, match="'m', 'mm'"):
        open_device("tr", "tracker", {"backend": "playback", "path": "x.csv", "units": "cm"}, _env())


def test_restamp_uses_the_session_clock(image_folder):
    folder, _ = image_folder
    clock = SimClock(100.0)
    env = DeviceEnv(frames=None, clock=clock)
    with _camera({"path": str(folder), "approximate_intrinsics": True, "restamp": True}, env) as cam:
        a = cam.grab()
        clock.advance(0.5)
        b = cam.grab()
    assert (a.stamp, b.stamp) == (100.0, 100.5)


def test_failed_recording_releases_the_device(tmp_path):
    class Probe(_ListTracker):
        closed = False

        def close(self):
            Probe.closed = True

    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "x").write_text("x")
    with pytest.raises(ConfigError, match="not empty"):
        with_recording(Probe([]), str(tmp_path / "busy")).open()
    assert Probe.closed


def test_record_works_for_the_simulated_camera_too(tmp_path):
    """``record`` is handled by open_device, so every backend has it (here the sim camera)."""
    from surgapp.sim.world import SimWorld
    clock = SimClock()
    frames = FrameRegistry(clock=clock)
    world = SimWorld.from_config({"bodies": [{"name": "tag", "kind": "target", "image": "aruco:DICT_4X4_50:1",
                                              "marker_size": 0.05, "xyz": [0, 0, 0.3], "rpy": [180, 0, 0]}]},
                                 frames=frames, clock=clock)
    env = DeviceEnv(frames=frames, clock=clock, world_factory=lambda: world)
    try:
        params = {"backend": "sim", "width": 160, "height": 120, "calibration": "truth", "record": str(tmp_path / "r")}
        with open_device("camera", "camera", params, env) as cam:
            live = [cam.grab() for _ in range(3)]
    finally:
        world.close()
    with _camera({"path": str(tmp_path / "r")}) as cam:
        back = _drain_camera(cam)
        np.testing.assert_array_equal(cam.K, live[0].K)
    assert [f.stamp for f in back] == [f.stamp for f in live]
    assert all(np.array_equal(a.image, b.image) for a, b in zip(live, back))
    with pytest.raises(ConfigError, match="expected a folder path"):
        open_device("camera", "camera", {"backend": "playback", "path": "x", "record": 3}, env)


@pytest.mark.parametrize("kind", ["camera", "tracker"])
def test_missing_playback_path_is_bad_input_before_the_run(tmp_path, kind):
    missing = tmp_path / "nowhere"
    with pytest.raises(ConfigError, match=rf"devices\.dev\.path: .*nowhere does not exist; expected"):
        open_device("dev", kind, {"backend": "playback", "path": str(missing)}, _env())
