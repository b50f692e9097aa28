"""The simulated camera backend (``backend = "sim"``): renders the session's SimWorld through exactly
the pinhole K, applies true lens distortion and sensor effects, and reports a *calibrated* K/dist.

Session file::

    [devices.camera]
    backend = "sim"
    model = "pinhole"            # or "endoscope": 800x600, 30 fps, barrel distortion, narrow depth of field
    width = 640; height = 480
    fx = 615; fy = 600; cx = 322.5; cy = 236.0     # or K = [[...], [...], [...]]; default 60 deg fov, centred
    dist = [-0.12, 0.05, 0.0, 0.0, 0.0]            # TRUE lens distortion applied to the image (OpenCV order)
    mount = "world"              # any registry frame: "world", a robot link, a body
    xyz = [0, -0.4, 0.3]; rpy = [-120, 0, 0]       # camera (OpenCV axes: z forward, y down) on its mount
    look_at = [0, 0, 0]          # instead of rpy: aim the camera (mount "world" frame coordinates)
    frame = "camera"             # registry frame of the camera (default: the role name)
    fps = 30
    noise_sigma = 2.0            # grey levels
    exposure = 1.0               # gain applied to the image; exposure_jitter = relative sd per frame
    vignetting = 0.0             # 0..1 corner darkening
    motion_blur = 0.0; motion_blur_angle = 0.0     # px, deg
    focus_distance = 0.5; depth_of_field = 0.0; defocus_sigma = 0.0   # m, m, px (0 = all sharp)
    render_fit = false           # an ideal view <= 10 % larger than the EGL window drawn scaled to fit it (2x faster)
    calibration = "simulated"    # "truth", "simulated" (noisy ChArUco calibration), or {K = ..., dist = ...}
    calibration_views = 15; calibration_noise = 0.2                   # views, px per axis

``grab()`` renders from the registry pose ``T_world_<frame>`` at the current clock, degrades the
image, then steps the world by 1/fps (clock, scripted motions, ground truth).  The camera's mount
edge ``T_<mount>_<frame>`` is published as static when the camera opens, unless the registry already gives
``<frame>`` a parent (a calibration the session loaded with ``[registry] load``): the registry then holds
that estimate while the camera keeps rendering from its true mount.
"""

from __future__ import annotations

import dataclasses
import zlib
from typing import Any

import numpy as np

from surgapp.devices.base import Camera, CameraFrame
from surgapp.devices.factory import DeviceEnv, check_params, takes
from surgapp.errors import ConfigError, DeviceError
from surgapp.sim import degrade
from surgapp.sim import params as V
from surgapp.sim.calibration import simulate_calibration
from surgapp.vision.calibration import MAX_DIST_COEFF, CalibrationError, CameraCalibration
from surgapp.sim.world import _EGL_WINDOW, SimWorld, mount_pose

_PARAMS: dict[str, Any] = {
    "model": str, "width": int, "height": int, "fx": float, "fy": float, "cx": float, "cy": float,
    "K": list, "dist": list, "mount": str, "xyz": list, "rpy": list, "look_at": list, "frame": str,
    "fps": float, "noise_sigma": float, "exposure": float, "exposure_jitter": float, "vignetting": float,
    "motion_blur": float, "motion_blur_angle": float, "focus_distance": float, "depth_of_field": float,
    "defocus_sigma": float, "calibration": (str, dict), "calibration_views": int, "calibration_noise": float,
    "near": float, "far": float, "render_fit": bool,
}

_DIST_LENGTHS = (4, 5, 8, 12, 14)  # the coefficient counts OpenCV accepts
_NONNEG = {"noise_sigma": 0.0, "exposure": 1.0, "exposure_jitter": 0.0, "motion_blur": 0.0, "depth_of_field": 0.0,
           "defocus_sigma": 0.0, "calibration_noise": 0.2}

