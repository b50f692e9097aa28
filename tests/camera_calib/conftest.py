"""Fixtures of the camera_calib tests: a probe plugin for the registry-load tests (what a later session's plugin
sees of the wrist camera's mount), and photo-like chessboard views (what hand-held photos have and clean renders
lack)."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from surgapp.sim import degrade
from surgapp.vision.boards import parse_board

from surgapp.geometry import invert
from surgapp.plugin import DeviceRole, Plugin, Results
from surgapp.plugin.discovery import Catalog
from surgapp.session.config import load_session
from surgapp.session.runner import run_session


class MountProbe(Plugin):
    """Reports what a plugin sees of the wrist camera's mount, beside the simulator's true one."""

    name = "mount_probe"
    devices = (DeviceRole("robot", "robot"), DeviceRole("camera", "camera"))

    def run(self, ctx, config):
        camera = ctx.device("camera")
        true = invert(ctx.frames.lookup("world", "panda_hand")) @ camera.pose()
        return Results({"registry": ctx.frames.lookup("panda_hand", "camera").tolist(), "true": true.tolist(),
                        "source": ctx.frames.edges()[[e.child for e in ctx.frames.edges()].index("camera")].source})


CATALOG = Catalog.of(MountProbe)


def write_session(tmp_path: Path, registry: str) -> Path:
    path = tmp_path / "probe.toml"
    path.write_text(f"""name = "probe"
