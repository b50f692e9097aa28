"""camera_calib end to end on image folders whose camera is known: outputs, save_to/overwrite, bad input."""

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from surgapp.errors import ConfigError
from surgapp.session.config import load_session
from surgapp.session.runner import run_session
from surgapp.vision.boards import parse_board
from surgapp.vision.calibration import load_calibration

K_TRUE = np.array([[600.0, 0, 320.5], [0, 598.0, 240.2], [0, 0, 1]])
BOARD = {"kind": "chessboard", "cols": 9, "rows": 6, "square_length_m": 0.025}


def make_photos(folder: Path, n: int, seed: int = 0, max_tilt: float = 35.0) -> Path:
    """Photos of a chessboard through K_TRUE (no distortion): the board's picture warped by the exact homography."""
    folder.mkdir(parents=True, exist_ok=True)
    spec = parse_board(BOARD, "b")
    px_per_m = 4000.0
    tex = spec.render(px_per_m)
    m = (tex.shape[1] - spec.extent[0] * px_per_m) / 2
    A = np.array([[1 / px_per_m, 0, (0.5 - m) / px_per_m], [0, 1 / px_per_m, (0.5 - m) / px_per_m], [0, 0, 1]])
    rng = np.random.default_rng(seed)
    centre = np.array([spec.extent[0] / 2, spec.extent[1] / 2, 0])
    for i in range(n):
        R = Rotation.from_euler("xyz", [*rng.uniform(-max_tilt, max_tilt, 2), rng.uniform(-20, 20)],
                                degrees=True).as_matrix()
        t = np.array([rng.uniform(-0.05, 0.05), rng.uniform(-0.04, 0.04), rng.uniform(0.35, 0.5)]) - R @ centre
        H = K_TRUE @ np.column_stack([R[:, 0], R[:, 1], t]) @ A
        img = cv2.warpPerspective(tex, H, (640, 480), flags=cv2.INTER_LINEAR, borderValue=128)
        img = np.clip(img + rng.normal(scale=2, size=img.shape), 0, 255).astype(np.uint8)
        cv2.imwrite(str(folder / f"view{i:02d}.png"), img)
    return folder


class Ran:
    """What ``surgapp run`` would exit with (2 = bad input) and the one line it would print."""

    def __init__(self, returncode: int, stderr: str) -> None:
        self.returncode, self.stderr = returncode, stderr


@pytest.fixture
def run(monkeypatch):
    """``surgapp run camera-calib-images`` in this process through the session loader and runner."""
    monkeypatch.chdir(Path(__file__).parents[2])

    def go(tmp_path: Path, folder: Path, *sets: str, out: str = "run") -> Ran:
        overrides = [f"devices.camera.path={json.dumps(str(folder))}", *sets]
        try:
            outcome = run_session(load_session("camera-calib-images", overrides), out=tmp_path / out)
        except ConfigError as exc:  # found before the run folder exists
            return Ran(2, str(exc))
        if outcome.status == "completed":
            return Ran(0, "")
        return Ran(2 if outcome.error_kind == "config" else 1, outcome.error or "")
    return go


@pytest.fixture(scope="module")
def photos(tmp_path_factory):
    return make_photos(tmp_path_factory.mktemp("photos"), 12, seed=3)


@pytest.mark.slow
def test_folder_calibration_matches_the_camera_and_writes_loadable_files(tmp_path, photos, run):
    save = tmp_path / "cam.yaml"
    p = run(tmp_path, photos, f"params.save_to={json.dumps(str(save))}")
    assert p.returncode == 0, p.stderr
    data = json.loads((tmp_path / "run" / "results.json").read_text())["data"]
    for key in ("K", "dist", "rms_px", "image_size", "views_used", "views_rejected", "per_view_rms_px",
                "std_intrinsics"):
        assert key in data
    K = np.array(data["K"])
    std = data["std_intrinsics"]
    assert data["views_used"] == 12 and data["image_size"] == [640, 480]
    assert abs(K[0, 0] - K_TRUE[0, 0]) < max(4 * std["fx"], 0.5) and abs(K[1, 1] - K_TRUE[1, 1]) < max(4 * std["fy"], 0.5)
    assert abs(K[0, 2] - K_TRUE[0, 2]) < max(4 * std["cx"], 0.5) and abs(K[1, 2] - K_TRUE[1, 2]) < max(4 * std["cy"], 0.5)
    assert len(data["per_view_rms_px"]) == 12 and data["rms_px"] < 0.5
    for f in (tmp_path / "run" / "artifacts" / "calibration.json", tmp_path / "run" / "artifacts" / "calibration.yaml",
              save):
        c = load_calibration(f)
        assert np.allclose(c.K, K, atol=1e-6) and c.size == (640, 480) and c.board["kind"] == "chessboard"
    # an existing save_to is refused before any work; overwrite keeps the old one as .bak
    p = run(tmp_path, photos, f"params.save_to={json.dumps(str(save))}", out="again")
    assert p.returncode == 2 and "exists" in p.stderr and len(p.stderr.strip().splitlines()) == 1
    before = save.read_text()
    p = run(tmp_path, photos, f"params.save_to={json.dumps(str(save))}", "params.overwrite=true", out="over")
    assert p.returncode == 0, p.stderr
    assert (tmp_path / "cam.yaml.bak").read_text() == before


@pytest.mark.slow
def test_bad_input_exits_2_with_one_line(tmp_path, photos, run):
    cases = {}
    empty = tmp_path / "empty"
    empty.mkdir()
    few = tmp_path / "few"
    few.mkdir()
    for f in sorted(photos.iterdir())[:4]:
        shutil.copy(f, few / f.name)
    sizes = tmp_path / "sizes"
    shutil.copytree(few, sizes)
    cv2.imwrite(str(sizes / "view99.png"), np.zeros((240, 320), np.uint8))
    corrupt = tmp_path / "corrupt"
    shutil.copytree(few, corrupt)
    (corrupt / "view01.png").write_bytes(b"not an image")
    cases["wrong"] = (few, ["params.board={kind='chessboard', cols=10, rows=7, square_length_m=0.025}"],
                      "9 x 6 inner corners")
    cases["few"] = (few, [], "only 4 usable board views")
    cases["sizes"] = (sizes, [], "320x240")
    cases["corrupt"] = (corrupt, [], "view01.png")
    cases["empty"] = (empty, [], "holds no images")
    for name, (folder, sets, expected) in cases.items():
        p = run(tmp_path, folder, *sets, out=f"run_{name}")
        assert p.returncode == 2, (name, p.stderr)
        lines = [line for line in p.stderr.strip().splitlines() if line.strip()]
        assert len(lines) == 1 and expected in lines[0], (name, p.stderr)



def test_fronto_parallel_views_warn_about_the_focal_length(tmp_path, run):
    flat = make_photos(tmp_path / "flat", 8, seed=5, max_tilt=2.0)
    p = run(tmp_path, flat)
    assert p.returncode == 0, p.stderr
    data = json.loads((tmp_path / "run" / "results.json").read_text())["data"]
    assert data["warnings"] and "poorly constrained" in data["warnings"][0] and "std dev of fx" in data["warnings"][0]