#: Model presets (values a session's keys override).
MAX_SIDE_PX = 4096
PRESETS: dict[str, dict[str, Any]] = {
    "pinhole": {"width": 640, "height": 480, "fps": 30.0},
    # A rigid HD-ish laparoscope: ~80 deg horizontal fov, strong barrel distortion, tip light falloff,
    # sharp only 3-7 cm from the tip.
    "endoscope": {"width": 800, "height": 600, "fps": 30.0, "fx": 477.0, "fy": 477.0,
                  "dist": [-0.28, 0.08, 0.0, 0.0, 0.0], "noise_sigma": 2.0, "vignetting": 0.35,
                  "focus_distance": 0.05, "depth_of_field": 0.04, "defocus_sigma": 3.0, "near": 0.003,
                  "far": 2.0},
}


def _K_from(p: dict, key: str) -> np.ndarray:
    """K from ``K`` or fx/fy/cx/cy (default: 60 deg horizontal fov, principal point at the image centre)."""
    w, h = p["width"], p["height"]
    if "K" in p:
        return V.camera_K(f"{key}.K", p["K"])
    fx = V.number(f"{key}.fx", p.get("fx", w / (2 * np.tan(np.radians(30)))), lo=0, lo_open=True)
    fy = V.number(f"{key}.fy", p.get("fy", fx), lo=0, lo_open=True)
    cx = V.number(f"{key}.cx", p.get("cx", (w - 1) / 2))
    cy = V.number(f"{key}.cy", p.get("cy", (h - 1) / 2))
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])


