"""The OpenCV camera backend: video files frame by frame, the newest-frame grab thread, clear errors for a
device that cannot open, a file that ends or is corrupt, and a live device that stops delivering."""

from __future__ import annotations

import threading
import time

import cv2
import numpy as np
import pytest

from surgapp.vision.calibration import CameraCalibration, save_calibration
from surgapp.devices.factory import DeviceEnv, open_device
from surgapp.errors import ConfigError, DeviceError, EndOfStream

W, H, N = 160, 120, 12


def _env():
    return DeviceEnv(frames=None, clock=time.monotonic)


def _frame(i: int) -> np.ndarray:
    img = np.zeros((H, W, 3), np.uint8)
    cv2.putText(img, str(i), (40, 90), cv2.FONT_HERSHEY_SIMPLEX, 2.5, (255, 255, 255), 5)
    img[:, :, 1] = 20 * i
    return img


@pytest.fixture
def video(tmp_path):
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), 30, (W, H))
    assert writer.isOpened()
    for i in range(N):
        writer.write(_frame(i))
    writer.release()
    return path


@pytest.fixture
def calibration(tmp_path):
    K = np.array([[150.0, 0, 79.5], [0, 150.0, 59.5], [0, 0, 1]])
    return save_calibration(tmp_path / "cam.yaml", CameraCalibration(K, np.zeros(5), (W, H)))


def _open(params):
    return open_device("cam", "camera", {"backend": "opencv", **params}, _env())


def _drain(cam, timeout=2.0):
    frames = []
    with pytest.raises(EndOfStream, match="end of stream"):
        while True:
            frames.append(cam.grab(timeout))
    return frames


def test_video_file_delivers_every_frame_then_end_of_stream(video, calibration):
    with _open({"source": str(video), "calibration": str(calibration)}) as cam:
        frames = _drain(cam)
        assert cam.size == (W, H)
        np.testing.assert_array_equal(cam.K, np.array([[150.0, 0, 79.5], [0, 150.0, 59.5], [0, 0, 1]]))
    assert [f.index for f in frames] == list(range(N))
    stamps = [f.stamp for f in frames]
    assert all(b >= a for a, b in zip(stamps, stamps[1:]))  # host clock, monotonic
    # MJPG is lossy: compare with what was written loosely, and check the order by the green ramp.
    greens = [float(f.image[:, :, 1].mean()) for f in frames]
    np.testing.assert_allclose(greens, [20 * i for i in range(N)], atol=4)
    assert frames[0].frame == "cam"


def test_latest_mode_grab_thread_keeps_only_the_newest(video, calibration):
    with _open({"source": str(video), "calibration": str(calibration), "latest": True}) as cam:
        time.sleep(0.3)  # the thread reads the whole short file meanwhile
        frame = cam.grab(1.0)
        assert frame.index == N - 1  # the present, not a backlog
        with pytest.raises(EndOfStream):
            cam.grab(1.0)


def test_no_calibration_is_a_clear_error_unless_approximate_is_asked(video, caplog):
    with pytest.raises(ConfigError, match="no camera calibration.*approximate_intrinsics = true"):
        _open({"source": str(video)}).open()
    with _open({"source": str(video), "approximate_intrinsics": True}) as cam:
        assert cam.calibration.approximate
        assert cam.K[0, 2] == pytest.approx((W - 1) / 2)
    assert "APPROXIMATE" in caplog.text


def test_calibration_for_another_aspect_ratio_is_refused(video, tmp_path):
    K = np.array([[600.0, 0, 319.5], [0, 600.0, 179.5], [0, 0, 1]])
    path = save_calibration(tmp_path / "hd.json", CameraCalibration(K, np.zeros(5), (640, 360)))
    with pytest.raises(ConfigError, match="different aspect ratio"):
        _open({"source": str(video), "calibration": str(path)}).open()


def test_missing_corrupt_and_unopenable_sources(tmp_path):
    with pytest.raises(DeviceError, match="does not exist"):
        _open({"source": str(tmp_path / "none.avi"), "approximate_intrinsics": True}).open()
    corrupt = tmp_path / "corrupt.avi"
    corrupt.write_bytes(b"RIFF" + bytes(np.random.default_rng(0).integers(0, 255, 4000, dtype=np.uint8)))
    with pytest.raises(DeviceError, match="corrupt"):
        _open({"source": str(corrupt), "approximate_intrinsics": True}).open()
    with pytest.raises(DeviceError, match="cannot open camera 57"):
        _open({"source": 57, "approximate_intrinsics": True}).open()


def test_truncated_video_reads_what_is_there_then_ends(video, tmp_path, calibration):
    data = video.read_bytes()
    cut = tmp_path / "cut.avi"
    cut.write_bytes(data[: len(data) // 2])
    try:
        cam = _open({"source": str(cut), "calibration": str(calibration)}).open()
    except DeviceError as exc:  # the container index is gone: refused with a clear message
        assert "corrupt" in str(exc)
        return
    with cam:
        frames = _drain(cam)
    assert 0 < len(frames) < N


@pytest.mark.parametrize("params, message", [
    ({"sourse": 0}, "did you mean 'source'"),
    ({"source": 1.5}, "device index"),
    ({"source": -1}, "a device index is 0, 1"),  # VideoCapture(-1) segfaults in OpenCV 5.1 without a camera
    ({"width": -640}, r"width: must be in \(0, 16384\]"),
    ({"height": 100000}, r"height: must be in \(0, 16384\], got 100000"),
    ({"api": "directshow"}, "is not one of"),
    ({"fourcc": "MJPEG"}, "four characters"),
    ({"latest": "yes"}, "expected bool"),
    ({"fps": float("nan")}, "expected a finite number"),
])
def test_bad_parameters(params, message):
    with pytest.raises(ConfigError, match=message):
        _open(params)


class _FakeCapture:
    """A live device: delivers ``good`` frames then fails (``stall`` = blocks instead of failing)."""

    def __init__(self, good: int, stall: bool) -> None:
        self.good, self.stall, self.n = good, stall, 0
        self.released = threading.Event()

    def isOpened(self):
        return True

    def set(self, *_):
        return True

    def read(self):
        self.n += 1
        if self.n <= self.good:
            time.sleep(0.002)
            return True, np.full((H, W, 3), self.n % 255, np.uint8)
        if self.stall:
            self.released.wait(0.8)
        return False, None

    def release(self):
        self.released.set()


@pytest.mark.parametrize("stall, message", [(False, "stopped delivering"), (True, "no new frame within")])
def test_live_device_that_stops_delivering(monkeypatch, stall, message):
    monkeypatch.setattr(cv2, "VideoCapture", lambda *a, **k: _FakeCapture(good=5, stall=stall))
    with _open({"source": 0, "approximate_intrinsics": True}) as cam:
        assert cam.latest  # a device index uses the grab thread
        first = cam.grab(1.0)
        assert first.image.shape == (H, W, 3)
        t0 = time.monotonic()
        with pytest.raises(DeviceError, match=message):
            for _ in range(10):
                cam.grab(0.3)
        assert time.monotonic() - t0 < 3.0
