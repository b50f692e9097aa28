"""Switching a shipped session's camera to an image folder or a video with two --set keys, as the issue writes it:
``--set devices.camera.backend='"playback"' --set devices.camera.path='"DIR"'``; graded against the known K."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from surgapp.errors import ConfigError
from surgapp.session.config import load_session
from surgapp.session.runner import run_session
from surgapp.vision.boards import parse_board

REPO = Path(__file__).parents[2]
K_TRUE = np.array([[600.0, 0, 320.5], [0, 598.0, 240.2], [0, 0, 1]])
BOARD = {"kind": "chessboard", "cols": 9, "rows": 6, "square_length_m": 0.025}
BOARD_SET = "params.board={kind='chessboard', cols=9, rows=6, square_length_m=0.025}"


class Chessboard:
    """A chessboard picture warped through K_TRUE by the exact homography of a pose (no distortion)."""

    def __init__(self) -> None:
        spec = parse_board(BOARD, "b")
        self.px_per_m = 4000.0
        self.tex = spec.render(self.px_per_m)
        m = (self.tex.shape[1] - spec.extent[0] * self.px_per_m) / 2
        s = 1 / self.px_per_m
        self.A = np.array([[s, 0, (0.5 - m) * s], [0, s, (0.5 - m) * s], [0, 0, 1]])
        self.centre = np.array([spec.extent[0] / 2, spec.extent[1] / 2, 0])

    def pose(self, rng: np.random.Generator, max_tilt: float = 35.0) -> tuple[Rotation, np.ndarray]:
        R = Rotation.from_euler("xyz", [*rng.uniform(-max_tilt, max_tilt, 2), rng.uniform(-20, 20)], degrees=True)
        t = np.array([rng.uniform(-0.05, 0.05), rng.uniform(-0.04, 0.04), rng.uniform(0.35, 0.5)])
        return R, t  # t: the board centre in the camera

    def image(self, R: Rotation, t: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        Rm = R.as_matrix()
        H = K_TRUE @ np.column_stack([Rm[:, 0], Rm[:, 1], t - Rm @ self.centre]) @ self.A
        img = cv2.warpPerspective(self.tex, H, (640, 480), flags=cv2.INTER_LINEAR, borderValue=128)
        return np.clip(img + rng.normal(scale=2, size=img.shape), 0, 255).astype(np.uint8)


def make_video(path: Path, poses: int, seed: int, hold: int = 5, move: int = 4) -> Path:
    """A hand-held-like video: the board held still ``hold`` frames per pose, moving ``move`` frames between."""
    board, rng = Chessboard(), np.random.default_rng(seed)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 30, (640, 480))
    still_rng = np.random.default_rng(seed + 1000)
    previous = None
    for _ in range(poses):
        R, t = board.pose(rng)
        if previous is not None:
            slerp = Slerp([0, 1], Rotation.concatenate([previous[0], R]))
            for a in np.linspace(0, 1, move + 2)[1:-1]:
                frame = board.image(slerp([a])[0], (1 - a) * previous[1] + a * t, rng)
                writer.write(cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR))
        still = board.image(R, t, still_rng)  # the same picture while held still (a camera's noise is < 1 px)
        for _ in range(hold):
            writer.write(cv2.cvtColor(still, cv2.COLOR_GRAY2BGR))
        previous = (R, t)
    writer.release()
    return path


def make_folder(folder: Path, n: int, seed: int) -> Path:
    board, rng = Chessboard(), np.random.default_rng(seed)
    folder.mkdir(parents=True)
    for i in range(n):
        cv2.imwrite(str(folder / f"view{i:02d}.png"), board.image(*board.pose(rng), rng))
    return folder


def switched(session: str, source: Path, tmp_path: Path, *more: str) -> tuple[dict, dict]:
    overrides = ["devices.camera.backend=\"playback\"", f"devices.camera.path={json.dumps(str(source))}", BOARD_SET,
                 "params.save_to=\"\"", *more]
    out = tmp_path / f"run-{session}"
    outcome = run_session(load_session(str(REPO / "sessions" / f"{session}.toml"), overrides), out=out)
    assert outcome.status == "completed", outcome.error
    return (json.loads((out / "results.json").read_text())["data"], json.loads((out / "run.json").read_text()))


def _close_to_truth(data: dict) -> None:
    K, std = np.array(data["K"]), data["std_intrinsics"]
    for (i, j), key in (((0, 0), "fx"), ((1, 1), "fy"), ((0, 2), "cx"), ((1, 2), "cy")):
        assert abs(K[i, j] - K_TRUE[i, j]) < max(4 * std[key], 1.0), (key, K[i, j], K_TRUE[i, j], std[key])


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    return make_folder(tmp_path_factory.mktemp("switch") / "photos", 10, seed=21)


@pytest.mark.parametrize("session", ["camera-calib-webcam", "camera-calib-sim"])
def test_an_image_folder_by_switching_the_backend(session, folder, tmp_path):
    data, run = switched(session, folder, tmp_path)
    assert data["views_used"] + data["views_rejected"] == 10 and data["image_size"] == [640, 480]
    _close_to_truth(data)
    camera = run["config"]["devices"]["camera"]
    assert camera["backend"] == "playback" and "width" not in camera and "source" not in camera
    assert run["notes"] and "were dropped" in run["notes"][0]
    assert ("source" in run["notes"][0]) == (session == "camera-calib-webcam")


def test_a_video_by_switching_the_backend_takes_the_still_poses(tmp_path):
    video = make_video(tmp_path / "board.mp4", poses=12, seed=22)
    data, run = switched("camera-calib-webcam", video, tmp_path)
    frames = 12 * 5 + 11 * 4
    assert data["frames"] == frames
    # live selection: one view per held pose at most, none while the board moves
    assert 8 <= data["views_used"] + data["views_rejected"] <= 12
    _close_to_truth(data)


def test_a_key_given_with_set_that_the_new_backend_does_not_take_is_named(folder):
    with pytest.raises(ConfigError, match=r"devices\.camera\.width.*unknown parameter"):
        overrides = ["devices.camera.backend=\"playback\"", f"devices.camera.path={json.dumps(str(folder))}",
                     "devices.camera.width=640", BOARD_SET]
        run_session(load_session(str(REPO / "sessions" / "camera-calib-webcam.toml"), overrides))


def test_without_a_switch_a_foreign_key_is_still_refused(tmp_path, folder):
    session = tmp_path / "s.toml"
    session.write_text(f"name = \"s\"\nplugin = \"camera_calib\"\nseed = 0\n[devices.camera]\nbackend = \"playback\"\n"
                       f"path = {json.dumps(str(folder))}\nwidth = 640\n[params]\nboard = {{kind = \"chessboard\", "
                       f"cols = 9, rows = 6, square_length_m = 0.025}}\n")
    with pytest.raises(ConfigError, match=r"devices\.camera\.width \(line 7\): unknown parameter"):
        run_session(load_session(str(session)), out=tmp_path / "run")


def test_surgapps_own_backends_declare_their_parameters():
    """So a --set backend switch can drop the keys the new backend does not take (outside backends may not)."""
    from surgapp.devices.factory import BACKENDS, KINDS, backend_params
    for kind in KINDS:
        for name in BACKENDS[kind]:
            if BACKENDS[kind][name].startswith("surgapp."):
                assert backend_params(kind, name), f"{kind}.{name} does not declare its parameters with takes()"


def test_a_frame_limit_that_cut_the_video_short_is_named(tmp_path):
    video = make_video(tmp_path / "board.mp4", poses=8, seed=23)
    overrides = ["devices.camera.backend=\"playback\"", f"devices.camera.path={json.dumps(str(video))}", BOARD_SET,
                 "params.max_frames=12"]
    outcome = run_session(load_session(str(REPO / "sessions" / "camera-calib-sim.toml"), overrides), out=tmp_path / "r")
    assert outcome.status == "failed" and outcome.error_kind == "config"
    assert "params.max_frames = 12 stopped the capture, set it to 0" in outcome.error


def test_the_live_status_carries_the_coverage_grid(tmp_path):
    from surgapp.plugin.visuals import VisualSink
    video = make_video(tmp_path / "board.mp4", poses=8, seed=24)
    sink = VisualSink()
    overrides = ["devices.camera.backend=\"playback\"", f"devices.camera.path={json.dumps(str(video))}", BOARD_SET,
                 "params.save_to=\"\""]
    outcome = run_session(load_session(str(REPO / "sessions" / "camera-calib-webcam.toml"), overrides),
                          out=tmp_path / "run", visuals=sink)
    assert outcome.status == "completed", outcome.error
    status = sink.snapshot().items["camera_calib/capture"]
    rows = status.fields["cells"].split("/")
    assert len(rows) == 6 and all(len(r) == 8 for r in rows)  # the selector's 8 x 6 grid
    covered = sum(c != "0" for r in rows for c in r)
    assert abs(100 * covered / 48 - status.fields["coverage_pct"]) < 0.2


def test_photos_with_an_exif_orientation_tag_keep_the_sensors_pixels(tmp_path):
    """A phone held upright writes the sensor's landscape pixels and an EXIF tag saying to show them turned; the
    playback camera reads the pixels as written (one calibration holds for one sensor grid), so such photos
    and untagged ones share one size.  A photo whose pixels really are turned is refused naming the file."""
    from PIL import Image

    from surgapp.devices.factory import DeviceEnv, open_device
    from surgapp.frames import FrameRegistry

    rng = np.random.default_rng(3)
    board = Chessboard()
    photos = tmp_path / "photos"
    photos.mkdir()
    images = [board.image(*board.pose(rng), rng) for _ in range(3)]
    cv2.imwrite(str(photos / "a.jpg"), images[0], [cv2.IMWRITE_JPEG_QUALITY, 95])
    picture = Image.fromarray(images[1])
    exif = picture.getexif()
    exif[0x0112] = 6  # Orientation: turn 90 deg clockwise to show
    picture.save(photos / "b.jpg", quality=95, exif=exif.tobytes())
    assert cv2.imread(str(photos / "b.jpg")).shape[:2] == (640, 480)  # what an EXIF-honouring reader gives

    def frames(folder):
        env = DeviceEnv(frames=FrameRegistry(), clock=lambda: 0.0, calibrates=frozenset({"camera"}))
        with open_device("camera", "camera", {"backend": "playback", "path": str(folder)}, env) as cam:
            return [cam.grab() for _ in range(len(list(folder.iterdir())))]

    shot = frames(photos)
    assert [f.image.shape[:2] for f in shot] == [(480, 640), (480, 640)]
    assert np.abs(cv2.cvtColor(shot[1].image, cv2.COLOR_BGR2GRAY).astype(float) - images[1]).mean() < 3
    cv2.imwrite(str(photos / "c.jpg"), np.ascontiguousarray(np.rot90(images[2])))
    with pytest.raises(ConfigError, match=r"devices\.camera\.path: .*c\.jpg is 480x640.*turned by 90 degrees"):
        frames(photos)