plugin = "mount_probe"
seed = 0
{registry}
[devices.robot]
backend = "sim-panda"
[devices.camera]
backend = "sim"
width = 160
height = 120
mount = "panda_wrist_camera"
calibration = "truth"
[sim]
renderer = "tiny"
""")
    return path


def run_probe(tmp_path: Path, session: Path, *overrides: str) -> tuple[dict, dict]:
    """Run a probe session; (its results, its run.json)."""
    out = tmp_path / "run"
    outcome = run_session(load_session(str(session), overrides, catalog=CATALOG), out=out, catalog=CATALOG)
    assert outcome.status == "completed", outcome.error
    return outcome.results, json.loads((out / "run.json").read_text())


class Probe:
    catalog = CATALOG
    write_session = staticmethod(write_session)
    run = staticmethod(run_probe)


@pytest.fixture
def probe() -> Probe:
    return Probe()


class PhotoLike:
    """Hand-held-like photos of a printed 9 x 6 chessboard through a known camera (``K``, ``DIST``, 640x480):
    printed black/white (not 0/255), uneven light (a gradient across the frame and a lamp's soft spot), vignetting,
    defocus and motion blur, read + shot noise, JPEG; boards partly out of view and tilted up to ``steep_deg``.
    Pixel-exact geometry: a 2x supersampled homography warp, area-averaged, then the true distortion by remapping."""

    K = np.array([[540.0, 0, 322.3], [0, 538.5, 236.1], [0, 0, 1]])
    DIST = np.array([-0.21, 0.09, 0.0004, -0.0006, -0.01])
    SIZE = (640, 480)
    BOARD = {"kind": "chessboard", "cols": 9, "rows": 6, "square_length_m": 0.025}

    def __init__(self) -> None:
        self.spec = parse_board(self.BOARD, "board")
        px_per_m = 4000.0
        self.tex = (30 + parse_board(self.BOARD, "board").render(px_per_m).astype(np.float32) * (200 / 255))
        m = (self.tex.shape[1] - self.spec.extent[0] * px_per_m) / 2
        self.A = np.array([[1 / px_per_m, 0, (0.5 - m) / px_per_m], [0, 1 / px_per_m, (0.5 - m) / px_per_m], [0, 0, 1]])
        w, h = self.SIZE
        self.u, self.v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
        lens = degrade.DistortionRemap.build(self.K, self.DIST, self.SIZE)  # the ideal render covers every ray
        self.K_ideal, self.ideal_size = lens.K_render, lens.render_size
        norm = cv2.undistortPoints(np.stack([self.u.ravel(), self.v.ravel()], 1).reshape(-1, 1, 2), self.K,
                                   self.DIST, criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12))
        norm = norm.reshape(-1, 2)
        self.mx = (self.K[0, 0] * norm[:, 0] + self.K_ideal[0, 2]).reshape(h, w).astype(np.float32)
        self.my = (self.K[1, 1] * norm[:, 1] + self.K_ideal[1, 2]).reshape(h, w).astype(np.float32)
        self.vignette = degrade.vignetting_map(self.SIZE, self.K, 0.35).reshape(h, w)

    def pose(self, rng: np.random.Generator, tilt_deg: float, z: float, offset: np.ndarray) -> np.ndarray:
        """T_camera_board: tilted ``tilt_deg`` about a random in-plane axis, its centre at ``offset`` x ``z``."""
        a = rng.uniform(0, 2 * np.pi)
        R = (Rotation.from_rotvec(np.radians(tilt_deg) * np.array([np.cos(a), np.sin(a), 0]))
             * Rotation.from_euler("z", rng.uniform(-25, 25), degrees=True)).as_matrix()
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = np.array([offset[0] * z, offset[1] * z, z]) - R @ np.array([*self.spec.extent, 0]) / 2
        return T

    def photo(self, T: np.ndarray, rng: np.random.Generator, *, blur: float, motion: float = 0.0,
              gamma: float = 1.0, quality: int = 90) -> np.ndarray:
        """One grey photo of the board at T; ``gamma`` > 1 encodes the linear light as a camera does
        (255 (x / 255)^(1 / gamma)) after the sensor's noise, then JPEG at ``quality``."""
        w, h = self.SIZE
        rw, rh = self.ideal_size
        Kh = np.diag([2.0, 2.0, 1.0]) @ self.K_ideal
        Kh[:2, 2] += 0.5
        H = Kh @ np.column_stack([T[:3, 0], T[:3, 1], T[:3, 3]]) @ self.A
        bg = rng.uniform(60, 160)
        hi = cv2.warpPerspective(self.tex, H, (2 * rw, 2 * rh), flags=cv2.INTER_LINEAR, borderValue=bg)
        img = cv2.remap(cv2.resize(hi, (rw, rh), interpolation=cv2.INTER_AREA), self.mx, self.my, cv2.INTER_LINEAR,
                        borderValue=bg)
        a = rng.uniform(0, 2 * np.pi)
        x = np.clip(((self.u - w / 2) * np.cos(a) + (self.v - h / 2) * np.sin(a)) / w + 0.5, 0, 1)
        cx, cy, spot = rng.uniform(0, w), rng.uniform(0, h), rng.uniform(0, 0.35)
        light = rng.uniform(0.45, 0.8) + rng.uniform(0.1, 0.4) * x + spot * np.exp(
            -((self.u - cx) ** 2 + (self.v - cy) ** 2) / (2 * (0.25 * w) ** 2))
        img = cv2.GaussianBlur(img * light * self.vignette, (0, 0), blur)
        img = degrade.motion_blur(img, motion, rng.uniform(0, 180))
        img = img + rng.normal(scale=2.0, size=img.shape) + rng.normal(scale=0.02, size=img.shape) * img
        if gamma != 1.0:
            img = 255.0 * (np.clip(img, 0, 255) / 255.0) ** (1.0 / gamma)
        ok, buf = cv2.imencode(".jpg", np.clip(img, 0, 255).astype(np.uint8), [cv2.IMWRITE_JPEG_QUALITY, quality])
        return cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)

    def folder(self, folder: Path, seed: int, *, steep: int = 0, steep_deg: tuple = (62.0, 72.0),
               distance: tuple = (0.3, 0.5), max_tilt: float = 50.0) -> list[str]:
        """25 photos into ``folder`` (view00.jpg ...); returns each photo's kind (``shoot``)."""
        return [kind for kind, _ in self.shoot(folder, seed, steep=steep, steep_deg=steep_deg, distance=distance,
                                               max_tilt=max_tilt)]

    def shoot(self, folder: Path, seed: int, *, steep: int = 0, steep_deg: tuple = (62.0, 72.0),
              distance: tuple = (0.3, 0.5), max_tilt: float = 50.0, gamma: float = 1.0, quality: int = 95,
              turned: int = 0) -> list[tuple[str, np.ndarray]]:
        """25 photos into ``folder`` (view00.jpg ...): 20 - steep ordinary (tilt 10 to ``max_tilt`` deg at
        ``distance`` m), 2 blurred (defocus + motion), 3 partly out of view, ``steep`` at ``steep_deg``; each photo's
        kind and true T_camera_board.  ``turned`` photos carry the EXIF orientation tag 6 (a phone held upright:
        the pixels stay as the sensor wrote them, the tag says to show them turned), written through Pillow."""
        rng = np.random.default_rng(seed)
        kinds = ["ok"] * (20 - steep) + ["steep"] * steep + ["blur"] * 2 + ["partial"] * 3
        rng.shuffle(kinds)
        tagged = set(rng.choice(len(kinds), size=turned, replace=False).tolist()) if turned else set()
        folder.mkdir(parents=True, exist_ok=True)
        shots = []
        for k, kind in enumerate(kinds):
            z, off = rng.uniform(*distance), rng.uniform([-0.22, -0.15], [0.22, 0.15])
            tilt = rng.uniform(10, max_tilt)
            blur, motion = rng.uniform(0.3, 0.9), 0.0
            if kind == "steep":
                tilt, off, z = rng.uniform(*steep_deg), off * 0.3, rng.uniform(0.3, 0.4)
            elif kind == "blur":
                blur, motion = rng.uniform(1.0, 1.6), rng.uniform(3, 5)
            elif kind == "partial":
                off = np.array([rng.choice([-1, 1]) * rng.uniform(0.5, 0.6), rng.uniform(-0.1, 0.1)])
            T = self.pose(rng, tilt, z, off)
            img = self.photo(T, rng, blur=blur, motion=motion, gamma=gamma)
            path = folder / f"view{k:02d}.jpg"
            if k in tagged:
                from PIL import Image
                picture = Image.fromarray(img)
                exif = picture.getexif()
                exif[0x0112] = 6  # Orientation: rotate 90 deg clockwise to show
                picture.save(path, quality=quality, exif=exif.tobytes())
            else:
                cv2.imwrite(str(path), img, [cv2.IMWRITE_JPEG_QUALITY, quality])
            shots.append((kind, T))
        return shots


def reference_pipeline(files: list[Path], cols: int, rows: int, square: float) -> dict:
    """OpenCV's reference: findChessboardCorners + cornerSubPix 11x11 + calibrateCamera, step by step."""
    objp = np.zeros((cols * rows, 3), np.float32)
    objp[:, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * square
    objs, imgs, found, size = [], [], [], None
    for f in files:
        g = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE | cv2.IMREAD_IGNORE_ORIENTATION)  # the sensor's pixels
        size = g.shape[::-1]
        ok, corners = cv2.findChessboardCorners(g, (cols, rows), None)
        found.append(bool(ok))
        if ok:
            corners = cv2.cornerSubPix(g, corners, (11, 11), (-1, -1),
                                       (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.001))
            objs.append(objp)
            imgs.append(corners)
    rms, K, dist, *_ = cv2.calibrateCamera(objs, imgs, size, None, None)
    return {"K": K, "dist": dist.ravel(), "rms_px": float(rms), "found": found}


@pytest.fixture(scope="session")
def photolike() -> PhotoLike:
    return PhotoLike()


@pytest.fixture(scope="session")
def reference():
    return reference_pipeline