class SimCamera(Camera):
    """A camera rendered from a SimWorld.  ``K``/``dist`` are what the pipeline should use (see ``calibration``);
    ``K_true``/``dist_true`` are what the renderer applies (simulation truth, for tests and evaluation)."""

    backend = "sim"

    def __init__(self, role: str, world: SimWorld, frames: Any, *, K_true: np.ndarray, dist_true: np.ndarray,
                 size: tuple[int, int], frame: str, mount: str = "world", T_mount_cam: np.ndarray | None = None,
                 fps: float = 30.0, seed: int = 0, noise_sigma: float = 0.0, exposure: float = 1.0,
                 exposure_jitter: float = 0.0, vignetting: float = 0.0, motion_blur: float = 0.0,
                 motion_blur_angle: float = 0.0, focus_distance: float = 0.5, depth_of_field: float = 0.0,
                 defocus_sigma: float = 0.0, calibration: str | dict = "truth", calibration_views: int = 15,
                 calibration_noise: float = 0.2, near: float | None = None, far: float | None = None,
                 model: str = "pinhole", render_fit: bool = False) -> None:
        super().__init__(role)
        if fps <= 0:
            raise ConfigError(f"devices.{role}.fps: must be positive, got {fps}")
        self.world, self.frames = world, frames
        self.K_true = np.asarray(K_true, dtype=float)
        self.dist_true = np.asarray(dist_true, dtype=float).ravel()
        self.size = (int(size[0]), int(size[1]))
        self.frame, self.mount = frame, mount
        self.T_mount_cam = np.eye(4) if T_mount_cam is None else np.asarray(T_mount_cam, dtype=float)
        self.fps, self.model = float(fps), model
        self.noise_sigma, self.exposure, self.exposure_jitter = noise_sigma, exposure, exposure_jitter
        self.motion_blur, self.motion_blur_angle = motion_blur, motion_blur_angle
        self.focus_distance, self.depth_of_field, self.defocus_sigma = focus_distance, depth_of_field, defocus_sigma
        self.near, self.far = near, far
        self.seed = int(seed)
        self._rng = np.random.default_rng([self.seed, zlib.crc32(role.encode())])
        self._index = 0
        # render_fit: an ideal view just larger than the EGL window drawn scaled to fit it (one pass, not 4 tiles)
        fit = _EGL_WINDOW if render_fit and world.renderer == "egl" else None
        self._remap = degrade.DistortionRemap.build(self.K_true, self.dist_true, self.size, fit=fit) \
            if np.any(self.dist_true != 0) else None
        self._vignette = degrade.vignetting_map(self.size, self.K_true, vignetting) if vignetting > 0 else None
        self.calibration: CameraCalibration = self._calibrate(calibration, calibration_views, calibration_noise, role)
        self.K, self.dist = self.calibration.K, self.calibration.dist

    def _calibrate(self, calibration: str | dict, views: int, noise: float, role: str) -> CameraCalibration:
        """What the pipeline is given: the truth, a simulated (noisy) calibration, or the session's own K/dist."""
        device = f"sim:{role}"
        if calibration == "truth":
            return CameraCalibration(self.K_true.copy(), self.dist_true.copy(), self.size,
                                     source=f"devices.{role} (simulation truth)", device=device)
        if calibration == "simulated":
            simulated = simulate_calibration(self.K_true, self.dist_true, self.size, seed=self._rng.integers(2**31),
                                             views=views, corner_noise_px=noise)
            return dataclasses.replace(simulated, device=device)
        if isinstance(calibration, dict):
            unknown = set(calibration) - {"K", "dist"}
            if unknown or "K" not in calibration:
                raise ConfigError(f"devices.{role}.calibration: an explicit calibration is {{K = [[...]], dist = [...]}}")
            K = V.camera_K(f"devices.{role}.calibration.K", calibration["K"])
            dist = V.vector(f"devices.{role}.calibration.dist", calibration.get("dist", [0, 0, 0, 0, 0]),
                            _DIST_LENGTHS)
            try:
                return CameraCalibration(K, dist, self.size, source=f"devices.{role}.calibration", device=device)
            except CalibrationError as e:
                raise ConfigError(str(e)) from None
        raise ConfigError(f"devices.{role}.calibration: expected 'truth', 'simulated' or {{K = ..., dist = ...}}, "
                          f"got {calibration!r}")

    # ------------------------------------------------------------------ Device

    def open(self) -> "SimCamera":
        loaded = self.frames is not None and self.frame in self.frames.frames() and self.frames.parent(self.frame)
        if self.frames is not None and not loaded:
            self.frames.set(self.mount, self.frame, self.T_mount_cam, static=True, source=f"sim camera {self.role}")
        return self

    def pose(self) -> np.ndarray:
        """The true ``T_world_<frame>`` now: the mount's registry pose (it may ride on a robot link) and the
        true mount offset (the registry's own ``<frame>`` edge may be a loaded calibration)."""
        if self.frames is None:
            return self.T_mount_cam if self.mount == "world" else _no_registry(self.role)
        try:
            return self.T_mount_cam if self.mount == "world" else self.frames.lookup("world", self.mount) @ self.T_mount_cam
        except Exception as e:
            raise DeviceError(f"camera {self.role!r}: its pose T_world_{self.frame} is not in the registry ({e}); "
                              f"is its mount {self.mount!r} published (a robot opened, a body named so)?") from None

    @property
    def _needs_depth(self) -> bool:
        return self.defocus_sigma > 0 and self.depth_of_field > 0

    def render_clean(self, T_world_cam: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
        """The (distorted) image and its depth (m; None unless defocus needs it) before sensor effects
        (noise, blur, exposure) at the current clock."""
        T = self.pose() if T_world_cam is None else T_world_cam
        K, size = (self.K_true, self.size) if self._remap is None else (self._remap.K_render, self._remap.render_size)
        r = self.world.render_full(T, K, size, near=self.near, far=self.far, segmentation=False,
                                   depth=self._needs_depth)
        if self._remap is None:
            return r.bgr, r.depth
        depth = None if r.depth is None else self._remap.apply(np.minimum(r.depth, 1e6).astype(np.float32))
        return self._remap.apply(r.bgr), depth

    def grab(self, timeout: float = 5.0) -> CameraFrame:
        """Render the frame at the current clock, degrade it, then step the world by 1/fps."""
        t = self.world.clock()
        self.world.sync()
        self.world.publish(t, force=False)
        img, depth = self.render_clean()
        if self._needs_depth:
            img = degrade.defocus(img, depth, self.focus_distance, self.depth_of_field, self.defocus_sigma)
        img = degrade.motion_blur(img, self.motion_blur, self.motion_blur_angle)
        gain = self.exposure * (1 + self.exposure_jitter * self._rng.standard_normal()) if self.exposure_jitter \
            else self.exposure
        img = degrade.photometric(img, max(gain, 0.0), self.noise_sigma, self._rng, self._vignette)
        frame = CameraFrame(img, t, self.K.copy(), self.dist.copy(), self.frame, self._index)
        self._index += 1
        self.world.step(1.0 / self.fps)
        return frame


def _check_lens(K: np.ndarray, dist: np.ndarray, size: tuple[int, int], key: str) -> None:
    """The true lens must be one a calibration file could hold (the same ranges, named by the session's key)."""
    try:
        CameraCalibration(K, dist, size, source=f"{key}.K")
    except CalibrationError as e:
        raise ConfigError(str(e)) from None


def _no_registry(role: str):
    raise DeviceError(f"camera {role!r}: mounted on a registry frame but no registry was given")


@takes(_PARAMS)
def open_sim_camera(role: str, params: dict, env: DeviceEnv) -> SimCamera:
    """Factory for ``backend = "sim"`` cameras (see the module docstring for the parameters)."""
    check_params(role, params, _PARAMS)
    model = params.get("model", "pinhole")
    if model not in PRESETS:
        from surgapp.validation import nearest
        raise ConfigError(f"devices.{role}.model: unknown camera model {model!r}{nearest(model, list(PRESETS))}; "
                          f"valid: {', '.join(PRESETS)}")
    p = {**PRESETS[model], **params}
    key = f"devices.{role}"
    # 4096 px a side (16 MP, 64 MB a rendered RGBA frame) is past any surgical camera we simulate
    w = V.number(f"{key}.width", p["width"], lo=16, hi=MAX_SIDE_PX, integer=True)
    h = V.number(f"{key}.height", p["height"], lo=16, hi=MAX_SIDE_PX, integer=True)
    p["width"], p["height"] = w, h
    K = _K_from(p, key)
    dist = V.vector(f"{key}.dist", p.get("dist", [0, 0, 0, 0, 0]), _DIST_LENGTHS, lo=-MAX_DIST_COEFF,
                    hi=MAX_DIST_COEFF)
    _check_lens(K, dist, (w, h), key)
    T_mount_cam = mount_pose(p, key)
    frame, mount = V.name(f"{key}.frame", p.get("frame", role)), V.name(f"{key}.mount", p.get("mount", "world"))
    num = {k: V.number(f"{key}.{k}", p.get(k, default), lo=0) for k, default in _NONNEG.items()}
    num["calibration_noise"] = V.number(f"{key}.calibration_noise", num["calibration_noise"], lo=0, hi=10)
    num["vignetting"] = V.number(f"{key}.vignetting", p.get("vignetting", 0.0), lo=0, hi=1)
    num["motion_blur_angle"] = V.number(f"{key}.motion_blur_angle", p.get("motion_blur_angle", 0.0))
    for k, default in (("fps", 30.0), ("focus_distance", 0.5)):
        num[k] = V.number(f"{key}.{k}", p.get(k, default), lo=0, lo_open=True)
    # A real calibration uses 10-50 views; more only costs time (calibrateCamera is O(views)).
    views = V.number(f"{key}.calibration_views", p.get("calibration_views", 15), lo=3, hi=500, integer=True)
    near = None if "near" not in p else V.number(f"{key}.near", p["near"], lo=0, lo_open=True)
    far = None if "far" not in p else V.number(f"{key}.far", p["far"], lo=0 if near is None else near, lo_open=True)
    try:
        return SimCamera(
            role, env.world(), env.frames, K_true=K, dist_true=dist, size=(w, h), frame=frame, mount=mount,
            T_mount_cam=T_mount_cam, fps=num["fps"], seed=env.seed, noise_sigma=num["noise_sigma"],
            exposure=num["exposure"], exposure_jitter=num["exposure_jitter"], vignetting=num["vignetting"],
            motion_blur=num["motion_blur"], motion_blur_angle=num["motion_blur_angle"],
            focus_distance=num["focus_distance"], depth_of_field=num["depth_of_field"],
            defocus_sigma=num["defocus_sigma"], calibration=p.get("calibration", "truth"),
            calibration_views=views, calibration_noise=num["calibration_noise"], near=near, far=far, model=model,
            render_fit=V.boolean(f"{key}.render_fit", p.get("render_fit", False)))
    except ValueError as e:
        raise ConfigError(f"devices.{role}: {e}") from None
